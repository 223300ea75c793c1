"""`vsjax sample` and `vsjax report` end to end on a small virtual dataset."""

import json
import os

import numpy as np
import pytest

from vsjax._dataset import write_netcdf
from vsjax._instrument import Goniometer
from vsjax._synth import Noise, synthesize
from vsjax.cli import EXIT_NOT_CONVERGED, main

TRUTH = dict(mu=0.1, kappa=0.01, g=0.7, gamma=1.5)


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    gon = Goniometer.from_points(np.arange(5.0, 90, 10.0), np.arange(30.0, 180, 60.0), incidence_deg=(0.0, 10.0, 20.0, 30.0, 45.0))
    ds = synthesize(TRUTH, [560.0], {"a": 0.2, "b": 0.3}, goniometer=gon, brdf_incidences=(10.0, 20.0, 30.0, 45.0),
                    btdf_incidences=(0.0,), photons=5000, steps=400, seed=4, precision="float32",
                    noise=Noise(rel=0.07, scale_max=0.03, seed=2))
    path = str(tmp_path_factory.mktemp("d") / "thin.nc")
    write_netcdf(ds, path)
    return path


def _run(capsys, argv):
    code = main(argv)
    cap = capsys.readouterr()
    return code, (json.loads(cap.out) if "--json" in argv and code in (0, EXIT_NOT_CONVERGED) else cap.err)


@pytest.mark.many_walks
def test_sample_from_data_json_exit_status_resume_and_report(capsys, data_file, tmp_path):
    out = str(tmp_path / "post")
    # the BTDF shape is left out here (the CI budget): test_posterior covers it, with its predictive rings
    base = ["sample", data_file, "--out", out, "--gamma", "1.5", "--preset", "quick", "--no-modes", "--joint-shape", "off", "--json"]
    code, doc = _run(capsys, base + ["--max-steps", "200", "--ess", "100000"])
    assert code == EXIT_NOT_CONVERGED  # an ESS of 1e5 in 200 steps is impossible, and the exit status says so
    (entry,) = doc["wavelengths"]
    assert entry["wavelength_nm"] == 560.0 and not entry["converged"] and entry["steps"] == 200
    for k in ("mu", "kappa", "g", "mean_cosine"):
        for field in ("median", "q05", "q95", "r_hat", "ess"):
            assert np.isfinite(entry[k][field]), (k, field)
        assert entry[k]["q05"] <= entry[k]["median"] <= entry[k]["q95"]
    assert entry["gamma"]["verdict"] == "fixed" and entry["gamma"]["median"] == 1.5
    assert entry["shape_plate"] is None  # --joint-shape off, though these plates are thin
    assert os.path.exists(os.path.join(out, "fit.nc")) and os.path.exists(os.path.join(out, "posterior_560nm.nc"))
    # a rerun with the same settings does nothing new; continuing extends the chain
    code, again = _run(capsys, base + ["--max-steps", "200", "--ess", "100000"])
    assert again["wavelengths"] == doc["wavelengths"]
    code, more = _run(capsys, base + ["--max-steps", "400", "--ess", "100000", "--resume-unconverged"])
    assert more["wavelengths"][0]["steps"] == 400
    # other settings in the same folder are refused, naming the folder
    code, err = _run(capsys, base[:-1] + ["--seed", "5", "--max-steps", "200"])
    assert code == 2 and "other data or settings" in err
    code, rep = _run(capsys, ["report", out, "--json"])
    assert code == 0
    page = open(rep["report"]).read()
    assert "560 nm" in page and "corner_560nm.png" in page and "Correlations" in page and "integral R and T only" in page
    # the prior box the last chain ran in, and whether its default bounds moved out (the report says so)
    last = more["wavelengths"][0]
    box = last["prior"]["prior"]
    for k in ("mu", "kappa", "g"):
        assert box[k][0] <= last[k]["q05"] <= last[k]["q95"] <= box[k][1], (k, box[k])
    assert ("moved out" in page) == bool(last["prior"]["prior_moves"])
    for name in ("corner_560nm.png", "predictive_560nm.png"):
        assert os.path.getsize(os.path.join(out, name)) > 1000


def test_sample_bad_input_names_the_field(capsys, data_file, tmp_path):
    argv = ["sample", data_file, "--out", str(tmp_path / "x"), "--prior", "mu=0.3:0.1", "--gamma", "1.5", "--preset", "quick"]
    assert main(argv) == 2
    assert "prior mu" in capsys.readouterr().err
    assert main(["sample", data_file, "--out", str(tmp_path / "y"), "--prior", "alpha=1:2"]) == 2
    assert "mu, kappa, g or gamma" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nothing")]) == 2
    assert "neither a sample folder" in capsys.readouterr().err
