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
from vsjax._walk import TAIL_ENV
from vsjax.cli import EXIT_NOT_CONVERGED, main
from vsjax.report import report_is_current

TRUTH = dict(mu=0.1, kappa=0.01, g=0.7, gamma=1.5)
FIT = ["--gamma", "1.5", "--preset", "quick", "--photons", "2000", "--steps", "400", "--front", "smooth", "--back", "smooth",
       "--joint-shape", "off"]
DONE = (0, EXIT_NOT_CONVERGED)  # a tiny sampler budget need not converge; the status is deterministic all the same


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    # test_cli_sample.py's data: the run's other worker loads its compiled walks
    gon = Goniometer.from_points(np.arange(5.0, 90, 10.0), np.arange(30.0, 180, 60.0), incidence_deg=(0.0, 10.0, 20.0, 30.0, 45.0))
    ds = synthesize(TRUTH, [560.0], {"a": 0.2, "b": 0.3}, goniometer=gon, brdf_incidences=(10.0, 20.0, 30.0, 45.0),
                    btdf_incidences=(0.0,), photons=5000, steps=400, seed=4, precision="float32",
                    noise=Noise(rel=0.07, scale_max=0.03, seed=2))
    path = str(tmp_path_factory.mktemp("d") / "thin.nc")
    write_netcdf(ds, path)
    return path


def _command(argv):
    return [sys.executable, "-m", "vsjax.cli", *argv]


@pytest.fixture
def compile_once(tmp_path, monkeypatch):
    # a private compilation cache (vsjax._cache): the reference run fills it,
    # so the resumed runs load its programs and the kills land in the job;
    # the walks' tail phases as users' runs have them (tests/conftest.py)
    monkeypatch.setenv("VSJAX_CACHE_DIR", str(tmp_path / "xla"))
    monkeypatch.delenv(TAIL_ENV, raising=False)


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


def _run_killed(argv, out, marker, delay, env=None):
    """One run of `argv` with `--out out`, killed with SIGKILL `delay` seconds
    after `marker` first appears on its stderr (unbuffered and read as it
    comes, so a progress bar counts as soon as it is drawn, before any line
    end).  Returns True if it was killed, False if it ended first, which it
    must do with a finished status."""
    import threading

    p = subprocess.Popen(_command(argv + ["--out", out]), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
    seen, err = threading.Event(), bytearray()

    def read():  # drains stderr, so the run never blocks on a full pipe
        while chunk := p.stderr.read1(1 << 16):
            err.extend(chunk)
            if marker.encode() in err:
                seen.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    while not seen.wait(0.05):
        if p.poll() is not None:
            break
    killed = False
    if seen.is_set():
        try:
            p.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGKILL)
            killed = True
    p.wait()
    reader.join()
    if not killed:
        assert p.returncode in DONE, err[-4000:].decode(errors="replace")
    folder = out if os.path.isdir(out) else os.path.dirname(out)  # a folder of results, or a result file's
    if os.path.exists(folder):
        _intact(folder)
    return killed


def _fit_values(path):
    with xr.open_dataset(path, engine="h5netcdf") as f:
        return {k: f[k].values.copy() for k in ("mu", "kappa", "g", "phi", "done")}


# kill points the matrix makes at least (issue 8)
KILLS = 10
# where the demo is killed: U(0, delay) seconds after each of its stages
# starts, so every stage is cut once, at a random moment; each resumed run
# redoes the stage it was killed in and reaches the next.  The delays are about
# the length of the stage in a warm run on 2 cores (measured 2026-12-21
# evening: the fit 5.0-6.6 s, the model's BRDF/BTDF 2.2-2.9 s, the
# posterior's emulator 3.7-5.3 s and its sampler 2.6-3.9 s, the report about
# 3 s), scaled by the machine's pace: the cold uninterrupted demo's time
# against REF_S, its time there (36 s).
REF_S = 36.0
DEMO_KILLS = (("demo: point fits", 5.5), ("demo: the fitted BRDF/BTDF", 2.5), ("demo: posteriors at", 4.5),
              ("emulator vs walks", 3.0), ("demo: the report", 3.0))
# `vsjax fit`'s kill: U(0, FIT_KILL_S) s (times the pace) after its bar
# appears; the fit takes 5.6-6.3 s from there, so most kills land in it
FIT_KILL_S = 5.0


def test_demo_and_fit_killed_at_random_moments_resume_to_the_same_result(data_file, tmp_path, compile_once):
    """`vsjax demo` killed once in each of its stages, at a random moment, then
    `vsjax fit` of the same data killed in its fit until the two have made
    `KILLS` kills: each ends with the results of an uninterrupted demo,
    bitwise, and no result file is ever left truncated."""
    argv = ["demo", "--data", data_file, *FIT, "--wavelengths", "560", "--sample-wavelengths", "560",
            "--ess", "30", "--max-steps", "300", "--walkers", "8", "--no-modes"]
    out, ref = str(tmp_path / "demo"), str(tmp_path / "ref")
    # uninterrupted and cold: the killed runs load its compiled programs; its
    # time against REF_S scales the delays to this machine's pace
    t = time.perf_counter()
    assert subprocess.run(_command(argv + ["--out", ref]), capture_output=True).returncode in DONE
    pace = (time.perf_counter() - t) / REF_S
    rng = np.random.default_rng(2)
    demo_kills = sum(_run_killed(argv, out, marker, float(rng.uniform(0, delay * pace))) for marker, delay in DEMO_KILLS)
    assert not _run_killed(argv, out, "never printed", 0.0)  # the resumed run to its end
    assert demo_kills >= 3, demo_kills  # a kill lands after its run ended only when a stage had less left than its delay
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
    # then `vsjax fit` of the same data (its programs are the demo's, from the
    # cache, on the same two CPU devices), killed in its fit until the matrix
    # has its kills; a run that ends before its kill is checked, and the next
    # starts in a fresh folder
    fit, env = ["fit", data_file, *FIT], {"JAX_NUM_CPU_DEVICES": "2"}

    def fitted_as_the_demo(path):
        for k, v in want.items():
            np.testing.assert_array_equal(_fit_values(path)[k], v)

    fit_kills, folders = 0, 0
    fit_out = str(tmp_path / "fit0" / "fit.nc")
    while demo_kills + fit_kills < KILLS or fit_kills < 2:
        if _run_killed(fit, fit_out, "fit:", float(rng.uniform(0, FIT_KILL_S * pace)), env=env):
            fit_kills += 1
            continue
        fitted_as_the_demo(fit_out)
        folders += 1
        assert folders < KILLS, "the fit ends before its kills land"
        fit_out = str(tmp_path / f"fit{folders}" / "fit.nc")
    assert not _run_killed(fit, fit_out, "never printed", 0.0, env=env)  # killed last: resumed to its end
    fitted_as_the_demo(fit_out)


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


def test_a_finished_report_is_drawn_again_only_when_its_results_change(tmp_path):
    """A resumed demo skips the report (`report_is_current`) only while the page
    and every figure it shows are newer than the results it reads."""
    for name in ("fit.nc", "posterior_560nm.nc", "corner_560nm.png", "fit_spectra.png"):
        (tmp_path / name).write_text("")
    (tmp_path / "report.html").write_text("<img src='fit_spectra.png'><img src='corner_560nm.png'></html>")
    at = lambda name, t: os.utime(tmp_path / name, ns=(t, t))
    for name, t in (("fit.nc", 1), ("posterior_560nm.nc", 2), ("fit_spectra.png", 3), ("corner_560nm.png", 4),
                    ("report.html", 5)):
        at(name, t * 10**9)
    assert report_is_current(str(tmp_path))
    at("posterior_560nm.nc", 4 * 10**9)  # a posterior written after a figure: draw again
    assert not report_is_current(str(tmp_path))
    at("posterior_560nm.nc", 2 * 10**9)
    os.remove(tmp_path / "corner_560nm.png")
    assert not report_is_current(str(tmp_path))
    assert not report_is_current(str(tmp_path / "nothing"))
