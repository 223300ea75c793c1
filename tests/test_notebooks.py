"""The research notebooks run from top to bottom (their cells assert their key
numbers), and each .ipynb is built from its reviewed source in notebooks/src."""

import os
import pathlib
import subprocess
import sys

import nbformat
import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(p.name for p in ROOT.glob("[0-9]*.ipynb"))


def test_every_source_has_its_notebook_up_to_date():
    import importlib.util

    spec = importlib.util.spec_from_file_location("build", ROOT / "src" / "build.py")
    build = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build)
    sources = sorted(ROOT.glob("src/[0-9]*.py"))
    assert [p.stem + ".ipynb" for p in sources] == NOTEBOOKS and NOTEBOOKS
    for src in sources:
        built = [c.source for c in build.cells(src.read_text())]
        stored = [c.source for c in nbformat.read(ROOT / f"{src.stem}.ipynb", as_version=4).cells]
        assert built == stored, f"{src.name}: rebuild with python notebooks/src/build.py"


# Notebook 2 (a fit, its programs walked many times) keeps the walk's tail
# phases; the others compile many programs and walk each a few times, and run
# without them (the suite's default, tests/conftest.py).  Measured alone on 2
# cores, 2026-12-20: notebook 1 25 s, notebook 2 28 s (45 s without the
# phases), notebook 3 130 s (222 s with them).  Notebook 3 took 183 s of one
# worker inside the suite, which brought a clean clone's .ci/run to 854 s of
# the 900 s budget: it runs with VSJAX_SLOW=1.
MANY_WALKS = {"2_paper_procedure.ipynb"}
SLOW = {"3_uncertainty.ipynb"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.many_walks) if n in MANY_WALKS else n for n in NOTEBOOKS])
def test_notebook_runs(name):
    if name in SLOW and os.environ.get("VSJAX_SLOW") != "1":
        pytest.skip("about 2-3 minutes: run with VSJAX_SLOW=1 (the CI budget)")

    # in a process of its own: the kernel client (zmq, tornado, threads) and the
    # notebook's compiled programs stay out of the test worker
    run = ("import sys, nbformat; from nbclient import NotebookClient; nb = nbformat.read(sys.argv[1], as_version=4); "
           "NotebookClient(nb, timeout=600, kernel_name='python3', resources={'metadata': {'path': sys.argv[2]}}).execute()")
    done = subprocess.run([sys.executable, "-c", run, str(ROOT / name), str(ROOT)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-4000:]
