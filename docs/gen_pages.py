"""The docs site's generated pages (an mkdocs hook, mkdocs.yml): written from the package at build
time, never by hand, so each fact lives once.

- ``index.md``: README.md (its links into docs/ made relative to the site);
- ``reference/config.md``: every setting of every section, from the one schema (``jaxhybrid.app.cli.schemas``,
  what ``jaxhybrid config`` prints);
- ``reference/cli.md``: every subcommand's ``--help``, from the argparse parser (``jaxhybrid.app.cli.parser``);
- ``reference/fields.md``: every field of the pytrees a user reads (the loop state's accumulators, the
  metrics, the records, the gains and settings), with the comment the source gives it (its units);
- ``notebooks/NAME.md``: each example notebook of docs/notebooks/, its markdown and code cells
  (the tests execute the notebooks' cells: tests/notebooks.py; in fresh kernels: pytest --nbmake).
"""
from __future__ import annotations

import ast
import json
import os
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parent.parent

# (module file, class names): the pytrees of the results and the loop, in the order a reader meets them.
FIELDS = [
    ("jaxhybrid/loop/metrics.py", ("Summary", "Accumulators", "CostIntegrals")),
    ("jaxhybrid/loop/base.py", ("Record", "LoopConfig", "Params", "Draw")),
    ("jaxhybrid/loop/kinematic.py", ("LoopState",)),
    ("jaxhybrid/control/controller.py", ("Gains", "ControllerSettings", "InitialEstimates", "ControllerState",
                                         "ControllerODE")),
    ("jaxhybrid/control/law.py", ("Known",)),
]


def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def config_page() -> str:
    from jaxhybrid.app.cli import schemas
    experiment, others = schemas()
    out = ["# Configuration", "",
           "Every setting a config file may hold, by section, with its default and the allowed range "
           "(generated from the schema the validator checks against; `jaxhybrid config` prints the same). A "
           "mistyped or out-of-range setting stops a run before anything compiles, naming the field, the file "
           "and this range.", ""]
    for title, group in (("The experiment", experiment),
                         ("Sweeps, rare-event studies, falsify, tuning and comparisons", others)):
        out += [f"## {title}", ""]
        for sec, fields in group.items():
            out += [f"### [{sec}]", "", "| setting | default | allowed | meaning |", "|---|---|---|---|"]
            out += [f"| `{k}` | `{_cell(repr(f.default))}` | {_cell(f.range_text())} | {_cell(f.doc)} |"
                    for k, f in fields.items()]
            out.append("")
        if group is experiment:
            out += _law_gains()
    out += ["### [compare.tune.&lt;law&gt;]", "",
            "How one law of `jaxhybrid compare --tuned` is tuned (docs/laws.md): any [tune] setting but those that are "
            "the same for every law (" + ", ".join(f"`{k}`" for k in _shared()) + "), over [tune], for that law alone "
            "(e.g. `method = \"cmaes\"`).", ""]
    return "\n".join(out)


def _shared() -> tuple:
    from jaxhybrid.app.compare_schema import SHARED
    return SHARED


def _law_gains() -> list[str]:
    """The [gains.<law>] tables of the built-in baselines, from the laws themselves (control.law)."""
    from jaxhybrid.control.law import BASELINES
    out = ["### [gains.&lt;law&gt;]", "",
           "The gains of `controller.law` when it is a baseline or a law from a file (docs/laws.md): positive and "
           "finite, each shaped as its default.", "", "| table | gains (defaults) | the law |", "|---|---|---|"]
    for name, law in BASELINES.items():
        gains = ", ".join(f"`{k} = {v!r}`" for k, v in law.gains.items())
        out.append(f"| `[gains.{name}]` | {gains} | {_cell(law.doc)} |")
    return out + [""]


def cli_page() -> str:
    from jaxhybrid.app.cli import parser
    os.environ["COLUMNS"] = "100"  # argparse's line width: the same page on every terminal
    ap = parser()
    out = ["# Command line", "", "Every subcommand's `--help` (generated from the parser itself).", "",
           "```text", ap.format_help().rstrip(), "```", ""]
    sub = next(a for a in ap._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, p in sub.choices.items():
        out += [f"## jaxhybrid {name}", "", "```text", p.format_help().rstrip(), "```", ""]
    return "\n".join(out)


def _fields(path: Path, name: str) -> tuple[str, list[tuple[str, str, str]]]:
    """(the class's docstring, [(field, annotation, its comment)]) from the source: a field's
    comment is the one on its line, continued on the comment-only lines below it."""
    src = path.read_text()
    lines = src.splitlines()
    node = next(n for n in ast.parse(src).body if isinstance(n, ast.ClassDef) and n.name == name)
    rows = []
    for stmt in node.body:
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
            line = lines[stmt.lineno - 1]
            comment = line.split("#", 1)[1].strip() if "#" in line else ""
            k = stmt.end_lineno
            while k < len(lines) and lines[k].strip().startswith("#"):
                comment += " " + lines[k].strip().lstrip("#").strip()
                k += 1
            rows.append((stmt.target.id, ast.unparse(stmt.annotation), comment))
    return ast.get_docstring(node) or "", rows


def fields_page() -> str:
    out = ["# Result fields and units", "",
           "The fields of the pytrees a result or a loss reads, with the units the source gives them "
           "(generated from the source's field comments). `jaxhybrid.value_and_grad`'s loss gets the final "
           "`LoopState` (the cascade's final state has the same `acc`); a sweep's `draws` table holds "
           "`Summary`'s fields by name; a reproduce run's `timeseries` holds `Record`'s.", ""]
    for rel, names in FIELDS:
        module = rel[:-3].replace("/", ".")
        for name in names:
            doc, rows = _fields(ROOT / rel, name)
            out += [f"## {name}", "", f"`{module}.{name}`" + (f": {doc}" if doc else ""), "",
                    "| field | type | meaning |", "|---|---|---|"]
            out += [f"| `{f}` | `{_cell(t)}` | {_cell(c) or '-'} |" for f, t, c in rows]
            out.append("")
    return "\n".join(out)


def notebook_page(path: Path) -> str:
    nb = json.loads(path.read_text())
    out = [f"!!! note \"docs/notebooks/{path.name}\"",
           "    This page is the notebook's source; the tests execute its cells (tests/notebooks.py; in fresh "
           "kernels: `pytest --nbmake docs/notebooks`). "
           "Open it in Jupyter to run it and see its tables and figures.", ""]
    for cell in nb["cells"]:
        text = "".join(cell["source"])
        out += [text, ""] if cell["cell_type"] == "markdown" else ["```python", text, "```", ""]
    return "\n".join(out)


def index_page() -> str:
    return (ROOT / "README.md").read_text().replace("](docs/", "](")


def on_files(files, config):
    pages = {"index.md": index_page(), "reference/config.md": config_page(), "reference/cli.md": cli_page(),
             "reference/fields.md": fields_page()}
    for nb in sorted((ROOT / "docs" / "notebooks").glob("*.ipynb")):
        pages[f"notebooks/{nb.stem}.md"] = notebook_page(nb)
    for uri, content in pages.items():
        files.append(File.generated(config, uri, content=content))
    return files
