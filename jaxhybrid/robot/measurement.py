"""What crosses the boundary between plant and controller: measured signals only."""
from __future__ import annotations

from typing import NamedTuple

import jax


class Measurement(NamedTuple):
    theta: jax.Array      # (6,) joint angles [rad]
    theta_dot: jax.Array  # (6,) joint rates [rad/s] (the dynamic plant's; unused by the kinematic scheme)
    p: jax.Array          # (3,) measured tool position in b [m]
    R_be: jax.Array       # (3, 3) measured tool orientation
    f: jax.Array          # (3,) measured force the tool exerts on the surface, in b [N]
