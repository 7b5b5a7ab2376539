"""The docs say what the code does (issue 30): every CLI subcommand and flag that README.md and
docs/*.md name exists in the real argparse parser, every file a run folder is said to hold is a
name the package writes, every repository path exists, and every module reference
(``jaxhybrid.x.y``, ``loop.rollout.name``, ``module:function``) names a module and a top-level
name that exist. Fast: the parser is read through each subcommand's ``--help`` (no JAX compile),
the package source through ``ast`` (nothing imported beyond the CLI)."""
from __future__ import annotations

import ast
import contextlib
import functools
import io
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "jaxhybrid"
PARTS = ("app", "tune", "sweep", "loop", "control", "plants", "surface", "robot")

# Mentions that are intentionally not jaxhybrid's flags. Single-dash options (pytest's `-m slow`,
# pip's `-e`, `python -m`) are not checked at all: only `--name` is.
NOT_OUR_FLAGS = {
    "--mjcf": "mujoco.viewer's own flag (`python -m mujoco.viewer --mjcf=PATH`)",
    "--dist": "pytest-xdist's (`--dist loadfile`, pyproject's addopts)",
    "--head": "`ray start --head`'s (docs/sweeps.md, Cluster recipes)",
    "--port": "`ray start --head --port`'s (docs/sweeps.md, Cluster recipes)",
    "--array": "SLURM's `#SBATCH --array` (docs/sweeps.md, Cluster recipes)",
    "--strict": "`mkdocs build --strict`'s (README.md, the docs site)",
    "--nbmake": "nbmake's pytest flag (pyproject's addopts: the notebooks run as tests)",
    "--cpus-per-task": "SLURM's `#SBATCH --cpus-per-task` (docs/sweeps.md, Cluster recipes)",
    "--time": "SLURM's `#SBATCH --time` (docs/sweeps.md, Cluster recipes)",
    **{f: "jaxhybrid 0.2's sweep flag, removed in 0.3 (docs/sweeps.md says what replaced it; the CLI too)"
       for f in ("--coordinator", "--num-processes", "--process-id")},
}
NOT_OUR_FLAG_PREFIXES = {
    "--xla_": "XLA's flags, set through XLA_FLAGS (docs/performance.md), not the jaxhybrid CLI's",
}
# File names in the docs that are the user's own (examples of --config, --out), not a run
# folder's: none of them is written by the package nor shipped in the repository.
USER_FILES = {
    "bad.toml": "README's example of a config with an error",
    "my.toml": "the user's own config in examples",
    "my_case.toml": "the user's own config in examples",
    "arm.xml": "`path/to/arm.xml`, the user's own MJCF",
    "my_arm.xml": "the user's own MJCF (docs/robots.md)",
    "your_law.py": "the user's own control law file (docs/laws.md)",
    "out.xml": "export-mjcf's output path in an example",
    "fig.png": "animate --still's output path in an example",
    "classical.mp4": "animate's default name for the run `classical`: RUN.mp4, see COMPOSED",
}
# Names the package composes rather than spells out: name -> (source file, the literal that
# composes it there).
COMPOSED = {
    "paper.mp4": ("app/video.py", 'f"{rec.name}.mp4"'),  # animate / reproduce --video: RUN.mp4
    "classical.mp4": ("app/video.py", 'f"{rec.name}.mp4"'),
    "worst_1.toml": ("app/falsify.py", 'f"worst_{rank}.toml"'),  # falsify: worst_1.toml .. worst_K.toml
    "worst_K.toml": ("app/falsify.py", 'f"worst_{rank}.toml"'),
}
FILE_EXT = r"(?:json|csv|npz|png|toml|md|mp4|gif|parquet|xml|py)"


def doc_files() -> list[Path]:
    return [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))


def read_docs() -> dict[str, str]:
    return {str(p.relative_to(ROOT)): p.read_text(encoding="utf-8") for p in doc_files()}


# ---------------------------------------------------------------------------------------------
# The parser, through --help


def _help(argv: list[str]) -> tuple[int, str]:
    """(exit code, stdout) of ``jaxhybrid ARGV``: only argparse runs for --help."""
    from jaxhybrid.app import cli
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main(argv)
        except SystemExit as e:
            code = e.code
    return code, out.getvalue()


@functools.lru_cache(maxsize=None)
def subcommands() -> frozenset[str]:
    code, text = _help(["--help"])
    assert code == 0, text
    block = text.split("COMMAND\n", 2)[-1].split("\n\n")[0]
    return frozenset(re.findall(r"^ {4}([a-z][\w-]*)", block, re.M))


@functools.lru_cache(maxsize=None)
def flags_of(command: str) -> frozenset[str] | None:
    """The --flags of a subcommand, from its usage line; None when there is no such subcommand."""
    code, text = _help([command, "--help"])
    if code != 0:
        return None
    usage = text.split("\n\n")[0]
    return frozenset(re.findall(r"(?<![\w-])--[a-z][\w-]*", usage)) | {"--help"}


@functools.lru_cache(maxsize=None)
def all_flags() -> frozenset[str]:
    return frozenset().union(*(flags_of(c) for c in subcommands()))


def not_ours(flag: str) -> bool:
    return flag in NOT_OUR_FLAGS or any(flag.startswith(p) for p in NOT_OUR_FLAG_PREFIXES)


# ---------------------------------------------------------------------------------------------
# The docs' code: fenced blocks (line by line, `\` continuations joined) and inline spans


def code_segments(text: str):
    """(line number, code) of every fenced line and every inline code span."""
    lines = text.splitlines()
    fenced, i = False, 0
    while i < len(lines):
        line = lines[i]
        if line.lstrip().startswith("```"):
            fenced = not fenced
            i += 1
            continue
        if fenced:
            start = i
            while line.rstrip().endswith("\\") and i + 1 < len(lines):
                i += 1
                line = line.rstrip()[:-1] + " " + lines[i]
            yield start + 1, line
        else:
            for m in re.finditer(r"`([^`]+)`", line):
                yield i + 1, m.group(1)
        i += 1


# `jaxhybrid CMD`, not `import jax, jaxhybrid as jh`
COMMAND = re.compile(r"(?<![\w.-])jaxhybrid (?!as\b)((?:[a-z][\w-]*)(?:/[a-z][\w-]*)*)")
FLAG = re.compile(r"(?<![\w-])--[a-z][\w-]*")


def problems_commands_and_flags(docs: dict[str, str]) -> list[str]:
    """Every `jaxhybrid CMD` in the docs' code is a subcommand; every --flag after it (in the
    same span or line) is a flag of every command it names (`reproduce/sweep/tune ... --x`); a
    --flag before any command, or in prose, is a flag of some subcommand (or an allowed one)."""
    from jaxhybrid.app.bench import SCHEMES
    bad = []
    for name, text in docs.items():
        for ln, seg in code_segments(text):
            events = sorted([(m.start(), "cmd", m.group(1)) for m in COMMAND.finditer(seg)]
                            + [(m.start(), "flag", m.group(0)) for m in FLAG.finditer(seg)])
            group = None
            for pos, kind, what in events:
                if kind == "cmd":
                    group = what.split("/")
                    for c in group:
                        if c not in subcommands():
                            bad.append(f"{name}:{ln}: `jaxhybrid {c}`: no such subcommand (have: "
                                       f"{', '.join(sorted(subcommands()))})")
                    group = [c for c in group if c in subcommands()]
                elif not_ours(what):
                    continue
                elif group:
                    for c in group:
                        if what not in flags_of(c):
                            bad.append(f"{name}:{ln}: `jaxhybrid {c} {what}`: {c} has no such flag "
                                       f"(has: {' '.join(sorted(flags_of(c)))})")
                elif what not in all_flags():
                    bad.append(f"{name}:{ln}: `{what}`: no subcommand has this flag")
                if kind == "flag" and what == "--schemes" and group and "bench" in group:
                    for s in re.split(r"\s+", seg[pos + len(what):].split("--")[0].strip()):
                        if s and re.fullmatch(r"[a-z][\w-]*", s) and s not in SCHEMES:
                            bad.append(f"{name}:{ln}: `--schemes {s}`: not a bench scheme ({', '.join(SCHEMES)})")
        for ln, line in enumerate(text.splitlines(), 1):  # prose too
            for m in FLAG.finditer(line):
                if not not_ours(m.group(0)) and m.group(0) not in all_flags():
                    bad.append(f"{name}:{ln}: `{m.group(0)}`: no subcommand has this flag")
    return sorted(set(bad))


def problems_bench_schemes(docs: dict[str, str]) -> list[str]:
    """README's bench row names exactly the schemes of jaxhybrid.app.bench.SCHEMES."""
    from jaxhybrid.app.bench import SCHEMES
    rows = [line for line in docs["README.md"].splitlines() if line.startswith("| `jaxhybrid bench")]
    if len(rows) != 1:
        return [f"README.md: {len(rows)} rows for `jaxhybrid bench` in the command table, expected 1"]
    named = {t for t in re.findall(r"`([^`]+)`", rows[0]) if re.fullmatch(r"[a-z]+(?:-[a-z]+)*", t)}
    schemey = {t for t in named if "-" in t or t in SCHEMES}
    return ([f"README.md: bench scheme `{s}` is not in bench.SCHEMES" for s in sorted(schemey - set(SCHEMES))]
            + [f"README.md: bench scheme `{s}` (bench.SCHEMES) is missing from the bench row"
               for s in SCHEMES if s not in named])


# ---------------------------------------------------------------------------------------------
# File names, repository paths, module references


@functools.lru_cache(maxsize=None)
def package_source() -> str:
    return "\n".join(p.read_text(encoding="utf-8") for p in sorted(PACKAGE.rglob("*.py")))


@functools.lru_cache(maxsize=None)
def repo_basenames() -> frozenset[str]:
    where = [ROOT / d for d in ("jaxhybrid", "docs", "experiments", "tests", ".ci")]
    files = [p for d in where for p in d.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    return frozenset(p.name for p in files + [p for p in ROOT.iterdir() if p.is_file()])


def written_by_package(fname: str) -> bool:
    """A string literal of the package spells the name, or a table stem written with its
    format's suffix (``out / "draws"`` as draws.csv / draws.parquet), or COMPOSED says how."""
    src = package_source()
    if f'"{fname}"' in src or f"'{fname}'" in src:
        return True
    stem, _, ext = fname.rpartition(".")
    if ext in ("csv", "parquet") and re.search(rf'/ "{re.escape(stem)}"\)?[,)]', src):
        return True
    if fname in COMPOSED:
        where, literal = COMPOSED[fname]
        return literal in (PACKAGE / where).read_text(encoding="utf-8")
    return False


REPO_PATH = re.compile(r"(?<![\w./-])((?:experiments|docs|tests|jaxhybrid|\.ci)/[\w./*-]*)")
PART_PATH = re.compile(rf"(?<![\w./-])((?:{'|'.join(PARTS)})/[\w/*-]*\.(?:py|xml))(?![\w/])")


def _exists(rel: str) -> bool:
    rel = rel.rstrip(".")
    return any(ROOT.glob(rel)) if "*" in rel else (ROOT / rel).exists()


def problems_paths(docs: dict[str, str]) -> list[str]:
    """Every experiments/, docs/, tests/, jaxhybrid/, .ci/ path the docs name exists, and every
    module path relative to the package (`robot/kinematics.py`, `control/*.py`)."""
    bad = []
    for name, text in docs.items():
        for ln, line in enumerate(text.splitlines(), 1):
            for m in REPO_PATH.finditer(line):
                if not _exists(m.group(1)):
                    bad.append(f"{name}:{ln}: `{m.group(1)}` does not exist")
            for m in PART_PATH.finditer(line):
                if not _exists("jaxhybrid/" + m.group(1)):
                    bad.append(f"{name}:{ln}: `{m.group(1)}` does not exist in jaxhybrid/")
    return sorted(set(bad))


def problems_file_names(docs: dict[str, str]) -> list[str]:
    """Every file name in the docs' inline code (a run folder's `metrics.json`, `DIR/gains.toml`,
    `heldout/before/` ...) is written by the package, or is a repository file, or the user's own."""
    bad = []
    for name, text in docs.items():
        for ln, seg in code_segments(text):
            for m in re.finditer(rf"(?<![\w.*-])([\w.-]*\w\.{FILE_EXT})(?![\w.])", seg):
                fname = m.group(1)
                full = seg[:m.end()].split()[-1] if seg[:m.end()].split() else fname
                if REPO_PATH.fullmatch(full.strip("`'\"(=")) or "*" in full:
                    continue  # a repository path: problems_paths checks it
                if fname.startswith(".") or re.fullmatch(r"[A-Z_-]+\.\w+", fname):
                    continue  # a suffix (`.gif`) or a placeholder (`PATH.xml`)
                if fname in USER_FILES and fname not in COMPOSED:
                    continue
                if fname in repo_basenames() or written_by_package(fname):
                    continue
                bad.append(f"{name}:{ln}: `{fname}`: no such string in the package and no such repository file")
    return sorted(set(bad))


def _module_file(dotted: list[str]) -> Path | None:
    p = ROOT.joinpath(*dotted)
    if p.with_suffix(".py").is_file():
        return p.with_suffix(".py")
    return p / "__init__.py" if (p / "__init__.py").is_file() else None


@functools.lru_cache(maxsize=None)
def top_level_names(path: Path) -> frozenset[str]:
    names = set()
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                names.update(x.id for x in ast.walk(t) if isinstance(x, ast.Name))
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return frozenset(names)


MODULE_REF = re.compile(rf"(?<![\w./-])((?:jaxhybrid|{'|'.join(PARTS)})(?:\.\w+)+)(?::(\w+))?")


def problems_module_refs(docs: dict[str, str]) -> list[str]:
    """`jaxhybrid.a.b[.name]`, `part.module.name` and `part.module:function` name a module of the
    package and a top-level name in it. `part.x` with x no module of the part (`tune.seed`,
    `sweep.json`) is a config field or a file name and is left alone."""
    bad = []
    for name, text in docs.items():
        for ln, line in enumerate(text.splitlines(), 1):
            for m in MODULE_REF.finditer(line):
                dotted, fn = m.group(1).split("."), m.group(2)
                full = dotted if dotted[0] == "jaxhybrid" else ["jaxhybrid"] + dotted
                k = next(k for k in range(len(full), 0, -1) if _module_file(full[:k]) or k == 1)
                f = _module_file(full[:k])
                rest = full[k:] + ([fn] if fn else [])
                if dotted[0] != "jaxhybrid" and k <= 2:
                    continue  # `tune.seed`, `sweep.json`: not a module reference
                if f is None or (rest and rest[0] not in top_level_names(f)):
                    bad.append(f"{name}:{ln}: `{m.group(0)}`: no "
                               + (f"module {'.'.join(full[:k])}" if f is None else
                                  f"`{rest[0]}` in {f.relative_to(ROOT)}"))
    return sorted(set(bad))


CHECKS = [problems_commands_and_flags, problems_bench_schemes, problems_paths, problems_file_names,
          problems_module_refs]


@pytest.mark.parametrize("check", CHECKS, ids=lambda c: c.__name__.removeprefix("problems_"))
def test_docs_are_true(check):
    bad = check(read_docs())
    assert not bad, "\n".join(bad)


def test_the_checks_catch_false_docs():
    """Each check fails on a false mention (so a pass above means something)."""
    false = {"README.md": "| `jaxhybrid bench` | `kinematic` `cascade-gpu` |\n"
                          "`jaxhybrid reproduce --frobnicate` and `jaxhybrid sweep --video`, `jaxhybrid shout`\n"
                          "`surface/cylinder.py`, `docs/nothing.md`, `experiments/none.toml`\n"
                          "writes `nothing_written.json` to DIR\n"
                          "`jaxhybrid.sweep.store.load_sweep`, `loop.rollout.no_such`, `robot.kinematics:nope`\n"}
    out = {c.__name__: "\n".join(c(false)) for c in CHECKS}
    assert "--frobnicate" in out["problems_commands_and_flags"]
    assert "sweep --video" in out["problems_commands_and_flags"]
    assert "jaxhybrid shout" in out["problems_commands_and_flags"]
    assert "cascade-gpu" in out["problems_bench_schemes"] and "tune-step" in out["problems_bench_schemes"]
    for p in ("surface/cylinder.py", "docs/nothing.md", "experiments/none.toml"):
        assert p in out["problems_paths"]
    assert "nothing_written.json" in out["problems_file_names"]
    for r in ("load_sweep", "no_such", "nope"):
        assert r in out["problems_module_refs"]
