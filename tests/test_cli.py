"""The `vsjax` command line (design.md "Interfaces that stay stable")."""

import json
import shutil
import subprocess
import sys

import pytest

from vsjax.cli import main

PLATE = ["--thickness", "1.55", "--n", "1.495", "--mu", "0.155", "--kappa", "0.001", "--g", "0.75"]
SMALL = ["--photons", "2000", "--steps", "500"]
KEYS = ("R", "T", "R_specular", "T_direct", "A", "residual")


def _json(capsys, argv):
    assert main(argv) == 0
    out = capsys.readouterr().out
    return json.loads(out)


def test_forward_json_has_every_key_and_settings(capsys):
    result = _json(capsys, ["forward", *PLATE, *SMALL, "--seed", "3", "--json"])
    for key in KEYS:
        assert 0 <= result[key] <= 1 and result[f"{key}_stderr"] >= 0
    assert abs(sum(result[k] for k in ("R", "T", "A", "residual")) - 1) < 1e-6
    s = result["settings"]
    assert s["seed"] == 3 and s["photons"] == 2000 and s["steps"] == 500 and s["vsjax_version"]
    assert s["thickness"] == 1.55 and s["gamma"] == 1.5 and s["precision"] == "float64"


def test_one_forward_walks_without_tail_phases_unless_told(capsys, monkeypatch):
    """`vsjax forward` of one case walks once: no tail phases (a smaller
    program), unless `VSJAX_TAIL_LANES` is set; the numbers are the same (the
    counts do not depend on it)."""
    from vsjax import _estimate
    from vsjax._walk import TAIL_ENV

    seen, real = [], _estimate.forward_batch
    monkeypatch.setattr(_estimate, "forward_batch", lambda *a, **k: seen.append(k["tail_lanes"]) or real(*a, **k))
    monkeypatch.delenv(TAIL_ENV, raising=False)
    once = _json(capsys, ["forward", *PLATE, *SMALL, "--json"])
    monkeypatch.setenv(TAIL_ENV, "32")
    told = _json(capsys, ["forward", *PLATE, *SMALL, "--json"])
    assert seen == [0, None]
    assert once["R"] == told["R"] and once["T"] == told["T"]


def test_forward_auto_meets_its_target(capsys):
    """`--preset auto`: more photons than the pilot's 10 000, as many as bring the
    relative standard errors of R and T under --target; the walks capped at the
    first 500-step chunk where the residual is a tenth of the smaller stderr."""
    result = _json(capsys, ["forward", *PLATE, "--preset", "auto", "--target", "0.004", "--json"])
    assert result["photons"] > 10_000 and result["photons"] % 10_000 == 0
    assert max(result[f"{k}_stderr"] / result[k] for k in ("R", "T")) <= 0.004
    assert result["step_cap"] % 500 == 0
    assert result["residual"] <= 0.1 * min(result["R_stderr"], result["T_stderr"])
    assert result["settings"]["preset"] == "auto" and result["settings"]["target"] == 0.004


def test_same_seed_same_json(capsys):
    a = _json(capsys, ["forward", *PLATE, *SMALL, "--json"])
    b = _json(capsys, ["forward", *PLATE, *SMALL, "--json"])
    assert a == b


@pytest.mark.parametrize(
    "option,value,field",
    [
        ("--thickness", "-1", "thickness"),
        ("--thickness", "nan", "thickness"),
        ("--mu", "0", "mu"),
        ("--kappa", "1.5", "kappa"),
        ("--g", "1", "g"),
        ("--gamma", "0", "gamma"),
        ("--n", "0.5", "n"),
        ("--incidence", "90", "incidence"),
        ("--photons", "0", "photons"),
        ("--steps", "0", "steps"),
        ("--steps", "many", "steps"),
        ("--target", "0", "target"),
        ("--precision", "float16", "precision"),
        ("--front", "beckmann:-0.1", "front"),
        ("--front", "ggx:abc", "front"),
        ("--front", "table:relief.csv", "front"),
        ("--back", "velvet", "back"),
    ],
)
def test_bad_values_exit_2_naming_the_field(capsys, option, value, field):
    argv = ["forward", *PLATE, *SMALL, "--json"]
    if option in argv:
        i = argv.index(option)
        argv[i + 1] = value
    else:
        argv += [option, value]
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert field in captured.err


def test_missing_parameter_exits_2(capsys):
    assert main(["forward", "--thickness", "1", "--n", "1.5", "--mu", "0.1", "--kappa", "0"]) == 2
    assert "g is required" in capsys.readouterr().err


def test_cases_file_gives_one_object_per_row_in_order(capsys, tmp_path):
    path = tmp_path / "cases.csv"
    path.write_text(
        "# three plates of one material\n"
        "thickness,mu,incidence\n"
        "1.55,0.155,0\n"
        "1.98,0.155,30\n"
        "3.15,0.155,45\n"
    )
    results = _json(capsys, ["forward", "--n", "1.495", "--kappa", "0.001", "--g", "0.75", *SMALL,
                             "--cases", str(path), "--json"])
    assert [r["settings"]["thickness"] for r in results] == [1.55, 1.98, 3.15]
    assert [r["settings"]["incidence"] for r in results] == [0.0, 30.0, 45.0]
    # thicker plates transmit less
    assert results[0]["T"] > results[1]["T"] > results[2]["T"]


def test_cases_file_errors_name_the_row_and_column(capsys, tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("thickness,mu\n1.55,0.155\n1.98,abc\n")
    assert main(["forward", "--n", "1.5", "--kappa", "0", "--g", "0.5", *SMALL, "--cases", str(path)]) == 2
    err = capsys.readouterr().err
    assert "row 3" in err and "mu" in err
    path.write_text("thickness,colour\n1.55,red\n")
    assert main(["forward", "--n", "1.5", "--kappa", "0", "--g", "0.5", "--mu", "0.1", "--cases", str(path)]) == 2
    assert "colour" in capsys.readouterr().err


def test_installed_command_prints_only_json_on_stdout():
    exe = shutil.which("vsjax") or shutil.which("vsjax", path=str(__import__("pathlib").Path(sys.executable).parent))
    if exe is None:
        pytest.fail("the vsjax console script is not installed (pip install -e .)")
    run = subprocess.run([exe, "forward", *PLATE, *SMALL, "--json"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert set(KEYS) <= set(json.loads(run.stdout))
    bad = subprocess.run([exe, "forward", *PLATE, "--kappa", "2"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "kappa" in bad.stderr and bad.stdout == ""


def test_rough_faces_from_the_command_line(capsys):
    """`beckmann:ALPHA` and `ggx:ALPHA` faces run, close energy and report no
    mirror reflection (a rough front has none)."""
    result = _json(capsys, ["forward", *PLATE, *SMALL, "--front", "ggx:0.2", "--back", "beckmann:0.1", "--json"])
    assert result["R_specular"] == 0 and result["settings"]["front"] == "ggx:0.2"
    assert abs(sum(result[k] for k in ("R", "T", "A", "residual")) - 1) < 1e-6


def test_demo_time_left_ignores_stages_found_done(monkeypatch, capsys):
    """The demo's estimate of the time left scales by the pace of the stages
    that did their work; a stage found done (a resumed demo) does not make
    the machine look fast."""
    from vsjax import cli

    clock = [0.0]
    monkeypatch.setattr(cli.time, "perf_counter", lambda: clock[0])
    st = cli._Stages(dict(fit=100.0, model=80.0, sample=100.0))
    for name, took in (("fit", 1.0), ("model", 160.0)):  # the fit resumed; the model at half the pace
        st.start(name, name)
        clock[0] += took
        st.finish()
    st.start("sample", "sample")
    left = [float(line.split("about ")[1].split(" min")[0]) for line in capsys.readouterr().err.splitlines()]
    # 280 s at the start; 180 s after the resumed fit (no pace yet); then twice 100 s
    assert left == [round(280 / 60, 1), round(180 / 60, 1), round(200 / 60, 1)], left
