"""The one interface every plant satisfies: the kinematic plant (eq. 5) and the dynamic plants
(eq. 36) on the pure-JAX chain or on MJX.

A plant is a static (frozen, hashable) object; its truth and state are pytrees:

* ``init(truth) -> state``: at theta0, at rest;
* ``observe(truth, state) -> (Measurement, ContactState)``: what the controller may see, and
  the contact truth (for the metrics; the controller never reads it);
* ``step(truth, state, command, contact, dt) -> state``: one sample with the command held
  (joint rates u for the kinematic plant, torques tau for the dynamic ones) and the contact of
  ``observe`` at the state being stepped.
"""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from ..robot.measurement import Measurement
from .contact import ContactState


@runtime_checkable
class Plant(Protocol):
    def init(self, truth: Any) -> Any: ...

    def observe(self, truth: Any, state: Any) -> tuple[Measurement, ContactState]: ...

    def step(self, truth: Any, state: Any, command: Any, contact: ContactState, dt: float) -> Any: ...
