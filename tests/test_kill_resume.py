"""Reliability of the long jobs: `vsjax demo` (validation, the fit of `vsjax
fit`, the posterior of `vsjax sample`, the report) and `vsjax fit` killed with
SIGKILL at random moments, resumed, end with the results of an uninterrupted
run, and no result file is ever left truncated; output locations that cannot take the
results are refused before any work."""

import glob
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import xarray as xr

from vsjax._dataset import write_netcdf
from vsjax._instrument import Goniometer
from vsjax._synth import Noise, synthesize
from vsjax.cli import EXIT_NOT_CONVERGED, main

TRUTH = dict(mu=0.1, kappa=0.01, g=0.7, gamma=1.5)
FIT = ["--gamma", "1.5", "--preset", "quick", "--photons", "2000", "--steps", "400", "--front", "smooth", "--back", "smooth",
       "--joint-shape", "off"]
DONE = (0, EXIT_NOT_CONVERGED)  # a tiny sampler budget need not converge; the status is deterministic all the same


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    gon = Goniometer.from_points(np.arange(5.0, 90, 10.0), np.arange(30.0, 180, 60.0), incidence_deg=(0.0, 10.0, 20.0, 30.0, 45.0))
    ds = synthesize(TRUTH, [560.0], {"a": 0.2, "b": 0.3}, goniometer=gon, brdf_incidences=(10.0, 20.0, 30.0, 45.0),
                    btdf_incidences=(0.0, 10.0), photons=5000, steps=400, seed=4, precision="float32",
                    noise=Noise(rel=0.07, scale_max=0.03, seed=2))
    path = str(tmp_path_factory.mktemp("d") / "thin.nc")
    write_netcdf(ds, path)
    return path


def _command(argv):
    return [sys.executable, "-m", "vsjax.cli", *argv]


@pytest.fixture
def compile_once(tmp_path, monkeypatch):
    # a private compilation cache (vsjax._cache): the reference run fills it,
    # so the resumed runs load its programs and the kills land in the job
    monkeypatch.setenv("VSJAX_CACHE_DIR", str(tmp_path / "xla"))


def _intact(folder):
    """Every finished file in `folder` reads back whole (the stray *.tmp* ones
    are what a kill may leave; the next run overwrites them)."""
    import matplotlib.image

    for path in glob.glob(os.path.join(folder, "*")):
        name = os.path.basename(path)
        if ".tmp" in name:
            continue
        if name.endswith(".nc"):
            with xr.open_dataset(path, engine="h5netcdf") as f:
                f.load()
        elif name.endswith(".npz"):
            with np.load(path) as f:
                [f[k] for k in f.files]
        elif name.endswith(".json"):
            with open(path) as f:
                json.load(f)
        elif name.endswith(".png"):
            matplotlib.image.imread(path)
        elif name.endswith(".html"):
            with open(path) as f:
                assert f.read().rstrip().endswith("</html>"), path


def _startup_s() -> float:
    """A run's start-up time: Python, JAX and vsjax imported (`--help`)."""
    t = time.perf_counter()
    subprocess.run(_command(["--help"]), check=True, capture_output=True)
    return time.perf_counter() - t


def _kill_and_resume(argv, out, t0, window, kills, seed, env=None, most=None):
    """Runs of `argv` with `--out out` until one ends by itself (after `most`
    kills, the next runs to its end), the i-th killed with SIGKILL at
    t0 + U(0, 2) (1 + i / kills) window after its start, every file checked
    after each kill.  Each resumed run goes a little further, and the windows
    widen with each restart, so a step that cannot resume midway (one
    wavelength's fit) ends in one of them at last.  Returns the number of kills."""
    rng = np.random.default_rng(seed)
    env = {**os.environ, **(env or {})}
    for killed in range(4 * kills):
        p = subprocess.Popen(_command(argv + ["--out", out]), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
        try:
            last = most is not None and killed >= most
            _, err = p.communicate(timeout=None if last else t0 + float(rng.uniform(0, 2)) * (1 + killed / kills) * window)
            assert p.returncode in DONE, err
            return killed
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGKILL)
            p.communicate()
        folder = out if os.path.isdir(out) else os.path.dirname(out)  # a folder of results, or a result file's
        if os.path.exists(folder):
            _intact(folder)
    raise AssertionError(f"{4 * kills} resumed runs did not finish {argv[0]}")


def _fit_values(path):
    with xr.open_dataset(path, engine="h5netcdf") as f:
        return {k: f[k].values.copy() for k in ("mu", "kappa", "g", "phi", "done")}


# kill points the matrix makes at least (issue 8)
KILLS = 10


@pytest.mark.many_walks
def test_demo_and_fit_killed_at_random_moments_resume_to_the_same_result(data_file, tmp_path, compile_once):
    """`vsjax demo` killed run after run until one finishes, then `vsjax fit`
    of the same data, until the two have made `KILLS` kills: each ends with
    the results of an uninterrupted demo, bitwise, and no result file is ever
    left truncated."""
    argv = ["demo", "--data", data_file, *FIT, "--wavelengths", "560", "--sample-wavelengths", "560",
            "--ess", "30", "--max-steps", "300", "--walkers", "8", "--no-modes"]
    out, ref = str(tmp_path / "demo"), str(tmp_path / "ref")
    t0 = _startup_s()
    t = time.perf_counter()
    assert subprocess.run(_command(argv + ["--out", ref]), capture_output=True).returncode in DONE
    T = time.perf_counter() - t  # cold: the resumed runs load its programs and take about a third of it
    # windows scaled on the cold run: alone 9-10 kills; inside the suite, the
    # other worker busy, 2-6 (the cold run stretches more than the warm ones)
    demo_kills = _kill_and_resume(argv, out, t0, (T - t0) / 12, kills=12, seed=2)
    assert demo_kills >= 2
    want = _fit_values(os.path.join(ref, "fit.nc"))
    for k, v in want.items():
        np.testing.assert_array_equal(_fit_values(os.path.join(out, "fit.nc"))[k], v)
    got, expected = (json.load(open(os.path.join(d, "summary.json")))["wavelengths"] for d in (out, ref))
    for e, e_ref in zip(got, expected):
        for k in ("mu", "kappa", "g", "mean_cosine"):
            assert e[k]["median"] == e_ref[k]["median"] and e[k]["q95"] == e_ref[k]["q95"], k
        assert e["steps"] == e_ref["steps"]
    _intact(out)
    assert os.path.exists(os.path.join(out, "report.html"))
    # then `vsjax fit` of the same data: its programs are the demo's, from the
    # cache (the same two CPU devices), so a run takes seconds; each killed
    # at 0.2-0.9 of an uninterrupted run's time F, in fresh folders until the
    # matrix has its kills
    fit, fit_ref = ["fit", data_file, *FIT], str(tmp_path / "fit_ref.nc")
    env = {"JAX_NUM_CPU_DEVICES": "2"}
    t = time.perf_counter()
    assert subprocess.run(_command(fit + ["--out", fit_ref]), capture_output=True, env={**os.environ, **env}).returncode == 0
    F = time.perf_counter() - t
    for k, v in want.items():
        np.testing.assert_array_equal(_fit_values(fit_ref)[k], v)
    fit_kills = 0
    for n in range(KILLS):
        fit_out = str(tmp_path / f"fit{n}" / "fit.nc")
        fit_kills += _kill_and_resume(fit, fit_out, 0.2 * F, 0.35 * F, kills=4 * KILLS, seed=3 + n, env=env,
                                      most=max(KILLS - demo_kills - fit_kills, 2))
        for k, v in want.items():
            np.testing.assert_array_equal(_fit_values(fit_out)[k], v)
        if demo_kills + fit_kills >= KILLS and fit_kills >= 2:
            break
    assert demo_kills + fit_kills >= KILLS and fit_kills >= 2, (demo_kills, fit_kills)


def test_unwritable_or_full_output_is_refused_before_any_work(data_file, tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    for argv in (["demo", "--data", data_file, "--out", str(blocker / "sub")],
                 ["fit", data_file, "--out", str(blocker / "sub" / "fit.nc"), *FIT],
                 ["sample", data_file, "--out", str(blocker / "sub")]):
        t0 = time.perf_counter()
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "out = " in err and "cannot create" in err, err
        assert time.perf_counter() - t0 < 5  # refused up front, not after a fit

    import shutil

    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=3 * 2**20))
    assert main(["demo", "--data", data_file, "--out", str(tmp_path / "full")]) == 2
    assert "3 MiB free" in capsys.readouterr().err
