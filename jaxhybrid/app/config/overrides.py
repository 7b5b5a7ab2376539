"""Overrides on the defaults: ``merge`` overlays one (unknown sections and settings are errors
with a did-you-mean), ``resolve`` applies them in order and validates, an error naming the file
that set the value."""
from __future__ import annotations

import copy
from pathlib import Path

from ...errors import ConfigError
from .checks import check_names, validate
from .schema import SCHEMA, defaults, echo, suggest
from .toml_io import load_toml, source

def merge(base: dict, overrides: dict, where: str = "", other_sections: tuple = ()) -> dict:
    """Overlay ``overrides`` on ``base``; unknown sections or keys are errors. ``other_sections``:
    the tables the calling command reads itself (e.g. [sweep], [uncertainty], [tune]), named in
    the hint and the list of sections."""
    out = copy.deepcopy(base)
    known = (*SCHEMA, *other_sections)
    for sec, body in overrides.items():
        if sec not in SCHEMA:
            elsewhere = None if other_sections else {
                "sweep": "jaxhybrid sweep and tune", "uncertainty": "jaxhybrid sweep and tune",
                "tune": "jaxhybrid tune", "compare": "jaxhybrid compare"}.get(sec)
            raise ConfigError(f"{where}unknown section [{echo(sec, name=True)}]" + suggest(sec, known, "[{}]")
                              + (f" (a table of {elsewhere}, not of this command)" if elsewhere else "")
                              + f"; sections: {', '.join(known)}", field=sec)
        if not isinstance(body, dict):
            raise ConfigError(f"{where}[{sec}] must be a table of settings, got {sec} = {echo(body)}", field=sec)
        tables = {k: v for k, v in body.items() if sec == "gains" and isinstance(v, dict)}  # [gains.<law>]
        for k in tables:
            if k in SCHEMA[sec]:  # K_p = {a = 0}: a gain of [gains] given as a table
                raise ConfigError(f"{where}gains.{k} = {echo(body[k])}: not a number but a table; allowed: "
                                  f"{SCHEMA[sec][k].range_text()} (a table [gains.<law>] is named by its law)",
                                  field=f"gains.{k}")
        check_names(where, sec, {k: v for k, v in body.items() if k not in tables}, SCHEMA[sec])
        out[sec].update({k: v for k, v in body.items() if k not in tables})
        for k, v in tables.items():
            out[sec][k] = {**out[sec].get(k, {}), **v}
    return out


def resolve(*overrides: dict | str | Path | None, other_sections: tuple = ()) -> dict:
    """Defaults, then each override (a dict or a TOML path) in order, then validation. An error
    in a value names the file that set it."""
    cfg, origin = defaults(), {}
    for ov in overrides:
        if ov is None:
            continue
        where = source(ov)
        if isinstance(ov, (str, Path)):
            ov = load_toml(ov)
        cfg = merge(cfg, ov, where, other_sections)
        origin.update({f"{sec}.{k}": where for sec, body in ov.items() for k in body})
        origin.update({f"gains.{t}.{k}": where for t, tab in ov.get("gains", {}).items() if isinstance(tab, dict)
                       for k in tab})
    try:
        return validate(cfg)
    except ConfigError as e:
        where = origin.get(e.field, "")
        if where and not str(e).startswith(where):
            raise ConfigError(where + str(e), field=e.field) from None
        raise
