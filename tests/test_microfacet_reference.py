"""Checks of the rough-dielectric reference (tests/microfacet_reference.py)
and its cross-check against Mitsuba 3's ``roughdielectric``.

Mitsuba mapping (verified below, Mitsuba 3.9.1, variant ``scalar_rgb``; the
``llvm_*`` variants abort in LLVM instruction selection on this machine):
* always give ``int_ior`` and ``ext_ior`` (defaults: BK7 1.5046 and air
  1.000277, i.e. eta = 1.50418);
* local frame: z is the normal and points into the EXTERIOR medium; ``wi``
  and ``wo`` point away from the surface.  So with wi_z > 0 the light comes
  from the exterior (n_i = ext_ior), with wi_z < 0 from the interior
  (n_i = int_ior): exactly the reference's "n_i = index of wi's medium";
* ``eval()`` returns f |cos theta_o|: divide by |wo_z|;
* ``TransportMode.Importance`` is the power-transport BSDF (Walter eq. 21 as
  printed); ``TransportMode.Radiance`` multiplies transmission by
  (n_i / n_t)^2 = 1 / eta^2 (it is the BTDF of the reversed path);
* Beckmann G1 is Walter's rational approximation (compare with
  ``beckmann_g1="rational"``; the exact erf form differs by up to 0.35 %);
  G2 is the separable product;
* ``sample()`` with ``sample_visible=False`` returns weights that are not
  eval/pdf: they miss D(m) / D_scaled(m), D_scaled being the distribution
  with alpha scaled by 1.2 - 0.2 sqrt|cos theta_i| that it samples from.
"""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest
from scipy import integrate, special

import microfacet_reference as mr

N_AIR = 1.0
N_GLASS = 1.495
DISTS = ("beckmann", "ggx")
ALPHAS = (0.05, 0.1, 0.3)
F32_EPS = float(np.finfo(np.float32).eps)


def _unit(theta, phi):
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                     np.cos(theta)], axis=-1)


def _pairs(rng, alpha, n_i, n_t, transmit, n, theta_i_deg=(0.0, 85.0)):
    """Direction pairs (wi_z > 0) on the model's lobes: a microfacet normal
    is drawn (70 %: tilt ~ 1-3 alpha, 20 %: up to 70 deg) and wo is the
    reflection / refraction of wi by it; 10 %: uniform wo."""
    wis, wos = [], []
    while len(wis) < n:
        wi = _unit(math.radians(rng.uniform(*theta_i_deg)),
                   rng.uniform(0.0, 2 * math.pi))
        u = rng.uniform()
        if u < 0.1:
            wo = _unit(math.acos(rng.uniform(0.02, 1.0)),
                       rng.uniform(0.0, 2 * math.pi))
            if transmit:
                wo[2] = -wo[2]
        else:
            if u < 0.8:
                th = math.atan(alpha * rng.choice([1.0, 2.0, 3.0])
                               * math.sqrt(-math.log(rng.uniform())))
            else:
                th = math.radians(rng.uniform(0.0, 70.0))
            h = _unit(th, rng.uniform(0.0, 2 * math.pi))
            c = wi @ h
            if c <= 0:
                continue
            if transmit:
                wo, tir = mr._refract(wi, h, n_i, n_t)
                if tir or wo[2] > -0.02:
                    continue
            else:
                wo = 2 * c * h - wi
                if wo[2] < 0.02:
                    continue
        wis.append(wi)
        wos.append(wo)
    return np.array(wis), np.array(wos)


# ----------------------------------------------------------------------------
# the reference on its own
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("dist", DISTS)
@pytest.mark.parametrize("alpha", [0.02, 0.05, 0.1, 0.3, 1.0, 2.0])
def test_ndf_normalisation(dist, alpha):
    # integral D(m) cos theta_m d omega_m = 2 pi int D(theta) cos sin dtheta
    def f(t):
        m = np.array([math.sin(t), 0.0, math.cos(t)])
        return 2 * math.pi * float(mr.ndf(m, alpha, dist)) * math.cos(t) \
            * math.sin(t)
    pts = [alpha * k for k in (0.5, 1, 2, 4, 8) if alpha * k < math.pi / 2]
    val, err = integrate.quad(f, 0.0, math.pi / 2, points=pts, limit=200,
                              epsabs=1e-13, epsrel=1e-12)
    assert val == pytest.approx(1.0, abs=1e-9)
    # D(m) = 0 on the back side; D is isotropic
    assert mr.ndf([0.3, 0.0, -0.9], alpha, dist) == 0.0
    assert mr.ndf([0.3, 0.4, 0.5], alpha, dist) == pytest.approx(
        float(mr.ndf([0.5, 0.0, 0.5], alpha, dist)), rel=1e-14)


def _projected_area(v_theta, alpha, dist):
    """int D(m) max(0, v.m) d omega_m for v = (sin t, 0, cos t), with the
    phi_m integral done in closed form (independent of the module's
    quadrature)."""
    vx, vz = math.sin(v_theta), math.cos(v_theta)

    def f(t):
        A, B = vz * math.cos(t), vx * math.sin(t)
        if abs(A) >= abs(B):
            p = 2 * math.pi * max(A, 0.0)
        else:
            p0 = math.acos(-A / B)
            p = 2 * (A * p0 + B * math.sin(p0))
        m = np.array([math.sin(t), 0.0, math.cos(t)])
        return float(mr.ndf(m, alpha, dist)) * math.sin(t) * p
    pts = [alpha * k for k in (0.5, 1, 2, 4, 8) if alpha * k < math.pi / 2]
    if v_theta > 0:
        pts.append(math.pi / 2 - v_theta)
    return integrate.quad(f, 0.0, math.pi / 2, points=sorted(pts), limit=400,
                          epsabs=1e-13, epsrel=1e-12)[0]


@pytest.mark.parametrize("dist", DISTS)
@pytest.mark.parametrize("alpha", [0.05, 0.3, 1.0])
@pytest.mark.parametrize("v_deg", [0.0, 30.0, 60.0, 80.0, 89.0])
def test_smith_lambda_visible_normal_normalisation(dist, alpha, v_deg):
    # Heitz 2014 eq. 18: int G1(v, m) D(m) max(0, v.m) d omega_m = v_z,
    # i.e. projected area of the facets = v_z (1 + Lambda(v)).
    t = math.radians(v_deg)
    v = np.array([math.sin(t), 0.0, math.cos(t)])
    lam = float(mr.smith_lambda(v, alpha, dist))
    assert _projected_area(t, alpha, dist) == pytest.approx(
        v[2] * (1.0 + lam), rel=1e-8, abs=1e-12)


@pytest.mark.parametrize("dist", DISTS)
@pytest.mark.parametrize("alpha", [0.05, 0.3, 1.0])
def test_g1_limits_and_closed_forms(dist, alpha):
    z = np.array([0.0, 0.0, 1.0])
    assert mr.smith_g1(z, z, alpha, dist) == 1.0
    assert mr.smith_lambda(z, alpha, dist) == 0.0
    th = np.radians(np.linspace(0.0, 89.999, 400))
    v = _unit(th, 0.0)
    g = mr.smith_g1(v, z, alpha, dist)
    assert np.all(np.diff(g) <= 1e-15) and np.all(g > 0)
    grazing = np.array([1.0, 0.0, 1e-9])
    assert mr.smith_g1(grazing, z, alpha, dist) < 1e-7
    assert mr.smith_g1([1.0, 0.0, 0.0], z, alpha, dist) == 0.0
    # back-facing microfacet: chi+ (v.m / v.n)
    m = _unit(math.radians(60.0), math.pi)
    assert mr.smith_g1(_unit(math.radians(40.0), 0.0), m, alpha, dist) == 0.0
    # closed forms in a = 1 / (alpha tan theta)
    a = 1.0 / (alpha * np.tan(th[1:]))
    if dist == "ggx":
        ref = 2.0 / (1.0 + np.sqrt(1.0 + 1.0 / a ** 2))
    else:
        lam = (special.erf(a) - 1.0) / 2 \
            + np.exp(-a * a) / (2 * a * math.sqrt(math.pi))
        ref = 1.0 / (1.0 + lam)
    np.testing.assert_allclose(g[1:], ref, rtol=1e-12, atol=1e-15)


def test_beckmann_rational_g1_vs_exact():
    # Walter's rational approximation (used by Mitsuba): < 0.35 % off,
    # exactly 1 for a >= 1.6 (where the exact G1 is already > 0.998)
    a = np.concatenate([np.geomspace(1e-4, 1.0, 2000),
                        np.linspace(1.0, 10.0, 2000)])
    t = np.arctan(1.0 / (0.3 * a))
    v = _unit(t, 0.0)
    z = np.array([0.0, 0.0, 1.0])
    ex = mr.smith_g1(v, z, 0.3, "beckmann")
    ra = mr.smith_g1(v, z, 0.3, "beckmann", beckmann_g1="rational")
    rel = np.abs(ra / ex - 1.0)
    assert rel.max() < 3.5e-3
    assert rel.max() > 1e-3          # it is a different function
    assert np.all(ra[a >= 1.6] == 1.0)
    assert np.all(ex[a >= 1.6] > 0.998)
    # GGX ignores the switch
    assert np.array_equal(mr.smith_g1(v, z, 0.3, "ggx"),
                          mr.smith_g1(v, z, 0.3, "ggx", beckmann_g1="rational"))


@pytest.mark.parametrize("dist", DISTS)
def test_height_correlated_vs_separable(dist):
    rng = np.random.default_rng(3)
    wi, wo = _pairs(rng, 0.3, N_AIR, N_GLASS, False, 300)
    h = mr.reflection_half_vector(wi, wo)
    sep = mr.smith_g2(wi, wo, h, 0.3, dist)
    hc = mr.smith_g2(wi, wo, h, 0.3, dist, g2="height_correlated")
    assert np.all(hc >= sep - 1e-15) and np.all(hc <= 1.0)
    assert np.max(hc - sep) > 1e-2
    # identical when one direction is the normal (Lambda = 0)
    z = np.broadcast_to([0.0, 0.0, 1.0], wi.shape)
    hz = mr.reflection_half_vector(wi, z)
    np.testing.assert_allclose(
        mr.smith_g2(wi, z, hz, 0.3, dist, g2="height_correlated"),
        mr.smith_g2(wi, z, hz, 0.3, dist), rtol=1e-14)


def test_fresnel():
    n = N_GLASS
    assert mr.fresnel_dielectric(1.0, 1.0, n) == pytest.approx(
        ((n - 1) / (n + 1)) ** 2, rel=1e-14)
    assert mr.fresnel_dielectric(1.0, n, 1.0) == pytest.approx(
        ((n - 1) / (n + 1)) ** 2, rel=1e-14)
    crit = math.asin(1.0 / n)
    c = np.cos(np.linspace(crit + 1e-9, math.pi / 2, 50))
    assert np.all(mr.fresnel_dielectric(c, n, 1.0) == 1.0)
    # symmetric in incident / refracted angle
    ti = np.radians(np.linspace(0.0, 89.9, 200))
    tt = np.arcsin(np.sin(ti) / n)
    np.testing.assert_allclose(mr.fresnel_dielectric(np.cos(ti), 1.0, n),
                               mr.fresnel_dielectric(np.cos(tt), n, 1.0),
                               rtol=1e-12)
    # Brewster: r_p = 0
    tb = math.atan(n)
    tbt = math.asin(math.sin(tb) / n)
    rs = (math.cos(tb) - n * math.cos(tbt)) / (math.cos(tb) + n * math.cos(tbt))
    assert mr.fresnel_dielectric(math.cos(tb), 1.0, n) == pytest.approx(
        rs * rs / 2, rel=1e-12)
    assert mr.fresnel_dielectric(0.0, 1.0, n) == 1.0


@pytest.mark.parametrize("dist", DISTS)
@pytest.mark.parametrize("n_i, n_t", [(N_AIR, N_GLASS), (N_GLASS, N_AIR)])
def test_reciprocity(dist, n_i, n_t):
    rng = np.random.default_rng(5)
    a = 0.2
    wi, wo = _pairs(rng, a, n_i, n_t, False, 300)
    np.testing.assert_allclose(mr.bsdf_reflection(wi, wo, n_i, n_t, a, dist),
                               mr.bsdf_reflection(wo, wi, n_i, n_t, a, dist),
                               rtol=1e-10, atol=1e-300)
    wi, wo = _pairs(rng, a, n_i, n_t, True, 300)
    fwd = mr.bsdf_transmission(wi, wo, n_i, n_t, a, dist)
    # reversed path: light arrives along -wo in the n_t medium
    rev = mr.bsdf_transmission(wo, wi, n_t, n_i, a, dist)
    assert np.count_nonzero(fwd) > 200
    # power transport: f_t(wi->wo) / n_t^2 = f_t(wo->wi) / n_i^2
    np.testing.assert_allclose(fwd / n_t ** 2, rev / n_i ** 2, rtol=1e-9,
                               atol=1e-300)
    # (so the plain symmetric form does NOT hold)
    assert np.allclose(fwd[fwd > 0] / rev[fwd > 0], (n_t / n_i) ** 2,
                       rtol=1e-9)
    # radiance-mode BTDF: the mirror form f(wi->wo)/n_i^2 = f(wo->wi)/n_t^2,
    # and f_rad(wi->wo) = f_power(wo->wi) (it is the adjoint)
    fr = mr.bsdf_transmission(wi, wo, n_i, n_t, a, dist, transport="radiance")
    rr = mr.bsdf_transmission(wo, wi, n_t, n_i, a, dist, transport="radiance")
    np.testing.assert_allclose(fr / n_i ** 2, rr / n_t ** 2, rtol=1e-9,
                               atol=1e-300)
    np.testing.assert_allclose(fr, rev, rtol=1e-9, atol=1e-300)


def test_mirrored_incidence_is_the_same_face():
    rng = np.random.default_rng(9)
    wi, wo = _pairs(rng, 0.2, N_GLASS, N_AIR, True, 50)
    flip = np.array([1.0, 1.0, -1.0])
    np.testing.assert_array_equal(
        mr.bsdf(wi, wo, N_GLASS, N_AIR, 0.2, "ggx"),
        mr.bsdf(wi * flip, wo * flip, N_GLASS, N_AIR, 0.2, "ggx"))


def test_transmission_half_vector_orientation():
    wi = mr.incident_direction(30.0)
    for n_i, n_t in ((N_AIR, N_GLASS), (N_GLASS, N_AIR)):
        s = n_i / n_t * math.sin(math.radians(30.0))
        wo = mr.exit_direction(math.degrees(math.asin(s)), 0.0,
                               transmitted=True)
        h = mr.transmission_half_vector(wi, wo, n_i, n_t)
        np.testing.assert_allclose(h, [0.0, 0.0, 1.0], atol=1e-15)


def test_exit_geometry():
    wi = mr.incident_direction(35.0)
    spec = mr.exit_direction(35.0, 0.0)
    np.testing.assert_allclose(spec, [-wi[0], 0.0, wi[2]], atol=1e-15)
    back = mr.exit_direction(35.0, 180.0)
    np.testing.assert_allclose(back, wi, atol=1e-15)
    psa = mr.projected_solid_angle(np.linspace(0, 90, 10),
                                   np.linspace(0, 180, 7))
    assert psa.sum() == pytest.approx(math.pi, rel=1e-14)


# hemispherical totals -------------------------------------------------------
GEOMS = [(N_AIR, N_GLASS, th) for th in (0.0, 30.0, 60.0, 80.0)] + \
        [(N_GLASS, N_AIR, th) for th in (0.0, 30.0, 40.0, 50.0, 75.0)]


@pytest.mark.parametrize("dist", DISTS)
@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.3, 0.6])
def test_energy_bounds(dist, alpha):
    for n_i, n_t, th in GEOMS:
        r = mr.hemispherical_totals(th, n_i, n_t, alpha, dist)
        assert 0.0 <= r.reflectance <= 1.0
        assert 0.0 <= r.transmittance <= 1.0
        assert r.loss >= -1e-8, (n_i, th, r)
        assert r.reflectance_error < 1e-8 and r.transmittance_error < 1e-8


@pytest.mark.parametrize("dist", DISTS)
def test_smooth_limit(dist):
    # alpha -> 0: R_ss -> F(theta_i), T_ss -> 1 - F, loss -> 0 (both sides;
    # beyond the critical angle from inside R_ss -> 1)
    # (the deviations fall like alpha^2, times log(1/alpha) for GGX)
    for n_i, n_t, th in GEOMS:
        if n_i > n_t and abs(th - 41.98) < 3:
            continue
        F = float(mr.fresnel_dielectric(math.cos(math.radians(th)), n_i, n_t))
        dev, losses = [], []
        for a in (1e-2, 1e-3, 1e-4):
            r = mr.hemispherical_totals(th, n_i, n_t, a, dist,
                                        method="half_vector")
            dev.append(max(abs(r.reflectance - F),
                           abs(r.transmittance - (1.0 - F))))
            losses.append(r.loss)
        assert dev[2] < 1e-6, (n_i, th, dev)
        assert losses[2] < 2e-7
        assert dev[2] <= dev[1] / 50 + 1e-10 and dev[1] <= dev[0] / 50 + 1e-10
        assert losses[2] <= losses[1] + 1e-10 <= losses[0] + 2e-10


@pytest.mark.parametrize("dist", DISTS)
@pytest.mark.parametrize("alpha", [0.05, 0.3])
def test_totals_exit_and_half_vector_agree(dist, alpha):
    # exit-space integral of f |wo_z| (Walter's Jacobians) against the
    # microfacet-space integral (no Jacobian)
    for n_i, n_t, th in [(N_AIR, N_GLASS, 60.0), (N_GLASS, N_AIR, 30.0),
                         (N_GLASS, N_AIR, 40.0)]:
        e = mr.hemispherical_totals(th, n_i, n_t, alpha, dist, method="exit")
        h = mr.hemispherical_totals(th, n_i, n_t, alpha, dist,
                                    method="half_vector")
        assert e.reflectance == pytest.approx(h.reflectance, abs=1e-7)
        assert e.transmittance == pytest.approx(h.transmittance, abs=1e-7)


# bin averages ---------------------------------------------------------------
TE = np.arange(0.0, 90.1, 5.0)
PE = np.arange(0.0, 180.1, 15.0)


@pytest.mark.parametrize("dist", DISTS)
@pytest.mark.parametrize("n_i, n_t, th", [(N_AIR, N_GLASS, 60.0),
                                          (N_GLASS, N_AIR, 40.0)])
def test_binned_converged_by_doubling(dist, n_i, n_t, th):
    a = 0.05
    r0 = mr.binned_scattering(th, n_i, n_t, a, dist, TE, PE)
    r1 = mr.binned_scattering(th, n_i, n_t, a, dist, TE, PE, order=12,
                              rtol=1e-9, atol=1e-16)
    for x, y in ((r0.reflected, r1.reflected),
                 (r0.transmitted, r1.transmitted)):
        big = y > 1e-6 * y.max()
        assert np.max(np.abs(x - y)[big] / y[big]) < 1e-6
        assert np.max(np.abs(x - y)) < 1e-6 * y.max()
    tot = mr.hemispherical_totals(th, n_i, n_t, a, dist)
    assert r0.reflected_fraction.sum() == pytest.approx(tot.reflectance,
                                                        abs=1e-8)
    assert r0.transmitted_fraction.sum() == pytest.approx(tot.transmittance,
                                                          abs=1e-8)
    np.testing.assert_allclose(r0.reflected * r0.projected_solid_angle,
                               r0.reflected_fraction, rtol=1e-12)


def test_binned_tiny_bins_are_pointwise_values():
    # a tiny bin's average is the BSDF at its centre: checks the theta/phi
    # conventions (phi = 0 forward, transmitted theta from -z)
    th_i, a, dist = 50.0, 0.2, "ggx"
    wi = mr.incident_direction(th_i)
    for n_i, n_t in ((N_AIR, N_GLASS), (N_GLASS, N_AIR)):
        for t0, p0 in ((20.0, 0.0), (35.0, 40.0), (60.0, 170.0)):
            te, pe = [t0, t0 + 0.01], [p0, p0 + 0.01]
            r = mr.binned_scattering(th_i, n_i, n_t, a, dist, te, pe)
            tc, pc = t0 + 0.005, p0 + 0.005
            fr = mr.bsdf(wi, mr.exit_direction(tc, pc), n_i, n_t, a, dist)
            ft = mr.bsdf(wi, mr.exit_direction(tc, pc, transmitted=True),
                         n_i, n_t, a, dist)
            assert r.reflected[0, 0] == pytest.approx(float(fr), rel=1e-5)
            assert r.transmitted[0, 0] == pytest.approx(float(ft), rel=1e-5)
    # the specular and refracted directions carry the peaks
    r = mr.binned_scattering(30.0, N_AIR, N_GLASS, 0.05, "beckmann",
                             np.arange(0, 90.1, 1.0), [0, 10, 170, 180])
    assert np.unravel_index(np.argmax(r.reflected), r.reflected.shape) == (
        30, 0)
    t_t = math.degrees(math.asin(0.5 / N_GLASS))
    assert np.unravel_index(np.argmax(r.transmitted),
                            r.transmitted.shape) == (int(t_t), 0)


# ----------------------------------------------------------------------------
# Mitsuba cross-check
# ----------------------------------------------------------------------------
_MITSUBA = []


def _mitsuba():
    """Import Mitsuba (variant scalar_rgb); a missing package FAILS the
    calling test (it is part of the test extra), it does not skip it."""
    if not _MITSUBA:
        try:
            import mitsuba
        except ImportError as exc:
            pytest.fail("mitsuba is not installed: install the test extra "
                        "(pip install -e '.[test]'), which pins "
                        f"mitsuba==3.9.1 ({exc})", pytrace=False)
        mitsuba.set_variant("scalar_rgb")
        _MITSUBA.append(mitsuba)
    return _MITSUBA[0]


def _mi_bsdf(mi, dist, alpha, int_ior=N_GLASS, ext_ior=N_AIR, **kw):
    return mi.load_dict({"type": "roughdielectric", "distribution": dist,
                         "alpha": alpha, "int_ior": int_ior,
                         "ext_ior": ext_ior, **kw})


def _mi_eval(mi, bsdf, wi, wo, mode="importance"):
    m = {"importance": mi.TransportMode.Importance,
         "radiance": mi.TransportMode.Radiance}[mode]
    ctx = mi.BSDFContext(m)
    si = mi.SurfaceInteraction3f()
    out = np.empty(len(wi))
    for k in range(len(wi)):
        si.wi = mi.Vector3f(*map(float, wi[k]))
        out[k] = bsdf.eval(ctx, si, mi.Vector3f(*map(float, wo[k])))[0]
    return out


def _f32(v):
    return np.asarray(v, dtype=np.float32).astype(np.float64)


def _f32_sensitivity(fn, wi, wo, rng, n=8):
    """Largest change of fn(wi, wo) when every component of the (float32)
    directions is perturbed by up to one float32 ulp."""
    f0 = fn(wi, wo)
    out = np.zeros_like(f0)
    for _ in range(n):
        pi = wi * (1 + F32_EPS * rng.uniform(-1, 1, wi.shape))
        po = wo * (1 + F32_EPS * rng.uniform(-1, 1, wo.shape))
        out = np.maximum(out, np.abs(fn(pi, po) - f0))
    return out


# Tolerance for Mitsuba (float32) vs the float64 reference evaluated on the
# same float32-rounded directions: RTOL covers a few dozen float32 roundings
# in Mitsuba's chain (exp of up to ~20, products, sqrt, 1 - F); the
# sensitivity term covers ill-conditioned pairs (near the critical angle
# dF/dcos is unbounded, so a float32 rounding of wi.m moves F by much more
# than an ulp); ATOL_REL (of the largest value in the set) covers values so
# far in the tail that Mitsuba flushes them to 0 (it zeroes D when
# D cos theta_m < 1e-20).
RTOL, KSENS, ATOL_REL = 4e-6, 8.0, 1e-12


def _check_against_mitsuba(m, ref, sens):
    tol = RTOL * np.abs(ref) + KSENS * sens + ATOL_REL * np.abs(ref).max()
    bad = np.abs(m - ref) > tol
    assert not bad.any(), (
        f"{bad.sum()} of {bad.size} differ: worst rel "
        f"{np.max(np.abs(m - ref)[bad] / np.abs(ref[bad]))}")
    sig = ref > 1e-6 * ref.max()
    return np.max(np.abs(m - ref)[sig] / ref[sig]), sig.sum()


# geometries: (name, int_ior, ext_ior, n_i, n_t, flip): "outside" = light
# from the exterior (air), "inside" = same BSDF, light from the interior
# (wi_z < 0 in Mitsuba's frame), "inside_swapped" = interior/exterior
# swapped in Mitsuba so that the glass is the exterior and wi_z > 0.
SIDES = [("outside", N_GLASS, N_AIR, N_AIR, N_GLASS, False),
         ("inside", N_GLASS, N_AIR, N_GLASS, N_AIR, True),
         ("inside_swapped", N_AIR, N_GLASS, N_GLASS, N_AIR, False)]


@pytest.mark.parametrize("dist", DISTS)
@pytest.mark.parametrize("alpha", ALPHAS)
@pytest.mark.parametrize("side", SIDES, ids=[s[0] for s in SIDES])
@pytest.mark.parametrize("transmit", [False, True], ids=["R", "T"])
def test_mitsuba_eval(dist, alpha, side, transmit):
    mi = _mitsuba()
    name, int_ior, ext_ior, n_i, n_t, flip = side
    seed = zlib.crc32(f"{dist}-{alpha}-{name}-{transmit}".encode())
    rng = np.random.default_rng(seed)
    wi, wo = _pairs(rng, alpha, n_i, n_t, transmit, 300)
    crit = math.degrees(math.asin(min(n_i, n_t) / n_i))
    if n_i > n_t:   # 150 more pairs incident beyond the critical angle
        wi2, wo2 = _pairs(rng, alpha, n_i, n_t, transmit, 100,
                          theta_i_deg=(crit + 0.5, crit + 10.0))
        wi3, wo3 = _pairs(rng, alpha, n_i, n_t, transmit, 50,
                          theta_i_deg=(crit + 10.0, 85.0))
        wi, wo = np.concatenate([wi, wi2, wi3]), np.concatenate([wo, wo2, wo3])
    wi, wo = _f32(wi), _f32(wo)
    if flip:
        wi[:, 2] *= -1
        wo[:, 2] *= -1
    bsdf = _mi_bsdf(mi, dist, alpha, int_ior, ext_ior)
    m = _mi_eval(mi, bsdf, wi, wo) / np.abs(wo[:, 2])

    def fn(a, b):
        return mr.bsdf(a, b, n_i, n_t, alpha, dist, beckmann_g1="rational")
    ref = fn(wi, wo)
    rel, nsig = _check_against_mitsuba(m, ref, _f32_sensitivity(fn, wi, wo,
                                                                 rng))
    assert nsig > 180
    if n_i > n_t:   # beyond the critical angle: significant values too
        beyond = np.degrees(np.arccos(np.abs(wi[:, 2]))) > crit
        assert np.sum(beyond & (ref > 1e-6 * ref.max())) > 25
    # the exact-erf Beckmann G1 differs by up to 0.35 % per G1 factor
    if dist == "beckmann":
        ex = mr.bsdf(wi, wo, n_i, n_t, alpha, dist)
        sig = ref > 1e-6 * ref.max()
        d = np.abs(m[sig] / ex[sig] - 1)
        assert d.max() < 2 * 3.5e-3 + 1e-4


@pytest.mark.parametrize("dist", DISTS)
def test_mitsuba_radiance_mode(dist):
    mi = _mitsuba()
    rng = np.random.default_rng(11)
    alpha = 0.1
    for name, int_ior, ext_ior, n_i, n_t, flip in SIDES:
        bsdf = _mi_bsdf(mi, dist, alpha, int_ior, ext_ior)
        wi, wo = _pairs(rng, alpha, n_i, n_t, True, 100)
        wi, wo = _f32(wi), _f32(wo)
        if flip:
            wi[:, 2] *= -1
            wo[:, 2] *= -1
        rad = _mi_eval(mi, bsdf, wi, wo, "radiance") / np.abs(wo[:, 2])
        imp = _mi_eval(mi, bsdf, wi, wo, "importance") / np.abs(wo[:, 2])
        # transmission differs by exactly (n_i / n_t)^2 = 1 / eta^2
        ok = imp > 0
        np.testing.assert_allclose(rad[ok] / imp[ok], (n_i / n_t) ** 2,
                                   rtol=2e-6)

        def fn(a, b):
            return mr.bsdf(a, b, n_i, n_t, alpha, dist,
                           beckmann_g1="rational", transport="radiance")
        _check_against_mitsuba(rad, fn(wi, wo),
                               _f32_sensitivity(fn, wi, wo, rng))
        # Radiance mode is the adjoint, f_rad(wi, wo) = f_imp(wo, wi): the
        # reversed Importance call matches the reference's reversed power
        # BTDF, which equals its radiance-mode BTDF (test_reciprocity)
        imp_rev = _mi_eval(mi, bsdf, wo, wi, "importance") / np.abs(wi[:, 2])

        def fn_rev(a, b):
            return mr.bsdf(b, a, n_t, n_i, alpha, dist,
                           beckmann_g1="rational")
        _check_against_mitsuba(imp_rev, fn_rev(wi, wo),
                               _f32_sensitivity(fn_rev, wi, wo, rng))
        # reflection is the same in both modes
        wi, wo = _pairs(rng, alpha, n_i, n_t, False, 50)
        wi, wo = _f32(wi), _f32(wo)
        if flip:
            wi[:, 2] *= -1
            wo[:, 2] *= -1
        np.testing.assert_array_equal(_mi_eval(mi, bsdf, wi, wo, "radiance"),
                                      _mi_eval(mi, bsdf, wi, wo))


def test_mitsuba_defaults_need_explicit_ior():
    mi = _mitsuba()
    # without int_ior / ext_ior Mitsuba uses BK7 (1.5046) in air (1.000277)
    b = mi.load_dict({"type": "roughdielectric", "distribution": "ggx",
                      "alpha": 0.1})
    eta = mi.traverse(b)["eta"]
    assert eta == pytest.approx(1.5046 / 1.000277, rel=1e-6)
    assert abs(eta - N_GLASS) > 5e-3
    b2 = _mi_bsdf(mi, "ggx", 0.1)
    assert mi.traverse(b2)["eta"] == pytest.approx(N_GLASS, rel=1e-7)


def test_mitsuba_microfacet_pieces():
    mi = _mitsuba()
    # D, G1, G2 and Fresnel of Mitsuba against the reference's pieces
    rng = np.random.default_rng(13)
    n = 400
    v = _f32(_unit(np.arccos(rng.uniform(0.01, 1, n)),
                   rng.uniform(0, 2 * np.pi, n)))
    v2 = _f32(_unit(np.arccos(rng.uniform(0.01, 1, n)),
                    rng.uniform(0, 2 * np.pi, n)))
    m = _f32(mr.reflection_half_vector(v, v2))
    for dist, typ in (("beckmann", mi.MicrofacetType.Beckmann),
                      ("ggx", mi.MicrofacetType.GGX)):
        for alpha in ALPHAS:
            md = mi.MicrofacetDistribution(typ, alpha, True)
            V = [mi.Vector3f(*map(float, x)) for x in v]
            V2 = [mi.Vector3f(*map(float, x)) for x in v2]
            M = [mi.Vector3f(*map(float, x)) for x in m]
            g1 = np.array([md.smith_g1(a, b) for a, b in zip(V, M)])
            G = np.array([md.G(a, b, c) for a, b, c in zip(V, V2, M)])
            D = np.array([md.eval(c) for c in M])
            kind = "rational" if dist == "beckmann" else "exact"
            np.testing.assert_allclose(
                g1, mr.smith_g1(v, m, alpha, dist, beckmann_g1=kind),
                rtol=2e-6, atol=1e-7)
            sep = mr.smith_g2(v, v2, m, alpha, dist, beckmann_g1=kind)
            hc = mr.smith_g2(v, v2, m, alpha, dist, g2="height_correlated",
                             beckmann_g1=kind)
            np.testing.assert_allclose(G, sep, rtol=4e-6, atol=1e-7)
            assert np.max(np.abs(G - hc)) > 1e-3   # not height-correlated
            Dref = mr.ndf(m, alpha, dist)
            big = Dref * m[:, 2] > 1e-18
            np.testing.assert_allclose(D[big], Dref[big], rtol=2e-5)
            if dist == "beckmann":
                ex = mr.smith_g1(v, m, alpha, dist)
                assert np.max(np.abs(g1 - ex)) > 1e-4   # not the erf form
    c = _f32(np.linspace(-1, 1, 201))
    for eta in (N_GLASS, 1 / N_GLASS):
        F = np.array([mi.fresnel(float(x), eta)[0] for x in c])
        ref = np.where(c >= 0, mr.fresnel_dielectric(c, 1.0, eta),
                       mr.fresnel_dielectric(c, eta, 1.0))
        np.testing.assert_allclose(F, ref, rtol=2e-6, atol=2e-7)


def _mi_sample(mi, bsdf, wi, n, rng):
    ctx = mi.BSDFContext(mi.TransportMode.Importance)
    si = mi.SurfaceInteraction3f()
    si.wi = mi.Vector3f(*map(float, wi))
    out = []
    k = int(math.isqrt(n))
    for i in range(k):
        for j in range(k):
            u = mi.Point2f(float((i + rng.uniform()) / k),
                           float((j + rng.uniform()) / k))
            bs, w = bsdf.sample(ctx, si, float(rng.uniform()), u)
            wo = np.array([bs.wo[0], bs.wo[1], bs.wo[2]])
            if w[0] > 0:
                e = bsdf.eval(ctx, si, bs.wo)[0]
                p = bsdf.pdf(ctx, si, bs.wo)
            else:
                e = p = 0.0
            out.append((w[0], e, p, wo))
    w, e, p, wo = zip(*out)
    return np.array(w), np.array(e), np.array(p), np.array(wo)


def test_mitsuba_sample_visible_weights_and_albedo():
    mi = _mitsuba()
    # sample_visible=True: weight = eval / pdf, and E[weight] = R_ss + T_ss
    rng = np.random.default_rng(17)
    for th, n_i, n_t, int_ior, ext_ior in ((40.0, N_AIR, N_GLASS, N_GLASS,
                                            N_AIR),
                                           (30.0, N_GLASS, N_AIR, N_AIR,
                                            N_GLASS)):
        alpha, dist = 0.3, "ggx"
        bsdf = _mi_bsdf(mi, dist, alpha, int_ior, ext_ior)
        wi = _f32(mr.incident_direction(th))
        w, e, p, _ = _mi_sample(mi, bsdf, wi, 4096, rng)
        ok = w > 0
        np.testing.assert_allclose(w[ok], e[ok] / p[ok], rtol=1e-4)
        tot = mr.hemispherical_totals(th, n_i, n_t, alpha, dist)
        albedo = tot.reflectance + tot.transmittance
        sigma = w.std() / math.sqrt(w.size)
        assert abs(w.mean() - albedo) < 4 * sigma + 1e-4
        assert tot.loss > 0.005      # the test can see the masking loss


def test_mitsuba_sample_not_visible_is_biased():
    mi = _mitsuba()
    # Mitsuba 3.9.1, sample_visible=False: the normal is sampled from the
    # distribution with alpha_s = alpha (1.2 - 0.2 sqrt|cos theta_i|) but the
    # weight omits D_alpha(m) / D_alpha_s(m), so weight / (eval/pdf) =
    # D_alpha_s(m) / D_alpha(m) != 1 (the estimator is biased).
    if mi.__version__ != "3.9.1":
        pytest.skip(f"documents Mitsuba 3.9.1 (have {mi.__version__})")
    rng = np.random.default_rng(19)
    th, alpha = 50.0, 0.1
    for dist in DISTS:
        bsdf = _mi_bsdf(mi, dist, alpha, sample_visible=False)
        wi = _f32(mr.incident_direction(th))
        w, e, p, wo = _mi_sample(mi, bsdf, wi, 400, rng)
        ok = (w > 0) & (p > 0)
        ratio = w[ok] / (e[ok] / p[ok])
        assert ratio.max() > 1.05 or ratio.min() < 0.95
        refl = wo[ok, 2] > 0
        h = np.where(refl[:, None], mr.reflection_half_vector(wi, wo[ok]),
                     mr.transmission_half_vector(wi, wo[ok], N_AIR, N_GLASS))
        a_s = alpha * (1.2 - 0.2 * math.sqrt(abs(wi[2])))
        np.testing.assert_allclose(
            ratio, mr.ndf(h, a_s, dist) / mr.ndf(h, alpha, dist), rtol=1e-3)
