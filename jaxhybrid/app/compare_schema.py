"""The ``[compare]`` table of ``jaxhybrid compare`` (docs/laws.md): its schema and the per-file
check, shared by ``jaxhybrid compare`` and ``jaxhybrid sweep`` / ``tune`` (which check a
comparison file's [compare] too, so that a typo there is never silently ignored).

    [compare]
    laws = ["paper", "admittance", "pi_force"]   # the laws when --laws is not given
    [compare.tune.pi_force]                      # that law's [tune] settings over [tune]
    method = "cmaes"

``[compare.tune.<law>]`` (a law by its name in the tables: a built-in's, or a file law's
``Law.name``; a built-in law's table is unused when that law is not compared) changes how that law
is tuned with ``--tuned`` (its method, steps, which of its gains), never what is measured:
``[tune.cost]``, the draws and the held-out evaluation stay the same for every law, so a per-law
table may not set them.
"""
from __future__ import annotations

import copy

from ..errors import ConfigError
from . import config as config_mod
from .config import Field
from .tune_schema import TUNE_SCHEMA

DEFAULT_LAWS = ("paper", "classical", "admittance", "pi_force")

COMPARE_SCHEMA = {
    "laws": Field(list(DEFAULT_LAWS), "the laws compared when --laws is not given (controller.law values or "
                  "FILE.py:FUNCTION; the first is the reference of the paired differences)", kind="strlist"),
}

# What is the same for every law, so that the laws are measured alike: not settable per law.
SHARED = ("seed", "heldout_seed", "heldout_draws", "heldout_method", "aggregate", "cvar_alpha")


def check_table(where: str, tab) -> tuple[list | None, dict]:
    """One file's [compare] table checked (an error names the file): (its laws or None, {law: its
    [compare.tune.<law>] settings})."""
    if not isinstance(tab, dict):
        raise ConfigError(f"{where}[compare] must be a table, got compare = {config_mod.echo(tab)}", field="compare")
    tab = copy.deepcopy(tab)
    per_law = tab.pop("tune", {})
    if not isinstance(per_law, dict) or not all(isinstance(v, dict) for v in per_law.values()):
        raise ConfigError(f"{where}[compare.tune] must hold one table per law, [compare.tune.<law>], got "
                          f"compare.tune = {config_mod.echo(per_law)}", field="compare.tune")
    config_mod.check_names(where, "compare", tab, {**COMPARE_SCHEMA, "tune": None})
    laws = config_mod.check_table(where, "compare", tab, COMPARE_SCHEMA)["laws"] if "laws" in tab else None
    for law, t in per_law.items():
        name = f"compare.tune.{law}"
        shared = sorted(set(t) & set(SHARED))
        if shared:
            raise ConfigError(f"{where}[{name}] sets {', '.join(shared)}: the same for every law (the draws and what "
                              f"is measured); set it in [tune]; allowed here: how the law is tuned (method, "
                              f"iterations, learning_rate, gains, ...)", field=f"{name}.{shared[0]}")
        config_mod.check_names(where, name, t, {**{k: f for k, f in TUNE_SCHEMA.items() if k not in SHARED},
                                                "gains": None})
        config_mod.check_table(where, name, {k: v for k, v in t.items() if k != "gains"},
                               {k: f for k, f in TUNE_SCHEMA.items() if k in t})
    return laws, per_law
