"""The paper's outer search for Gamma where plates are thin enough to feel it
(a file of its own: the longest single test of the inverse procedure, so the
two CI workers can share it out with test_fit.py's others)."""

import json

import numpy as np
import pytest

from vsjax._fit import FitSettings
from vsjax._instrument import Goniometer
from vsjax._sweep import fit_dataset
from vsjax._synth import synthesize

DATA_PHOTONS = 20_000  # test_fit.py's


@pytest.mark.many_walks
def test_gamma_search_on_thin_plates_excludes_the_wrong_gamma():
    """Plates of h/mu 2 and 3, where the normal-incidence BTDF shape feels Gamma
    (the fit issue's numbers), Gamma 2.5, data without added noise: the search
    (the BTDF shape joined to the inner fits) puts Gamma 1.5 far above the
    profile's minimum (more than 5 of its noise units; 10-20 measured on three
    seeds), and the truth lies within the range chi^2 does not exclude.

    At this budget (4e3 photons) whether it calls Gamma determined is a coin
    toss: between 2.5 and 3.5 chi^2 moves by less than the scatter of where the
    inner fits stop along their valley (measured on three seeds: determined on
    one, before and after a change that only moved float rounding; after the
    angular sums became exact, 2026-12-21, determined here, 2.27 in [2.04,
    2.49]).  Then the interval is one of 68 percent (chi^2 + 1), which misses
    the truth on a third of the seeds: the truth must lie within two
    half-widths (95 percent)."""
    truth = dict(mu=0.1, kappa=0.01, g=0.7, gamma=2.5)
    gon = Goniometer.from_points(np.arange(5.0, 90, 10.0), np.arange(30.0, 180, 60.0), incidence_deg=(0.0, 10.0, 20.0, 30.0, 45.0))
    plates = {"a": 0.2, "b": 0.3}  # h/mu 2 and 3
    ds = synthesize(truth, [560.0], plates, goniometer=gon, brdf_incidences=(10.0, 20.0, 30.0, 45.0), btdf_incidences=(0.0,),
                    photons=DATA_PHOTONS, steps=400, seed=2, precision="float32",
                    tail_lanes=0)  # walked once: the tail phases would cost 14 s of compiling
    settings = FitSettings(photons=4000, photons_start=1000, steps=400, restarts=0, rtol=3e-3)
    res = fit_dataset(ds, settings=settings, central_starts=1, gamma_grid=(1.5, 2.5, 3.5))
    gs = json.loads(res.attrs["gamma_search"])
    chi2 = dict(zip(gs["grid"], gs["chi2"]))
    assert chi2[1.5] - min(gs["chi2"]) > 5 * gs["noise"], gs
    lo, hi = gs["interval"]
    if gs["determined"]:  # a 68 percent interval: the truth within two half-widths (95 percent)
        assert abs(gs["gamma"] - truth["gamma"]) < 2 * (hi - lo) / 2, gs
    else:  # the range chi^2 does not exclude
        assert lo <= truth["gamma"] <= hi, gs
    # the profile's noise was measured on streams of their own at every grid value
    assert len(gs["repeats"]) == len(gs["grid"]) and gs["noise"] > 0, gs
    assert all(len(set(r)) == len(r) and gs["chi2"][k] not in r for k, r in enumerate(gs["repeats"])), gs
    assert float(res["gamma"].values[0]) == gs["gamma"]
