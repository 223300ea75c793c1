"""The instrument model (`vsjax._instrument`): quadrature, masks, cone fractions,
integrating-sphere and goniometer integrals, and field validation.

Independent references: the projected solid angle of a spherical cap of
half-angle c whose axis makes the angle s with the normal (and lies above the
horizon), pi sin^2(c) cos(s) (the cap's vector moment points along its axis),
and a fine integration in coordinates centred on the cone axis.
"""

import math
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vsjax
from vsjax import _instrument
from vsjax._instrument import Goniometer, IntegratingSphere, goniometer_integrals, sphere_values

GRIDS = [
    {},  # the default: 2.5 x 15 degrees over the hemisphere
    {"theta_edges": (0.0, 90.0), "phi_edges": (0.0, 180.0)},
    {"theta_edges": (0, 3, 11, 29.5, 47, 70, 84, 90), "phi_edges": (0, 5, 40, 90, 91, 180)},
    {"theta_edges": tuple(range(0, 91)), "phi_edges": tuple(range(0, 181, 10))},
]


def _cap(s_deg, c_deg):
    return math.pi * math.sin(math.radians(c_deg)) ** 2 * math.cos(math.radians(s_deg))


@pytest.mark.parametrize("fields", GRIDS)
def test_lambertian_integrates_exactly(fields):
    """Projected solid angles of a hemisphere-covering grid sum to pi, and a
    Lambertian f = R/pi integrated unmasked gives R to 1e-12 (also with batch axes
    and for integer input)."""
    gon = Goniometer(**fields)
    assert np.sum(gon.projected_solid_angle()) == pytest.approx(math.pi, abs=1e-13)
    R = np.array([0.0, 0.123, 0.5, 0.987])
    f = np.broadcast_to((R / math.pi)[:, None, None], (4, *gon.shape))
    for inc in (0.0, 30.0):
        for q in ("BRDF", "BTDF"):
            np.testing.assert_allclose(gon.integrate(f, q, inc, masked=False), R, rtol=0, atol=1e-12)
    ones = np.ones(gon.shape, dtype=int)
    assert gon.integrate(ones, "BTDF", 0, masked=False) == pytest.approx(math.pi, abs=1e-13)


def test_partial_grid_solid_angle():
    """A grid over theta in [0, 60], phi in [0, 90] holds the projected solid
    angle pi sin^2(60) / 2 (half the azimuths, folded)."""
    gon = Goniometer(theta_edges=np.arange(0, 61, 4.0), phi_edges=(0, 30, 90), theta_max_deg=90)
    want = math.pi * math.sin(math.radians(60)) ** 2 / 2
    assert gon.integrate(np.ones(gon.shape), "BTDF", 20.0) == pytest.approx(want, rel=1e-13)


@pytest.mark.parametrize("inc", [0.0, 1.0, 2.0, 3.3, 10.0, 20.0, 30.0, 45.0, 60.0, 75.0])
def test_cone_fraction_removes_the_cap(inc):
    """A constant f weighted by cone_fraction integrates to the analytic projected
    solid angle of the 2-degree cap, pi sin^2(2) cos(incidence) (relative 1e-5), and
    `exact_cone` integration removes exactly that from the hemisphere."""
    gon = Goniometer(theta_max_deg=90.0)
    omega = gon.projected_solid_angle()
    frac = gon.cone_fraction(inc)
    assert np.all((frac >= 0) & (frac <= 1))
    cap = _cap(inc, 2.0)
    assert np.sum(frac * omega) == pytest.approx(cap, rel=1e-5)
    if inc > 0:
        seen = gon.integrate(np.ones(gon.shape), "BRDF", inc, exact_cone=True)
        assert seen == pytest.approx(math.pi - cap, abs=1e-8)


@pytest.mark.parametrize("inc, cone, fields", [
    (10.0, 2.0, {}),
    (30.0, 2.0, {"theta_edges": tuple(range(0, 91)), "phi_edges": tuple(range(0, 181, 2))}),
    (4.0, 5.0, {"theta_edges": tuple(range(0, 91, 3)), "phi_edges": tuple(range(0, 181, 20))}),
])
def test_cone_fraction_per_bin_cone_centred(inc, cone, fields):
    """Per bin, the projected solid angle inside the cone (cone_fraction times the
    bin's) agrees, to 1e-4 of the cap's, with a fine midpoint integration in polar
    coordinates (t, psi) about the cone axis, binned by exit direction (the
    reference's own resolution limit; the total is checked to 1e-5)."""
    gon = Goniometer(specular_cone_deg=cone, **fields)
    s, c = math.radians(inc), math.radians(cone)
    nt, npsi = 600, 3000
    t = (np.arange(nt) + 0.5) * (c / nt)
    psi = (np.arange(npsi) + 0.5) * (2 * math.pi / npsi)
    T, P = np.meshgrid(t, psi, indexing="ij")
    axis = np.array([math.sin(s), 0.0, math.cos(s)])
    e1 = np.array([math.cos(s), 0.0, -math.sin(s)])
    e2 = np.array([0.0, 1.0, 0.0])
    d = (np.cos(T)[..., None] * axis + np.sin(T)[..., None] * (np.cos(P)[..., None] * e1 + np.sin(P)[..., None] * e2))
    theta = np.degrees(np.arccos(np.clip(d[..., 2], -1, 1)))
    phi = np.degrees(np.arctan2(np.abs(d[..., 1]), d[..., 0]))
    w = d[..., 2] * np.sin(T) * (c / nt) * (2 * math.pi / npsi)  # cos(theta) d omega
    hist, _, _ = np.histogram2d(theta.ravel(), phi.ravel(), bins=[gon.theta_edges, gon.phi_edges], weights=w.ravel())
    assert np.sum(hist) == pytest.approx(_cap(inc, cone), rel=1e-5)
    np.testing.assert_allclose(gon.cone_fraction(inc) * gon.projected_solid_angle(), hist, rtol=0, atol=1e-4 * _cap(inc, cone))


def test_cone_fraction_converged(monkeypatch):
    """cone_fraction changes by less than 1e-5 when the theta sub-sampling is made
    16 times finer (small bins, a cone containing the normal, a grazing cone)."""
    cases = [
        (Goniometer(), 10.0),
        (Goniometer(theta_edges=tuple(range(0, 91)), phi_edges=tuple(range(0, 181, 2))), 30.0),
        (Goniometer(specular_cone_deg=5.0, theta_edges=tuple(range(0, 91, 3)), phi_edges=tuple(range(0, 181, 20))), 4.0),
        (Goniometer(), 89.0),
    ]
    coarse = [g.cone_fraction(inc) for g, inc in cases]
    monkeypatch.setattr(_instrument, "_CONE_SUBSAMPLES", 16 * _instrument._CONE_SUBSAMPLES)
    _instrument._cone_fraction.cache_clear()
    try:
        for (g, inc), c in zip(cases, coarse):
            np.testing.assert_allclose(g.cone_fraction(inc), c, rtol=0, atol=1e-5)
    finally:
        _instrument._cone_fraction.cache_clear()


def _cone_masked(gon, inc):
    """Bins masked for the BRDF but measured for the BTDF: the cone's bins."""
    return gon.mask("BTDF", inc) & ~gon.mask("BRDF", inc)


def test_masks_default_goniometer():
    """Default rig: BRDF at 0 degrees fully masked; BTDF at 0 degrees masked only
    beyond 85 degrees; at 10, 30, 60 degrees exactly the two bins touching the
    specular direction (theta = incidence -+ 2.5, first phi bin) are masked besides
    the grazing rows, and the BTDF has no cone."""
    gon = Goniometer()
    theta_c, _ = gon.bin_centres()
    grazing = theta_c > 85.0
    assert grazing.sum() == 2 and theta_c[~grazing].max() < 85.0
    assert not gon.mask("BRDF", 0.0).any()
    btdf0 = gon.mask("BTDF", 0.0)
    assert np.array_equal(btdf0, np.broadcast_to(~grazing[:, None], gon.shape))
    for inc in (10.0, 30.0, 60.0):
        for q in ("BRDF", "BTDF"):
            assert not gon.mask(q, inc)[grazing].any()
            assert np.array_equal(gon.mask("BTDF", inc), btdf0)
        cone = _cone_masked(gon, inc)
        i = int(round(inc / 2.5))
        want = np.zeros(gon.shape, bool)
        want[i - 1 : i + 1, 0] = True
        assert np.array_equal(cone, want), (inc, np.argwhere(cone))
    assert gon.mask("BRDF", 30.0).dtype == bool and gon.mask("BRDF", 30.0).shape == (36, 12)


def test_masks_normal_incidence_allowed_and_edge_cases():
    """With brdf_at_normal_incidence the 0-degree BRDF loses only the cone around
    the normal (first theta row) and the grazing rows; a bin whose edge merely
    touches the cone is measured; cone-masked bins are exactly those with
    cone_fraction > 0; a cone of 0 masks nothing but grazing bins."""
    gon = Goniometer(brdf_at_normal_incidence=True)
    m = gon.mask("BRDF", 0.0)
    assert not m[0].any() and m[1:34].all() and not m[34:].any()
    fine = Goniometer(theta_edges=tuple(range(0, 91)), phi_edges=tuple(range(0, 181, 5)))
    cone = _cone_masked(fine, 30.0)
    assert not cone[27].any() and not cone[32].any()  # bins [27, 28] and [32, 33] touch the cone
    assert cone[28:32, 0].all()
    for g in (gon, fine):
        for inc in (3.0, 7.0, 10.0, 33.3, 60.0):
            assert np.array_equal(_cone_masked(g, inc), (g.cone_fraction(inc) > 0) & g.mask("BTDF", inc)), inc
    none = Goniometer(specular_cone_deg=0.0)
    assert np.array_equal(none.mask("BRDF", 30.0), none.mask("BTDF", 30.0))
    assert not none.cone_fraction(30.0).any()
    scratch = gon.mask("BRDF", 30.0)  # a copy: changing it leaves the cached mask alone
    scratch[:] = False
    assert gon.mask("BRDF", 30.0).any()


def test_integrate_masked_stderr_and_arrays():
    """Masked integration sums f times projected solid angle over measured bins
    only (NaN in unmeasured bins is ignored), `where` masks further, standard
    errors add in quadrature, and JAX input (float32, jit, grad) works under
    strict promotion."""
    gon = Goniometer()
    inc = 30.0
    omega = gon.projected_solid_angle()
    m = gon.mask("BRDF", inc)
    rng = np.random.default_rng(1)
    f = rng.uniform(0.1, 0.3, gon.shape)
    s = rng.uniform(0.0, 0.01, gon.shape)
    f_nan = np.where(m, f, np.nan)
    v, e = gon.integrate_with_stderr(f_nan, np.where(m, s, np.nan), "BRDF", inc)
    assert v == pytest.approx(np.sum(f[m] * omega[m]), rel=1e-14)
    assert e == pytest.approx(math.sqrt(np.sum((s[m] * omega[m]) ** 2)), rel=1e-14)
    where = np.zeros(gon.shape, bool)
    where[5:10, 3] = True
    assert gon.integrate(f_nan, "BRDF", inc, where=where) == pytest.approx(np.sum((f * omega)[where & m]), rel=1e-14)
    fj = jnp.asarray(f, jnp.float32)
    vj = gon.integrate(fj, "BRDF", inc)
    assert vj.dtype == jnp.float32 and float(vj) == pytest.approx(np.sum(f[m] * omega[m]), rel=1e-5)
    grad = jax.jit(jax.grad(lambda a: gon.integrate(a * jnp.asarray(f), "BRDF", inc)))(jnp.asarray(2.0))
    assert float(grad) == pytest.approx(np.sum(f[m] * omega[m]), rel=1e-12)
    with pytest.raises(ValueError, match="f: shape"):
        gon.integrate(np.ones((3, 4)), "BRDF", inc)


BAD = [
    ("incidence_deg", {"incidence_deg": (0, 10, 95)}),
    ("incidence_deg", {"incidence_deg": (10, 10)}),
    ("incidence_deg", {"incidence_deg": ()}),
    ("theta_edges", {"theta_edges": (0, 50, 40, 90)}),
    ("theta_edges", {"theta_edges": (0, 95)}),
    ("theta_edges", {"theta_edges": (10,)}),
    ("phi_edges", {"phi_edges": (-5, 180)}),
    ("phi_edges", {"phi_edges": (0, float("nan"))}),
    ("specular_cone_deg", {"specular_cone_deg": -1.0}),
    ("specular_cone_deg", {"specular_cone_deg": "2"}),
    ("theta_max_deg", {"theta_max_deg": 0.0}),
    ("theta_max_deg", {"theta_max_deg": 91.0}),
    ("brdf_at_normal_incidence", {"brdf_at_normal_incidence": 1}),
]


@pytest.mark.parametrize("name, fields", BAD)
def test_bad_fields_raise(name, fields):
    """Invalid constructor fields raise ValueError naming the field."""
    with pytest.raises(ValueError, match=name):
        Goniometer(**fields)


def test_bad_arguments_raise():
    """Bad quantity or incidence arguments, and a bad sphere flag, raise ValueError
    naming what is wrong."""
    gon = Goniometer()
    with pytest.raises(ValueError, match="quantity"):
        gon.mask("R", 10.0)
    with pytest.raises(ValueError, match="incidence_deg"):
        gon.mask("BRDF", 90.0)
    with pytest.raises(ValueError, match="incidence_deg"):
        gon.cone_fraction(-1.0)
    with pytest.raises(ValueError, match="specular_included"):
        IntegratingSphere(specular_included="yes")


def _fake_estimate(gon, brdf, btdf, R_specular, T_direct):
    z = np.zeros(gon.shape)
    return types.SimpleNamespace(
        brdf=np.broadcast_to(brdf, gon.shape), btdf=np.broadcast_to(btdf, gon.shape), brdf_stderr=z, btdf_stderr=z,
        R_specular=R_specular, T_direct=T_direct, R=brdf * math.pi + R_specular, T=btdf * math.pi + T_direct,
        R_stderr=0.0, T_stderr=0.0,
    )


def test_goniometer_and_sphere_values_with_deltas():
    """On a Lambertian estimate with deltas: the sphere sees everything (or R without
    the specular reflection in SCE mode); the goniometer sees the measured bins, the
    direct beam but not the specular reflection (inside the cone); with no cone it
    sees the specular reflection too; at normal incidence it sees no BRDF."""
    gon = Goniometer()
    est = _fake_estimate(gon, 0.2 / math.pi, 0.3 / math.pi, 0.04, 0.01)
    sv = sphere_values(est)
    assert (sv["R"], sv["T"]) == pytest.approx((0.24, 0.31))
    assert sphere_values(est, IntegratingSphere(specular_included=False))["R"] == pytest.approx(0.2)
    for inc in (10.0, 30.0):
        out = goniometer_integrals(est, inc, gon)
        wR, wT = np.sum(gon.weights("BRDF", inc)), np.sum(gon.weights("BTDF", inc))
        assert out["R_solid_angle"] == pytest.approx(wR) and out["T_solid_angle"] == pytest.approx(wT)
        assert wR < wT < math.pi
        assert out["R"] == pytest.approx(0.2 / math.pi * wR, rel=1e-13)
        assert out["T"] == pytest.approx(0.3 / math.pi * wT + 0.01, rel=1e-13)
        exact = gon.integrals(est, inc, exact_cone=True)
        assert exact["R"] == pytest.approx(0.2 / math.pi * (wT - _cap(inc, 2.0)), rel=1e-5)
        no_cone = Goniometer(specular_cone_deg=0.0).integrals(est, inc)
        assert no_cone["R"] == pytest.approx(0.2 / math.pi * wT + 0.04, rel=1e-13)
    normal = gon.integrals(est, 0.0)
    assert normal["R"] == 0.0 and normal["R_solid_angle"] == 0.0
    with pytest.raises(ValueError, match="angular tallies"):
        gon.integrals(types.SimpleNamespace(brdf=None, btdf=None, brdf_stderr=None, btdf_stderr=None), 10.0)


def test_grid_drives_forward():
    """`grid()` is an AngularGrid that vsjax.forward accepts; the unmasked integrals
    of its BRDF and BTDF are R - R_specular and T - T_direct to 1e-10, and the
    goniometer and sphere integrals of the Estimate are consistent with it."""
    gon = Goniometer()
    grid = gon.grid()
    assert isinstance(grid, vsjax.AngularGrid) and Goniometer.from_grid(grid) == gon
    est = vsjax.forward(1.55, 1.495, 0.155, 0.001, 0.75, incidence=30.0, photons=2000, steps=500, grid=grid)
    assert est.brdf.shape == gon.shape
    R_diffuse = gon.integrate(np.asarray(est.brdf), "BRDF", 30.0, masked=False)
    T_diffuse = gon.integrate(est.btdf, "BTDF", 30.0, masked=False)
    assert float(R_diffuse) == pytest.approx(float(est.R - est.R_specular), abs=1e-10)
    assert float(T_diffuse) == pytest.approx(float(est.T - est.T_direct), abs=1e-10)
    v, e = gon.integrate_with_stderr(est.brdf, est.brdf_stderr, "BRDF", 30.0, masked=False)
    assert 0 < float(e) < 3 * float(est.R_stderr)
    out = gon.integrals(est, 30.0)
    assert float(out["R"]) == pytest.approx(float(gon.integrate(est.brdf, "BRDF", 30.0)), rel=1e-14)
    assert 0.9 * float(R_diffuse) < float(out["R"]) < float(R_diffuse)
    assert float(out["T"]) == pytest.approx(float(gon.integrate(est.btdf, "BTDF", 30.0) + est.T_direct), rel=1e-14)
    assert float(sphere_values(est)["R"]) == float(est.R)
