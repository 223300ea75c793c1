"""The README's commands for one's own measurements run exactly as written, and
the example file they use fits to parameters near the ones that made it."""

import json
import pathlib
import re
import shlex
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _section_commands(title: str) -> list[list[str]]:
    text = (ROOT / "README.md").read_text()
    section = text.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```bash\n(.*?)```", section, flags=re.S)
    return [shlex.split(line) for b in blocks for line in b.splitlines() if line.startswith(".venv/bin/vsjax ")]


@pytest.mark.many_walks
def test_own_measurements_commands_as_written(tmp_path):
    commands = _section_commands("Your own measurements")
    assert [c[1] for c in commands] == ["validate", "fit"]
    (tmp_path / "vsjax" / "data").mkdir(parents=True)
    shutil.copy(ROOT / "vsjax" / "data" / "example_plates.csv", tmp_path / "vsjax" / "data")
    for argv in commands:
        done = subprocess.run([sys.executable, "-m", "vsjax.cli", *argv[1:]], cwd=tmp_path, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
    # again with --json: the finished result is resumed, nothing refitted; design.md's keys
    done = subprocess.run([sys.executable, "-m", "vsjax.cli", *commands[1][1:], "--json"], cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode == 0 and "resuming: 2 of 2" in done.stderr
    doc = json.loads(done.stdout)
    assert doc["settings"]["gamma"] == 1.5 and [e["wavelength_nm"] for e in doc["wavelengths"]] == [550.0, 600.0]
    # the example was made with mu 0.12, kappa 0.002, g 0.75 (2 percent noise, two plates of h/mu 7 and 13):
    # the fit's reported sigma holds the truth
    for e in doc["wavelengths"]:
        for key in ("mu", "kappa", "g", "gamma", "mean_cosine", "phi", "status", "mu_sigma"):
            assert key in e
        assert e["gamma"] == 1.5 and e["status"] == "converged"
        for k, truth in (("mu", 0.12), ("kappa", 0.002), ("g", 0.75)):
            assert abs(e[k] - truth) < 4 * e[f"{k}_sigma"], (e["wavelength_nm"], k, e[k], e[f"{k}_sigma"])
