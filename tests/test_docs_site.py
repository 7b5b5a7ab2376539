"""The docs site builds with ``mkdocs build --strict`` (issue 35): a broken link, a reference to a
name mkdocstrings cannot find, a page missing from the nav, any warning fails it. The generated
pages (docs/gen_pages.py) come from the package: the configuration page lists every setting of the
schema, the CLI page every subcommand."""
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_the_docs_site_builds_strict_with_every_setting_and_subcommand(tmp_path):
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    out = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-f", str(ROOT / "mkdocs.yml"),
                          "-d", str(tmp_path / "site")], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    from jaxhybrid.app.cli import parser, schemas
    config_page = (tmp_path / "site" / "reference" / "config" / "index.html").read_text()
    experiment, others = schemas()
    for sec, fields in {**experiment, **others}.items():
        assert f"[{sec}]" in config_page, sec
        for name in fields:
            assert f"<code>{name}</code>" in config_page, (sec, name)
    cli_page = (tmp_path / "site" / "reference" / "cli" / "index.html").read_text()
    sub = next(a for a in parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    for name in sub.choices:
        assert f"jaxhybrid {name}" in cli_page, name
    api = (tmp_path / "site" / "reference" / "api" / "index.html").read_text()
    for name in ("reproduce", "sweep", "tune", "compare", "load", "value_and_grad", "SweepResult", "CompareResult",
                 "set_compile_cache"):
        assert name in api, name
    for nb in (ROOT / "docs" / "notebooks").glob("*.ipynb"):
        assert (tmp_path / "site" / "notebooks" / nb.stem / "index.html").is_file(), nb.name
