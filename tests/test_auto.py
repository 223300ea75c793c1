"""The `auto` preset (`_fit.auto_settings`): the model's standard error meets
its stated fraction of the data's uncertainty, measured over seeds, and the
step cap leaves no visible truncation.  (`benchmarks/tradeoff.py` runs the
same check on the bundled dataset at the default fraction.)"""

import math
import os

import numpy as np
import pytest

import vsjax
from vsjax._fit import auto_settings, evaluate
from vsjax._objective import build_scene

DATA = os.path.join(os.path.dirname(vsjax.__file__), "data", "example_plates.csv")
START = dict(mu=0.1, kappa=0.01, g=0.7)


@pytest.fixture(scope="module")
def ds():
    return vsjax.read_dataset(DATA, n=1.495)


def test_auto_photons_meet_the_target_over_seeds(ds):
    fraction = 1.0  # a coarse target keeps the test small; the rule is the same at 0.1
    make = lambda photons, steps, seed=0: build_scene(ds, 550.0, photons=photons, steps=steps, seed=seed)
    settings, report = auto_settings(make, 1.5, START, fraction=fraction)
    # the step cap: the first 500-step chunk where the weight left inside is below a tenth of the target
    assert settings.steps % 500 == 0 and report["residual_max"] <= 0.1 * report["target_stderr_min"]
    u = np.asarray(report["relative_uncertainty"])
    seeds = 8
    values = []
    for seed in range(1, seeds + 1):  # other seeds than the pilot's
        scene = make(settings.photons, settings.steps, seed)
        _, R, T, *_ = evaluate(scene, START["mu"], START["kappa"], START["g"], 1.5, settings.photons)
        values.append(np.concatenate([np.asarray(R), np.asarray(T)]))
    values = np.array(values)
    target = fraction * u * values.mean(0)
    # pooled (spread / target)^2 over the configurations: at most 1 if every
    # value meets its target; R and T of a configuration are correlated, so
    # count C (not 2C) independent spreads of seeds - 1 degrees of freedom
    pooled = float(np.mean((values.std(0, ddof=1) / target) ** 2))
    dof = (values.shape[1] // 2) * (seeds - 1)
    assert pooled < 1 + 4 * math.sqrt(2 / dof), (pooled, settings.photons)
    # and not wildly more photons than needed (the 10 percent margin, the worst configuration)
    assert pooled > 0.2, (pooled, settings.photons)



def test_sample_auto_sizes_the_emulator_as_the_fit_does():
    """`vsjax sample --preset auto`: the emulator's walks take the fit's auto
    photons and step cap (never fewer photons than the standard preset's, whose
    calibration is measured) and the standard sampler budget; a pilot already
    run (by the fit of raw data) is not run again."""
    import argparse
    import dataclasses

    from vsjax._fit import FIT_PRESETS
    from vsjax._posterior import SAMPLE_PRESETS
    from vsjax.cli import _auto_sample_settings

    standard = SAMPLE_PRESETS["standard"]
    for photons, steps in ((50_000, 1500), (1000, 4500)):
        fit = dataclasses.replace(FIT_PRESETS["standard"], photons=photons, photons_start=min(photons, 2500), steps=steps)
        args = argparse.Namespace(auto_settings=fit)
        s = _auto_sample_settings(None, args, None, None, standard)  # no data needed: the pilot is not rerun
        assert s.photons == max(photons, standard.photons) and s.steps == steps
        assert s.target_ess == standard.target_ess and s.points == standard.points
