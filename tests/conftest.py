"""Test configuration: float64 available, strict promotion rules, one
compilation cache for the whole run."""

import os
import tempfile

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

from vsjax._cache import enable_compile_cache, make_room_for_programs  # noqa: E402 (after the configuration)
from vsjax._walk import TAIL_ENV, TAIL_LANES  # noqa: E402

# The workers of one run (and the vsjax processes the tests start, which
# inherit the variable) share a persistent cache of compiled programs: a
# program compiled once is loaded, not compiled again, after a worker drops
# its programs or in a new process.  A folder per run, so runs do not
# borrow from each other.
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID") or str(os.getpid())
_OWN_CACHE = "VSJAX_CACHE_DIR" not in os.environ
os.environ.setdefault("VSJAX_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"vsjax-test-xla-{_RUN}"))
enable_compile_cache()


# Most tests compile a walk, run it a few times and move on: for them the
# walk's tail phases (`_walk.py`) cost more compile time than they save
# (measured on the whole suite, 2 cores, 2026-12-18: 17:25 with them
# everywhere, 14:27 with none, 11:23 as here).  The run turns
# them off, and the processes the tests start inherit that; the tests marked
# `many_walks` (fits, samplers, the long jobs of the command line) keep them,
# as users' runs do.  The counts are the same either way (test_forward.py).
os.environ.setdefault(TAIL_ENV, "off")


@pytest.fixture(autouse=True)
def _tail_phases(request, monkeypatch):
    if request.node.get_closest_marker("many_walks"):
        monkeypatch.setenv(TAIL_ENV, str(TAIL_LANES))


def pytest_sessionfinish(session):
    if _OWN_CACHE and not hasattr(session.config, "workerinput"):  # the main process, after every worker
        import shutil

        shutil.rmtree(os.environ["VSJAX_CACHE_DIR"], ignore_errors=True)


@pytest.fixture(autouse=True)
def _room_for_programs():
    """A test worker compiles hundreds of programs; drop them before the
    process nears the kernel's memory-map limit (past it XLA crashes)."""
    yield
    make_room_for_programs(share=0.4, warn=False)


# The longest test files first (measured on the whole suite, 2 cores,
# 2026-12-21 afternoon, seconds per file: the kill-and-resume matrix 252,
# test_fit 194 without its Gamma search, test_posterior 165, test_forward
# 127, the notebooks 112, the Gamma search 100, test_rough 97, test_peak 81,
# the sample CLI 73): started early, they run beside the many short tests
# instead of leaving one worker alone at the end.  Each file runs on one
# worker (pyproject's --dist loadfile, in this order).
_LONG_FIRST = ("test_kill_resume.py", "test_fit.py", "test_posterior.py", "test_forward.py", "test_notebooks.py",
               "test_gamma_search.py", "test_rough.py", "test_peak.py", "test_cli_sample.py", "test_readme.py",
               "test_devices.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0].rsplit("/", 1)[-1], len(rank)))
