"""The example notebooks (docs/notebooks/*.ipynb) executed as tests, in the test process.

Every code cell of a notebook runs in order in one namespace, as a kernel would run it; a cell that
raises (an ``assert`` included) fails the test, naming the notebook and the cell. Each notebook is
run from the test file whose programs it uses (the same cases: test_cli's SHORT reproduce,
test_sweep's TINY sweep, test_tune's TINY CMA-ES and held-out sweeps), so its programs are that
process's compiled ones and the notebook costs its runtime, not a fresh kernel's import, trace and
compile (about 170 s of CI's 20 minutes, measured with nbmake). ``pytest --nbmake docs/notebooks``
runs them in fresh kernels, as a user would (the docs extra installs nbmake)."""
from __future__ import annotations

import json
from pathlib import Path

NOTEBOOKS = Path(__file__).resolve().parent.parent / "docs" / "notebooks"


def run_notebook(name: str) -> dict:
    """Execute every code cell of docs/notebooks/NAME.ipynb; returns the namespace it left."""
    import matplotlib.pyplot as plt
    path = NOTEBOOKS / f"{name}.ipynb"
    cells = [c for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code"]
    assert cells, f"{path}: no code cell"
    ns: dict = {"__name__": "__notebook__"}
    try:
        for i, cell in enumerate(cells, 1):
            source = "".join(cell["source"])
            assert not any(line.lstrip().startswith(("%", "!")) for line in source.splitlines()), \
                f"{path.name} cell {i}: IPython magics or shell lines do not run outside a kernel"
            exec(compile(source, f"{path.name} [code cell {i}]", "exec"), ns)
    finally:
        plt.close("all")
    return ns
