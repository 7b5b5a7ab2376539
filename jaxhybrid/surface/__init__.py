"""Contact surfaces: pure geometry, used twice, by the plant (the TRUE surface) and by the
controller's nominal-geometry estimator (its NOMINAL surface)."""
from .geometry import (KINDS, Cylinder, Surface, constraint_frame, constraint_frame_parts, cylinder_ahead_of,
                       inward_normal, inward_normal_parts, penetration, radial, surface_ahead_of, tilted, tilted_axis)

__all__ = ["KINDS", "Cylinder", "Surface", "constraint_frame", "constraint_frame_parts", "cylinder_ahead_of",
           "inward_normal", "inward_normal_parts", "penetration", "radial", "surface_ahead_of", "tilted", "tilted_axis"]
