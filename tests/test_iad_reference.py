"""Checks of the adding-doubling reference (tests/iad_reference.py) itself."""

import numpy as np
import pytest
import iadpython as iad
from scipy.integrate import quad

from iad_reference import (_ad_total, fresnel, iad_rt, iad_rt_converged,
                           n_subintervals, unscattered_rt)

N_SLAB = 1.495


def npts(n, incidence, m=24):
    return m * n_subintervals(n, incidence)


def test_memoized_redistribution_is_iadpythons_own():
    """The reference's memo of the HG redistribution matrices returns what
    iadpython's function computes, bitwise, and a caller's changes to the
    returned matrices do not reach the memo."""
    from iadpython.redistribution import hg_legendre

    for g in (0.0, 0.5, 0.8):
        s = iad.Sample(a=0.9, b=1.0, g=g, n=N_SLAB, quad_pts=12)
        s.update_quadrature()
        want = hg_legendre(s)
        first = iad.hg_legendre(s)
        for h in first:
            h += 1.0
        for got in (iad.hg_legendre(s), iad.hg_legendre(s)):
            for a, b in zip(got, want):
                np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("n, quad_pts", [(1.0, 8), (1.0, 16), (1.0, 24),
                                         (N_SLAB, 8), (N_SLAB, 24), (N_SLAB, 48)])
@pytest.mark.parametrize("a, b, g", [(0.9, 1.0, 0.0), (0.99, 4.0, 0.8)])
def test_normal_incidence_matches_sample_rt(n, quad_pts, a, b, g):
    ur1, ut1, _, _ = iad.Sample(a=a, b=b, g=g, n=n, quad_pts=quad_pts).rt()
    R, T, _ = _ad_total(a, b, g, n, 0.0, quad_pts)
    assert R == pytest.approx(ur1, abs=1e-12)
    assert T == pytest.approx(ut1, abs=1e-12)
    # the exact direct beam only replaces a small starting-layer error
    x = iad_rt(a, b, g, n, 0.0, quad_pts)
    tol = 1e-6 if quad_pts >= 16 else 1e-4
    assert x["R"] == pytest.approx(ur1, abs=tol)
    assert x["T"] == pytest.approx(ut1, abs=tol)


def test_van_de_hulst_mcml_case():
    # mu_a = 1/mm, mu_s = 9/mm, g = 0.75, d = 0.2 mm, n = 1
    x = iad_rt_converged(0.9, 2.0, 0.75, 1.0, 0.0)
    assert x["R_specular"] == 0.0
    assert x["R_diffuse"] == pytest.approx(0.09739, abs=1e-5)
    assert x["T"] == pytest.approx(0.66096, abs=1e-5)
    assert x["T_direct"] == pytest.approx(np.exp(-2.0), abs=1e-15)


def single_scattering(a, b, incidence):
    """Isotropic single scattering, n = 1, unit power at cosine nu0.

    R1 = a/2 int_0^1 nu/(nu+nu0) (1 - exp(-b(1/nu0 + 1/nu))) dnu
    T1 = a/2 int_0^1 nu/(nu-nu0) (exp(-b/nu) - exp(-b/nu0)) dnu
    """
    nu0 = np.cos(np.radians(incidence))
    r = quad(lambda nu: nu / (nu + nu0) * -np.expm1(-b * (1 / nu0 + 1 / nu)),
             0, 1, epsabs=1e-14, epsrel=1e-12)[0]

    def t(nu):
        if abs(nu - nu0) < 1e-9:
            return b / nu0 * np.exp(-b / nu0)
        return nu * (np.exp(-b / nu) - np.exp(-b / nu0)) / (nu - nu0)
    t = quad(t, 0, 1, points=[nu0], epsabs=1e-14, epsrel=1e-12)[0]
    return a / 2 * r, a / 2 * t


@pytest.mark.parametrize("incidence", [0.0, 30.0, 60.0, 80.0])
@pytest.mark.parametrize("b", [0.1, 1.0, 4.0])
def test_single_scattering_limit(incidence, b):
    a = 1e-5  # double scattering is O(a^2): relative error ~ a
    x = iad_rt(a, b, 0.0, 1.0, incidence, npts(1.0, incidence))
    r1, t1 = single_scattering(a, b, incidence)
    assert x["R_diffuse"] == pytest.approx(r1, rel=1e-4)
    assert x["T_diffuse"] == pytest.approx(t1, rel=1e-4)


@pytest.mark.parametrize("n", [1.0, N_SLAB])
@pytest.mark.parametrize("incidence", [0.0, 30.0, 60.0, 89.0])
@pytest.mark.parametrize("g", [0.0, 0.8])
def test_energy_conservation(n, incidence, g):
    x = iad_rt(1.0, 4.0, g, n, incidence, npts(n, incidence))
    assert x["R"] + x["T"] == pytest.approx(1.0, abs=1e-6)
    assert x["R_diffuse"] > 0 and x["T_diffuse"] > 0


@pytest.mark.parametrize("incidence", [0.0, 20.0, 45.0, 70.0, 89.0])
def test_fresnel_and_unscattered_formulas(incidence):
    n, b = N_SLAB, 0.7
    ti = np.radians(incidence)
    tt = np.arcsin(np.sin(ti) / n)
    if incidence > 0:
        r = 0.5 * (np.sin(ti - tt)**2 / np.sin(ti + tt)**2
                   + np.tan(ti - tt)**2 / np.tan(ti + tt)**2)
    else:
        r = ((n - 1) / (n + 1))**2
    assert fresnel(np.cos(ti), n) == pytest.approx(r, abs=1e-14)
    # explicit sum over internal round trips
    e = np.exp(-b / np.cos(tt))
    k = np.arange(200)
    rs = r + np.sum((1 - r)**2 * r * e**2 * (r * e)**(2 * k))
    td = np.sum((1 - r)**2 * e * (r * e)**(2 * k))
    assert unscattered_rt(b, n, incidence) == pytest.approx((rs, td), abs=1e-14)
    # iadpython's slide formula, fed the EXTERNAL cosine, agrees
    r_iad, t_iad = iad.absorbing_glass_RT(1.0, n, 1.0, np.cos(ti), b)
    assert unscattered_rt(b, n, incidence) == pytest.approx(
        (float(r_iad), float(t_iad)), abs=1e-12)


@pytest.mark.parametrize("n", [1.0, N_SLAB])
@pytest.mark.parametrize("incidence", [0.0, 30.0, 60.0, 85.0, 89.0])
@pytest.mark.parametrize("b", [0.1, 1.0, 4.0])
def test_nonscattering_matrices_give_unscattered(n, incidence, b):
    """a = 0: the raw matrix column is the analytic unscattered R, T.

    This checks the node choice and normalisation of the oblique column
    including the Fresnel faces.  T differs by the diamond starting-layer
    error of iadpython (up to 5e-5 at 89 deg for n = 1, < 1e-6 to 60 deg).
    """
    R, T, _ = _ad_total(0.0, b, 0.0, n, incidence, npts(n, incidence))
    rs, td = unscattered_rt(b, n, incidence)
    assert R == pytest.approx(rs, abs=1e-7)
    assert T == pytest.approx(td, abs=1e-6 if incidence <= 60 else 1e-4)


@pytest.mark.parametrize("n", [1.0, N_SLAB])
def test_incidence_to_zero_continuity(n):
    """Same points per sub-interval: X(theta) - X(0) ~ theta^2."""
    args = (0.9, 1.0, 0.5, n)
    x0 = iad_rt(*args, 0.0, npts(n, 0.0, 12))
    d = {th: np.array([iad_rt(*args, th, npts(n, th, 12))[k] - x0[k]
                       for k in ("R", "T")]) for th in (0.01, 1.0, 2.0)}
    assert np.all(np.abs(d[0.01]) < 1e-6)
    assert np.all(np.abs(d[1.0]) < 1e-4)
    assert d[2.0] / d[1.0] == pytest.approx([4.0, 4.0], rel=0.02)


@pytest.mark.parametrize("n, quad_pts, tol", [(1.0, 24, 5e-6), (N_SLAB, 48, 5e-5)])
def test_diffuse_incidence_consistency(n, quad_pts, tol):
    """Integrating oblique R, T over Lambertian incidence gives URU, UTU.

    URU, UTU come from iadpython's normal-incidence quadrature (they converge
    slowly for n != 1); ours from our oblique columns, 24-point Gauss in the
    external cosine.
    """
    a, b, g = 0.9, 1.0, 0.5
    mu, w = np.polynomial.legendre.leggauss(24)
    mu, w = (mu + 1) / 2, w / 2
    xs = [iad_rt(a, b, g, n, np.degrees(np.arccos(m)), npts(n, 45.0, 12))
          for m in mu]
    uru = np.sum(2 * mu * w * [x["R"] for x in xs])
    utu = np.sum(2 * mu * w * [x["T"] for x in xs])
    _, _, URU, UTU = iad.Sample(a=a, b=b, g=g, n=n, quad_pts=quad_pts).rt()
    assert uru == pytest.approx(URU, abs=tol)
    assert utu == pytest.approx(UTU, abs=tol)


def test_bad_quadrature_orders_rejected():
    with pytest.raises(ValueError):
        iad_rt(0.9, 1.0, 0.0, N_SLAB, 30.0, 32)   # not a multiple of 3
    with pytest.raises(ValueError):
        iad_rt(0.9, 1.0, 0.0, 1.0, 0.0, 32)       # > 24 Radau points
    with pytest.raises(ValueError):
        iad_rt(0.9, 1.0, 0.0, 1.0, 90.0, 24)


GRID = [(a, b, g, inc) for a in (0.9, 0.99, 0.999) for b in (1.0, 4.0, 10.0)
        for g in (0.0, 0.5, 0.8) for inc in (0.0, 30.0, 60.0)]


@pytest.mark.parametrize("a, b, g, inc", GRID)
def test_error_estimate_small_on_mc_grid(a, b, g, inc):
    x = iad_rt_converged(a, b, g, N_SLAB, inc)
    assert x["R_err"] < 1e-3 and x["T_err"] < 1e-3
    assert 0 < x["R_diffuse"] and 0 < x["T_diffuse"] and x["R"] + x["T"] < 1
    assert (x["R_specular"], x["T_direct"]) == unscattered_rt(b, N_SLAB, inc)
