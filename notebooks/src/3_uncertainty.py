# %% [markdown]
# # Uncertainty and uniqueness: posteriors, trade-offs, what a second plate buys
#
# A virtual sample (known truth) of two thin plates, measured with the
# paper's 7 percent accuracy and scale factors up to 3 percent: the point fit,
# then the posterior over (mu, kappa, g) with emcee on an emulator of the walks.
# Small settings keep the notebook quick (the suite runs it with VSJAX_SLOW=1); `SampleSettings()` and
# the `standard` preset are what `vsjax sample` uses by default.

# %%
import dataclasses

import numpy as np

from vsjax._design import Design, compare_designs, plot_designs
from vsjax._instrument import Goniometer
from vsjax._posterior import SAMPLE_PRESETS
from vsjax._sampling import sample_dataset, starts_from_fit
from vsjax._sweep import fit_dataset
from vsjax._synth import Noise, synthesize
from vsjax._fit import FitSettings
from vsjax.report import plot_corner

TRUTH = dict(mu=0.1, kappa=0.01, g=0.7, gamma=1.5)
PLATES = {"a": 0.2, "b": 0.3}  # h/mu 2 and 3
gon = Goniometer.from_points(np.arange(5.0, 90, 10.0), np.arange(30.0, 180, 60.0), incidence_deg=(0.0, 10.0, 20.0, 30.0, 45.0))
ds = synthesize(TRUTH, [560.0], PLATES, goniometer=gon, brdf_incidences=(10.0, 20.0, 30.0, 45.0), btdf_incidences=(0.0,),
                photons=10_000, steps=400, seed=4, noise=Noise(rel=0.07, scale_max=0.03, seed=2))
fit = fit_dataset(ds, gamma=1.5, settings=FitSettings(photons=4000, photons_start=1000, steps=400, restarts=0, rtol=3e-3),
                  central_starts=1, joint_shape=False)
print({k: round(float(fit[k].values[0]), 4) for k in ("mu", "kappa", "g")})

# %%
import tempfile

SETTINGS = dataclasses.replace(SAMPLE_PRESETS["quick"], photons=2000, steps=400, points=40, validation=6, target_ess=150,
                               max_steps=6000)
folder = tempfile.mkdtemp(prefix="vsjax-nb-")
doc = sample_dataset(ds, starts_from_fit(fit), SETTINGS, out=folder, gamma=1.5, check_modes=False)
(entry,) = doc["wavelengths"]
for k in ("mu", "kappa", "g", "mean_cosine"):
    e = entry[k]
    print(f"{k:>12}: median {e['median']:.4g}, 90 % [{e['q05']:.4g}, {e['q95']:.4g}], {e.get('verdict', '')}")
print(entry["status"])

# %% [markdown]
# The truth lies inside the 95 percent intervals, and the correlation matrix
# shows the trade-off the paper discusses: a longer mean free path is
# compensated by more absorption per interaction (kappa) and by a less
# forward phase function.

# %%
for k in ("mu", "kappa", "g"):
    assert entry[k]["q025"] <= TRUTH[k] <= entry[k]["q975"], k
names = entry["correlation"]["names"]
C = np.array(entry["correlation"]["matrix"])
print(names)
print(C.round(2))

# %%
import arviz as az

idata = az.from_netcdf(f"{folder}/posterior_560nm.nc", engine="h5netcdf")
plot_corner(idata)

# %% [markdown]
# ## What more plates buy
#
# `compare_designs` simulates the expected (noise-free) integrals of a candidate
# set of plates and samples the posterior they allow at the same accuracy:
# which measurement pins which parameter, before anyone cuts a sample.  Here
# one plate against three (0.2, 0.3, 0.5 mm), at 10 and 30 degrees, with small
# emulator and sampler settings; three plates pin mu, kappa and the mean
# cosine more tightly.

# %%
from vsjax._posterior import SampleSettings

small = SampleSettings(photons=1000, steps=400, points=40, degree=3, kappa_nodes=5, kappa_degree=4, validation=4, walkers=24,
                       thin=2, chunk=1000, max_steps=2000, target_ess=300)
designs = [Design("0.3 mm only", {"b": 0.3}, (10.0, 30.0)), Design("0.2 + 0.3 + 0.5 mm", {"a": 0.2, "b": 0.3, "c": 0.5}, (10.0, 30.0))]
rows = compare_designs(dict(TRUTH, gamma=2.0), designs, small, data_photons=10_000)
for r in rows:
    print(r["design"], {k: f"{100 * r[k]['relative_width90']:.0f} %" for k in ("mu", "kappa", "g", "mean_cosine")})
one, three = rows
for k in ("mu", "kappa", "mean_cosine"):
    assert three[k]["width90"] < one[k]["width90"], k
plot_designs(rows)

# %% [markdown]
# ## What the thin plate's BTDF shape buys
#
# With Gamma sampled too, the integrals of these two plates leave the mean
# cosine, and with it mu and g, loosely pinned (the mu-g valley).  The 0.2 mm
# plate (h/mu 2) is thin enough for its normal-incidence BTDF shape to carry
# information, and `vsjax sample` puts that shape into the likelihood by
# default there (`--joint-shape auto`).  The same designs, without the shape
# and with it (the shape's nine rings of 10 degrees, each at the declared 7
# percent):

# %%
designs = [Design("integrals only", PLATES, joint_shape=False), Design("integrals + BTDF shape of the 0.2 mm plate", PLATES)]
rows = compare_designs(dict(TRUTH, gamma=2.0), designs, small, data_photons=10_000)
for r in rows:
    print(r["design"], {k: f"{100 * r[k]['relative_width90']:.0f} %" for k in ("mu", "g", "gamma", "mean_cosine")})
plain, shaped = rows
assert plain["shape_plate"] is None and shaped["shape_plate"] == "a"
for k in ("mu", "mean_cosine"):
    assert shaped[k]["width90"] < 0.5 * plain[k]["width90"], k
for k in ("g", "gamma"):
    assert shaped[k]["width90"] <= plain[k]["width90"], k
plot_designs(rows)

# %% [markdown]
# The shape pins the mean cosine several times more tightly, and mu with it;
# g and Gamma less, and Gamma only a little at nine coarse rings of 7 percent:
# at a fixed mean cosine, Gamma changes the shape by a few percent per ring.  A goniometer with
# finer theta steps (more rings) tells more; `compare_designs(...,
# exits=VIRTUAL_EXITS)` simulates the virtual rig's 2.5 degrees, and
# `benchmarks/plates.py` does so for the bundled material.
