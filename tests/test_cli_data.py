"""The data commands of the CLI: validate, synth, fit (design.md's stable interfaces)."""

import json

import pytest

from vsjax.cli import main

HEADER = "plate,thickness_mm,wavelength_nm,incidence_deg,quantity,theta_deg,phi_deg,value,rel_uncertainty\n"


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_validate_good_and_bad(tmp_path, capsys):
    good = tmp_path / "good.csv"
    good.write_text(HEADER + "p1,1.5,560,10,R,,,0.4,\np1,1.5,560,10,T,,,0.3,\n")
    code, out, _ = run(capsys, "validate", str(good), "--n", "1.495", "--json")
    assert code == 0
    assert json.loads(out)["errors"] == []
    bad = tmp_path / "bad.csv"
    bad.write_text(HEADER + "p1,1500,560,10,R,,,0.4,\np1,1500,560,10,X,,,0.3,\n")
    code, out, err = run(capsys, "validate", str(bad))
    assert code == 2
    assert "bad.csv" in out and "row 2" in out and "row 3" in out
    assert "thickness" in out and "quantity" in out


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "tiny.nc"
    code = main([
        "synth", "--out", str(path), "--mu", "0.1", "--kappa", "0.01", "--g", "0.7", "--gamma", "1.5",
        "--wavelengths", "560", "--plates", "0.2,0.3", "--photons", "3000", "--steps", "300", "--json",
    ])
    assert code == 0
    return path


def test_synth_writes_a_valid_dataset(tiny_dataset, capsys):
    code, out, _ = run(capsys, "validate", str(tiny_dataset), "--json")
    assert code == 0
    summary = json.loads(out)["summary"]
    assert summary and json.dumps(summary).count("560") >= 1


def test_synth_bad_option_names_the_field(tmp_path, capsys):
    code, _, err = run(capsys, "synth", "--out", str(tmp_path / "x.nc"), "--noise", "-1", "--wavelengths", "560")
    assert code == 2 and "noise" in err
    code, _, err = run(capsys, "synth", "--out", str(tmp_path / "x.nc"), "--wavelengths", "700:400:10")
    assert code == 2 and "wavelengths" in err


# `vsjax fit --json` (design.md's keys, resumption) is tested on the README's own command in test_readme.py


def test_fit_bad_input_exits_2(tiny_dataset, tmp_path, capsys):
    code, _, err = run(capsys, "fit", str(tmp_path / "missing.csv"))
    assert code == 2 and "missing.csv" in err
    code, _, err = run(capsys, "fit", str(tiny_dataset), "--gamma", "1.5", "--wavelengths", "999")
    assert code == 2 and "wavelengths" in err


def test_relief_from_the_bundled_peak(tmp_path, capsys):
    """The bundled sample's relief is Beckmann 0.05: the peak gives it back."""
    from vsjax.data import default_dataset_path

    table = tmp_path / "relief.csv"
    code, out, err = run(capsys, "relief", default_dataset_path(), "--out", str(table), "--figure", str(tmp_path / "p.png"), "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["alpha_rms"] == pytest.approx(0.05, rel=0.1)
    assert doc["converged"] and table.exists() and (tmp_path / "p.png").exists()
    from vsjax import Tabulated

    assert Tabulated.from_file(str(table)).alpha == pytest.approx(doc["alpha_rms"], rel=1e-3)
