"""Reliability of the long jobs: `vsjax demo` (validation, the fit of `vsjax
fit`, the posterior of `vsjax sample`, the report) killed with SIGKILL at
random moments, resumed, ends with the results of an uninterrupted run, and no
result file is ever left truncated; output locations that cannot take the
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
    # a private compilation cache (vsjax._cache): each restart would otherwise
    # spend its time compiling, and the kills would all land there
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


def _kill_and_resume(argv, folder, kills, seed):
    """The reference run's wall time T and the start-up time t0 (Python, JAX,
    vsjax imported: `--help`); then runs, the i-th killed with SIGKILL at
    t0 + U(0, 2) (1 + i / kills) (T - t0) / kills, every file checked after
    each kill, until one ends by itself: so the kills spread over the whole
    job, each resumed run going a little further (T is the cold run's; the
    resumed ones load its programs and take about half as long, but lose the
    unfinished step at each kill).  Returns the number of kills."""
    t = time.perf_counter()
    subprocess.run(_command(["--help"]), check=True, capture_output=True)
    t0 = time.perf_counter() - t
    t = time.perf_counter()
    assert subprocess.run(_command(argv + ["--out", folder + "_ref"]), capture_output=True).returncode in DONE
    T = time.perf_counter() - t
    rng = np.random.default_rng(seed)
    for killed in range(4 * kills):
        p = subprocess.Popen(_command(argv + ["--out", folder]), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            # windows that widen with each restart: a step that cannot resume
            # midway (one wavelength's fit) ends in one of them at last
            _, err = p.communicate(timeout=t0 + float(rng.uniform(0, 2)) * (1 + killed / kills) * max(T - t0, 1.0) / kills)
            assert p.returncode in DONE, err
            return killed
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGKILL)
            p.communicate()
        if os.path.isdir(folder):
            _intact(folder)
    raise AssertionError(f"{4 * kills} resumed runs did not finish the job")


def _fit_values(path):
    with xr.open_dataset(path, engine="h5netcdf") as f:
        return {k: f[k].values.copy() for k in ("mu", "kappa", "g", "phi", "done")}


@pytest.mark.many_walks
def test_demo_killed_at_random_moments_resumes_to_the_same_result(data_file, tmp_path, compile_once):
    argv = ["demo", "--data", data_file, *FIT, "--wavelengths", "560", "--sample-wavelengths", "560",
            "--ess", "30", "--max-steps", "300", "--walkers", "8", "--no-modes"]
    out = str(tmp_path / "demo")
    # each kill costs a restart (~4-7 s of the CI budget): twelve fixed
    # windows and a last run took 250 s of one worker in the suite; these
    # windows 135-178 s alone, with 5 kills (2026-12-21; kills=12 gave 9
    # kills in 168 s: each further kill costs about 8 s)
    killed = _kill_and_resume(argv, out, kills=8, seed=2)
    assert killed >= 4
    for k, v in _fit_values(os.path.join(out + "_ref", "fit.nc")).items():
        np.testing.assert_array_equal(_fit_values(os.path.join(out, "fit.nc"))[k], v)
    ref, got = (json.load(open(os.path.join(d, "summary.json")))["wavelengths"] for d in (out + "_ref", out))
    for e_ref, e in zip(ref, got):
        for k in ("mu", "kappa", "g", "mean_cosine"):
            assert e[k]["median"] == e_ref[k]["median"] and e[k]["q95"] == e_ref[k]["q95"], k
        assert e["steps"] == e_ref["steps"]
    _intact(out)
    assert os.path.exists(os.path.join(out, "report.html"))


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
