"""The bundled virtual PMMA dataset: valid, self-describing, and reproducible
from `vsjax.data.make_default` (a slice is regenerated here without noise; the
ratio shipped / regenerated must then be the recorded noise model: a scale
factor within +-3 percent per distribution and 7 percent Gaussian scatter)."""

import json
import math
import os

import numpy as np
import pytest

import vsjax
from vsjax.data import default_dataset_path, make_default
from vsjax._synth import Noise, pmma_like_truth, synthesize


@pytest.fixture(scope="module")
def shipped():
    return vsjax.read_dataset(default_dataset_path())


def test_shipped_dataset_is_valid_and_records_its_making(shipped):
    assert vsjax.validate(shipped).ok
    assert list(shipped["thickness_mm"].values) == [1.55, 1.98, 3.15]
    wl = shipped["wavelength_nm"].values
    assert wl[0] == 430 and wl[-1] == 700 and wl.size == 28
    settings = json.loads(shipped.attrs["metadata"])["synth_settings"]
    for k, v in make_default.SETTINGS.items():
        assert settings[k] == v
    assert json.loads(shipped.attrs["noise"])["rel"] == make_default.NOISE.rel
    assert "virtual" in shipped.attrs["provenance"]
    truth = pmma_like_truth()
    for k in ("mu", "kappa", "g", "gamma"):
        np.testing.assert_allclose(shipped[f"true_{k}"].values, [truth[k](w) for w in wl], rtol=1e-12)
    # the paper's regime: even the thinnest plate is optically thick
    assert np.all(1.55 / shipped["true_mu"].values > 10)
    np.testing.assert_allclose(vsjax.host_index(shipped, 560.0), 1.495, atol=1e-12)


@pytest.mark.skipif(os.environ.get("VSJAX_SLOW") != "1",
                    reason="21 s: run with VSJAX_SLOW=1 (the CI budget; the checks above read the shipped file itself)")
def test_a_regenerated_slice_matches_up_to_the_recorded_noise(shipped):
    w, inc = 560.0, 10.0
    face = vsjax.Rough(vsjax.Beckmann(make_default.RELIEF_ALPHA))
    clean = synthesize(
        pmma_like_truth(), [w], {"h1.55": 1.55}, n=make_default.host_index, front=face, back=face,
        brdf_incidences=(inc,), btdf_incidences=(inc,), noise=Noise(), **make_default.SETTINGS,
    )
    sel = dict(plate="h1.55", wavelength_nm=w, incidence_deg=inc)
    rel = make_default.NOISE.rel
    for q in ("BRDF", "BTDF"):
        noisy, model = shipped[q].sel(sel).values, clean[q].sel(sel).values
        keep = np.isfinite(noisy) & np.isfinite(model) & (model > 0)
        ratio = noisy[keep] / model[keep]
        scale = ratio.mean()  # the distribution's scale factor, to 4 standard errors
        se = rel / math.sqrt(ratio.size)
        assert 1 - make_default.NOISE.scale_max - 4 * se < scale < 1 + make_default.NOISE.scale_max + 4 * se
        e = (ratio / scale - 1) / rel
        assert abs(e.std() - 1) < 4 / math.sqrt(2 * e.size), (q, e.std())
