"""Experiment configuration: defaults (the paper case), TOML overrides, validation.

Every field is checked before anything is compiled; a bad value raises
:class:`ConfigError` naming the field, the value and what is allowed. The entry point is
:func:`resolve`. One job per module:

- :mod:`.schema`: the settings (:class:`Field`, ``SCHEMA``), their defaults and ``describe``,
  and the value helpers (``echo``, ``suggest``, ``is_number``, ``as_numbers``);
- :mod:`.checks`: ``validate`` and the cross-field rules, ``check_names`` and ``check_table``;
- :mod:`.stability`: the Slotine-Li step rule's inertia physics (MuJoCo C);
- :mod:`.toml_io`: reading and writing TOML (``load_toml``, ``load_gains``, ``to_toml``);
- :mod:`.overrides`: ``merge`` and ``resolve`` (defaults, then each override, then validation).

Every public name is re-exported here: ``config.X`` and ``from .config import X`` are the API.
"""
from __future__ import annotations

import tomllib  # noqa: F401  (config.tomllib: tests/test_inputs.py patches its load)

from ...errors import ConfigError
from .checks import (JOINT_FRICTION, MAX_RECORDS, MAX_STEPS, approach_direction, check_names, check_table,
                     default_masses, fastest_filter, load_robot, robot_digest, robot_dims, validate)
from .overrides import merge, resolve
from .schema import (DTYPES, K_D_PAPER, MAX_NEST, N_K_VEC, N_VEC, PLANTS, SCALAR_OR_VEC3, SCHEMA, SURFACE_KINDS,
                     VEC3, Field, as_numbers, defaults, describe, echo, is_number, suggest)
from .stability import slotine_li_inertia, slotine_li_k_d_max
from .toml_io import UTF8_BOM, TomlDocument, load_gains, load_toml, plain, source, to_toml

__all__ = [
    "ConfigError",
    # schema
    "DTYPES", "K_D_PAPER", "MAX_NEST", "N_K_VEC", "N_VEC", "PLANTS", "SCALAR_OR_VEC3", "SCHEMA", "SURFACE_KINDS",
    "VEC3", "Field", "as_numbers", "defaults", "describe", "echo", "is_number", "suggest",
    # checks
    "JOINT_FRICTION", "MAX_RECORDS", "MAX_STEPS", "approach_direction", "check_names", "check_table",
    "default_masses", "fastest_filter", "load_robot", "robot_digest", "robot_dims", "validate",
    # stability
    "slotine_li_inertia", "slotine_li_k_d_max",
    # toml_io
    "UTF8_BOM", "TomlDocument", "load_gains", "load_toml", "plain", "source", "to_toml",
    # overrides
    "merge", "resolve",
]
