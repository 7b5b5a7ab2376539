"""Checks of a run folder's report.md, shared by the reproduce, sweep and tune tests (which
reuse their own short runs, so that the report adds no compiled program)."""
from __future__ import annotations

import importlib.metadata
import re
from pathlib import Path

import pytest

SEPARATOR = re.compile(r"^\|( ---:? \|)+$")


def cells(line: str) -> list[str]:
    """The cells of one markdown table row ('\\|' is a '|' inside a cell)."""
    assert line.startswith("| ") and line.endswith(" |"), line
    return [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line[1:-1])]


def tables(md: str) -> list[tuple[list[str], list[list[str]]]]:
    """Every markdown table of ``md`` as (header, rows), each checked: a separator row under
    the header and the same number of columns in every row."""
    out, block = [], []
    for line in md.splitlines() + [""]:
        if line.startswith("|"):
            block.append(line)
            continue
        if block:
            assert len(block) >= 2 and SEPARATOR.match(block[1]), block[:2]
            head = cells(block[0])
            assert block[1].count("|") == len(head) + 1, block[:2]
            rows = [cells(r) for r in block[2:]]
            assert all(len(r) == len(head) for r in rows), block
            out.append((head, rows))
            block = []
    return out


def section(md: str, title: str) -> str:
    """The text under '## title', up to the next section."""
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", md, re.S | re.M)
    assert m, f"no section {title!r}"
    return m.group(1)


def table(md: str, title: str, index: int = 0) -> dict[str, dict[str, str]]:
    """A section's table as {first cell (backticks stripped): {column: cell}}."""
    head, rows = tables(section(md, title))[index]
    return {r[0].strip("`"): dict(zip(head, r)) for r in rows}


def number(cell: str) -> float:
    return float(cell.strip("`"))


def interval(cell: str) -> list[float]:
    lo, hi = re.fullmatch(r"\[(\S+), (\S+)\]", cell).groups()
    return [float(lo), float(hi)]


def close(cell: str, x: float, digits: int = 4):
    """``cell`` shows ``x`` to ``digits`` significant digits."""
    assert number(cell) == pytest.approx(x, rel=0.6 * 10.0 ** (1 - digits), abs=1e-300), (cell, x)


def check_report(out: Path, changed: list[str], unchanged: list[str]) -> str:
    """report.md exists, its image links point to files in ``out``, its tables are well formed,
    its config differences name every ``changed`` setting and no ``unchanged`` one, and its
    provenance names this jaxhybrid's version. Returns the text."""
    out = Path(out)
    md = (out / "report.md").read_text()
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md):
        assert not Path(link).is_absolute() and (out / link).is_file(), link
    tables(md)
    diff = table(md, "What was run")
    for name in changed:
        assert name in diff, (name, sorted(diff))
    for name in unchanged:
        assert name not in diff, name
    prov = table(md, "Provenance")
    assert prov["jaxhybrid"]["value"].strip("`") == importlib.metadata.version("jaxhybrid")
    assert prov["date"]["value"] and prov["wall time"]["value"].endswith(" s")
    return md
