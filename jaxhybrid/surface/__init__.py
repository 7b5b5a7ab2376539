"""Contact surfaces: pure geometry, used twice, by the plant (the TRUE surface) and by the
controller's nominal-geometry estimator (its NOMINAL surface)."""
from .cylinder import (Cylinder, constraint_frame, cylinder_ahead_of, inward_normal, penetration, radial,
                       tilted_axis)

__all__ = ["Cylinder", "constraint_frame", "cylinder_ahead_of", "inward_normal", "penetration", "radial",
           "tilted_axis"]
