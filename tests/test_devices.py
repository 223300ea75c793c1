"""Photons shared out across JAX devices (`_devices.py`): the same counts as
one device, bitwise, angular tallies too (added as integers); a clear error for a
device count JAX does not have."""

import json
import os
import subprocess
import sys

import pytest

import vsjax
from vsjax._fit import FitSettings

# run with two forced host devices: XLA reads the flag once, when JAX starts
_TWO_DEVICES = r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import vsjax
from vsjax._dataset import read_dataset
from vsjax._fit import evaluate
from vsjax._objective import build_scene

assert len(jax.devices()) == 2, jax.devices()
out = {}
# odd photon count: the two shares differ by one; oblique incidence: azimuth
# and angular tallies
kw = dict(thickness=1.55, n=1.495, mu=0.155, kappa=0.01, g=0.75, incidence=45.0, photons=1201, steps=300,
          grid=vsjax.AngularGrid())
one, two = (vsjax.forward(**kw, devices=d) for d in (1, 2))
out["forward_equal"] = {k: float(getattr(one, k)) == float(getattr(two, k))
                        for k in ("R", "T", "A", "residual", "R_stderr", "T_stderr", "steps_per_photon")}
scale = float(np.max(np.asarray(one.brdf)))
out["brdf_rel_diff"] = float(np.max(np.abs(np.asarray(one.brdf) - np.asarray(two.brdf)))) / scale
# the fit's path: every configuration of a scene in one compiled call, with the
# instrument's masks (goniometer integrals)
ds = read_dataset(sys.argv[1])
scenes = [build_scene(ds, 560.0, photons=400, steps=200, source="goniometer", devices=d, precision="float64",
                      plates=[str(ds["plate"].values[0])], angles=[10.0, 45.0])
          for d in (1, 2)]
a, b = (evaluate(s, 0.155, None, 0.75, 1.5, 400) for s in scenes)
out["scene_R_equal"] = bool(np.array_equal(a[1], b[1])) and bool(np.array_equal(a[2], b[2]))
out["scene_kappa_equal"] = a[0] == b[0]
# float32 with rough faces (the general step): bit for bit, angular sums too
rough = vsjax.Rough(vsjax.Beckmann(0.1))
one, two = (vsjax.forward(**dict(kw, photons=200_000), precision="float32", front=rough, back=rough, devices=d) for d in (1, 2))
out["rough_float32_equal"] = bool(np.array_equal(np.asarray(one.btdf), np.asarray(two.btdf))) and float(one.R) == float(two.R)
try:
    vsjax.forward(1.0, 1.5, 0.1, 0.0, 0.5, photons=100, steps=10, devices=3)
    out["three"] = "accepted"
except ValueError as err:
    out["three"] = str(err)
print(json.dumps(out))
"""


@pytest.mark.skipif(os.environ.get("VSJAX_SLOW") != "1", reason="39 s: run with VSJAX_SLOW=1 (the CI budget; "
                    "tests/test_cluster.py shares photons across two devices of two processes and checks the same counts)")
def test_two_devices_give_the_counts_of_one():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    data = os.path.join(os.path.dirname(vsjax.__file__), "data", "pmma_virtual.nc")
    done = subprocess.run([sys.executable, "-c", _TWO_DEVICES, data], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert all(out["forward_equal"].values()), out["forward_equal"]
    assert out["brdf_rel_diff"] == 0.0  # the angular sums are added as integers
    assert out["scene_R_equal"] and out["scene_kappa_equal"]
    assert out["rough_float32_equal"]
    assert out["three"].startswith("devices = 3 must be an integer within [1, 2]"), out["three"]


@pytest.mark.parametrize("bad", [0, 2, 1.5, True])
def test_a_device_count_this_machine_lacks_is_refused(bad):
    with pytest.raises(ValueError, match=r"^devices = .* must be an integer within \[1, 1\]"):
        vsjax.forward(1.0, 1.5, 0.1, 0.0, 0.5, photons=100, steps=10, devices=bad)
    with pytest.raises(ValueError, match=r"^devices = "):
        FitSettings(devices=bad)


_PARALLEL = r"""
import json, sys
import jax
import numpy as np
import vsjax
from vsjax._instrument import Goniometer
from vsjax._posterior import SampleSettings
from vsjax._sampling import sample_dataset
from vsjax._fit import FitSettings
from vsjax._sweep import fit_dataset
from vsjax._synth import Noise, synthesize

truth = dict(mu=0.1, kappa=0.01, g=0.7, gamma=2.0)
if sys.argv[2] == "all":  # a goniometer's BRDF/BTDF, as the demo's data
    gon = Goniometer.from_points(np.arange(5.0, 90, 20.0), np.arange(30.0, 180, 60.0), incidence_deg=(0.0, 10.0, 20.0, 30.0, 45.0))
    ds = synthesize(truth, [520.0, 560.0, 600.0], {"a": 0.2}, goniometer=gon, brdf_incidences=(10.0, 20.0, 30.0, 45.0),
                    btdf_incidences=(0.0,), photons=2000, steps=300, seed=3, precision="float32",
                    noise=Noise(rel=0.07, scale_max=0.03, seed=1))
else:  # integral R and T (with 7 percent noise): no angular walks to compile, 16 s less of the CI budget
    angles = (10.0, 20.0, 30.0, 45.0)
    est = vsjax.forward_batch([dict(thickness=0.2, n=1.495, **truth, incidence=a) for a in angles], photons=2000, steps=300,
                              precision="float32")
    rng = np.random.default_rng(1)
    R, T = (np.array([float(getattr(e, q)) for e in est]) * (1 + 0.07 * rng.standard_normal((1, 3, 4))) for q in "RT")
    ds = vsjax.make_dataset({"a": 0.2}, [520.0, 560.0, 600.0], incidence_deg=np.asarray(angles), R=R, T=T, n=1.495)
tiny = SampleSettings(photons=300, steps=300, points=40, degree=3, kappa_nodes=5, kappa_degree=4, validation=8, walkers=16,
                      thin=2, chunk=100, max_steps=200, target_ess=10_000)
starts = {w: dict(truth) for w in (520.0, 600.0)}
quick = FitSettings(photons=300, photons_start=300, steps=300, restarts=0)
fits = [fit_dataset(ds, gamma=2.0, settings=quick, central_starts=1, parallel=p) for p in (1, 2)]
out = {"fit_equal": [bool(np.array_equal(fits[0][k].values, fits[1][k].values)) for k in ("mu", "kappa", "g", "phi", "evaluations")]}
if sys.argv[2] == "all":
    docs = [sample_dataset(ds, starts, tiny, out=f"{sys.argv[1]}/p{p}", gamma=2.0, check_modes=False, parallel=p) for p in (1, 2)]
    keys = ("mu", "kappa", "g", "mean_cosine")
    out["equal"] = [[e1[k] == e2[k] for k in keys] + [e1["steps"] == e2["steps"]] for e1, e2 in zip(*(d["wavelengths"] for d in docs))]
    try:
        sample_dataset(ds, starts, tiny, out=f"{sys.argv[1]}/p3", parallel=3)
    except ValueError as err:
        out["three"] = str(err)
print(json.dumps(out))
"""


def _parallel(tmp_path, what):
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, "-c", _PARALLEL, str(tmp_path), what], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_the_sweeps_two_sides_at_once_give_the_results_of_one_after_the_other(tmp_path):
    """`parallel=2` (the default of `vsjax demo` on 2 or more cores): the
    sweep's two sides fitted at once, each on a device of its own, give the
    fitted parameters, Phi and evaluations of one wavelength at a time."""
    assert _parallel(tmp_path, "fit")["fit_equal"] == [True] * 5


@pytest.mark.skipif(os.environ.get("VSJAX_SLOW") != "1", reason="about 70 s: run with VSJAX_SLOW=1 (the CI budget)")
def test_wavelengths_on_two_devices_give_the_results_of_one_at_a_time(tmp_path):
    """`parallel=2`: two wavelengths sampled at once, each on a device of its
    own: every posterior summary (medians, intervals, diagnostics, steps) is
    that of one wavelength at a time; a third wavelength slot is refused."""
    out = _parallel(tmp_path, "all")
    assert out["fit_equal"] == [True] * 5
    assert out["equal"] == [[True] * 5] * 2
    assert "parallel = 3 must be an integer within [1, 2]" in out["three"]


def test_the_demo_takes_two_cpu_devices_for_the_sides_where_the_cpu_has_two_cores():
    """`vsjax demo`'s default --parallel, decided before JAX starts: 2 on a CPU
    of 2 or more cores (two CPU devices made), 1 in a cluster or where JAX has
    already started with one device."""
    import jax

    from vsjax.cli import _sides_at_once

    run = "import jax; from vsjax.cli import _sides_at_once; print(_sides_at_once(False), len(jax.devices()))"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    done = subprocess.run([sys.executable, "-c", run], capture_output=True, text=True, env={**env, "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 0, done.stderr[-2000:]
    want = "2 2" if (os.cpu_count() or 1) >= 2 else "1 1"
    assert done.stdout.split() == want.split()
    assert _sides_at_once(clustered=True) == 1
    here = 2 if (os.cpu_count() or 1) >= 2 and jax.default_backend() == "cpu" and len(jax.devices()) >= 2 else 1
    assert _sides_at_once(False) == here  # this process's backend has started: its devices stay
