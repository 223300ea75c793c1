"""Host index formulas: hand-computed values and published refractive indices."""

import math

import numpy as np
import pytest

from vsjax._dispersion import (
    PMMA_RANGE_NM,
    cauchy,
    constant,
    dispersion_problems,
    pmma,
    refractive_index,
    sellmeier,
)

# Sultanova, Kasarova and Nikolov, Acta Physica Polonica A 116, 585 (2009), their
# table of measured PMMA indices (the data the PMMA Sellmeier fit was made to)
SULTANOVA_PMMA = {436.8: 1.502, 486.1: 1.497, 587.6: 1.491, 632.8: 1.489, 703.0: 1.486,
                  833.0: 1.484, 879.0: 1.483, 1052.0: 1.481}

# Malitson, JOSA 55, 1205 (1965): fused silica, 3-term Sellmeier (C = resonance
# wavelength^2 in um^2); the published n_d (587.56 nm) is 1.4585
MALITSON_B = (0.6961663, 0.4079426, 0.8974794)
MALITSON_C = (0.0684043**2, 0.1162414**2, 9.896161**2)


def test_pmma_matches_published_measurements():
    for wl, n in SULTANOVA_PMMA.items():
        assert pmma(wl) == pytest.approx(n, abs=1e-3), wl
    # the value the README quotes: about 1.49 at the sodium D line
    assert pmma(589.3) == pytest.approx(1.4905, abs=2e-4)
    assert PMMA_RANGE_NM[0] < 589.3 < PMMA_RANGE_NM[1]


def test_pmma_normal_dispersion():
    wl = np.linspace(*PMMA_RANGE_NM, 50)
    n = pmma(wl)
    assert n.shape == wl.shape
    assert np.all(np.diff(n) < 0)  # the index falls with wavelength in the visible


def test_sellmeier_three_terms_fused_silica():
    assert sellmeier(587.56, MALITSON_B, MALITSON_C) == pytest.approx(1.4585, abs=1e-4)


def test_sellmeier_by_hand():
    lam2 = 0.5**2
    expected = math.sqrt(1 + 1.0 * lam2 / (lam2 - 0.01) + 0.2 * lam2 / (lam2 - 100.0))
    assert sellmeier(500.0, [1.0, 0.2], [0.01, 100.0]) == pytest.approx(expected, rel=1e-15)
    with pytest.raises(ValueError, match="same number of terms"):
        sellmeier(500.0, [1.0, 0.2], [0.01])


def test_cauchy_by_hand():
    # n = A + B / lambda_um^2 + C / lambda_um^4 at 0.5 um
    assert cauchy(500.0, 1.5, 0.004, 0.0001) == pytest.approx(1.5 + 0.004 / 0.25 + 0.0001 / 0.0625, rel=1e-15)
    assert cauchy(500.0, 1.49) == 1.49


def test_shapes_and_types():
    assert isinstance(constant(500.0, 1.495), float)
    assert isinstance(pmma(500.0), float)
    out = cauchy(np.array([[400.0, 500.0], [600.0, 700.0]]), 1.5, 0.004)
    assert out.shape == (2, 2)
    assert constant([400.0, 500.0], 1.495).tolist() == [1.495, 1.495]


def test_refractive_index_dicts():
    wl = np.array([450.0, 650.0])
    np.testing.assert_array_equal(refractive_index({"formula": "pmma"}, wl), pmma(wl))
    np.testing.assert_array_equal(refractive_index({"formula": "cauchy", "A": 1.48, "B": 0.004}, wl),
                                  cauchy(wl, 1.48, 0.004))
    np.testing.assert_array_equal(refractive_index({"formula": "sellmeier", "B": list(MALITSON_B),
                                                    "C": list(MALITSON_C)}, wl),
                                  sellmeier(wl, MALITSON_B, MALITSON_C))
    assert refractive_index({"formula": "constant", "n": 1.5}, 500.0) == 1.5


@pytest.mark.parametrize("spec, fragment", [
    ({"formula": "schott"}, "unknown formula 'schott'"),
    ({"formula": "cauchy"}, "A must be a finite number"),
    ({"formula": "cauchy", "A": 1.5, "D": 1.0}, "unknown keys ['D']"),
    ({"formula": "sellmeier", "B": [1.0], "C": [0.1, 0.2]}, "same number of terms"),
    ({"formula": "sellmeier", "B": [1.0]}, "non-empty lists"),
    ({"formula": "constant", "n": "1.5"}, "n must be a finite number"),
    ([1, 2], "must be a dict"),
])
def test_dispersion_problems(spec, fragment):
    problems = dispersion_problems(spec)
    assert any(fragment in p for p in problems), problems
    with pytest.raises(ValueError, match="n_dispersion"):
        refractive_index(spec, 500.0)


def test_no_problems_for_valid_specs():
    for spec in ({"formula": "pmma", "source": "Sultanova 2009"}, {"formula": "constant", "n": 1.495},
                 {"formula": "cauchy", "A": 1.48, "B": 0.0035, "C": 0.0}):
        assert dispersion_problems(spec) == []
