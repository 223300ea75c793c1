"""Several processes as one set of devices (`vsjax.cluster`, `jax.distributed`).

Reference: the same walk in one process on one device.  Two processes of one
device each share out the photons and add the counts, so the result must be
the one-device result exactly (float64; the integer counts are the same)."""

import json
import os

import vsjax
from vsjax import _files
from vsjax.cli import main
from vsjax.cluster import launch

PLATE = ["--thickness", "1.55", "--n", "1.495", "--mu", "0.155", "--kappa", "0.001", "--g", "0.75"]


def test_two_processes_give_the_result_of_one():
    done = launch(["forward", *PLATE, "--photons", "20000", "--steps", "2000", "--devices", "2", "--json"], 2, timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)  # stdout holds only the JSON (the collectives log to stderr)
    one = vsjax.forward(1.55, 1.495, 0.155, 0.001, 0.75, photons=20000, steps=2000)
    for key in ("R", "T", "A", "R_stderr", "T_stderr"):
        assert result[key] == float(getattr(one, key)), key
    assert result["steps_per_photon"] == float(one.steps_per_photon) and result["settings"]["devices"] == 2


def test_an_incomplete_cluster_description_is_refused(monkeypatch, capsys):
    monkeypatch.setenv("VSJAX_COORDINATOR", "localhost:1")
    monkeypatch.delenv("VSJAX_PROCESSES", raising=False)
    assert main(["forward", *PLATE, "--photons", "10"]) == 2
    assert "VSJAX_PROCESSES" in capsys.readouterr().err
    monkeypatch.setenv("VSJAX_PROCESSES", "2")
    monkeypatch.setenv("VSJAX_PROCESS_ID", "2")
    assert main(["forward", *PLATE, "--photons", "10"]) == 2
    assert "VSJAX_PROCESS_ID = 2 must be within [0, VSJAX_PROCESSES - 1 = 1]" in capsys.readouterr().err


def test_other_processes_write_under_names_of_their_own(monkeypatch, tmp_path):
    moves = []
    real = os.replace
    monkeypatch.setattr(os, "replace", lambda a, b: (moves.append(os.path.basename(a)), real(a, b)))
    for rank in ("0", "3"):
        monkeypatch.setenv("VSJAX_PROCESS_ID", rank)
        _files.write_text(str(tmp_path / "r.json"), "{}")
    assert moves == ["r.json.tmp", "r.json.rank3.tmp"]
    assert (tmp_path / "r.json").read_text() == "{}"
