"""Unpolarized Fresnel reflection and Snell refraction (vsjax._interface)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsjax._interface import cos_snell, fresnel_r

NU = np.linspace(1e-3, 1, 200)


def _transmittance(nu_i, n_i, n_t):
    """Fresnel power transmittance from the amplitude coefficients t_s, t_p:
    an independent formula, so R + T = 1 checks the reflectance."""
    nu_t = np.sqrt(1 - (n_i / n_t) ** 2 * (1 - nu_i**2))
    ts = 2 * n_i * nu_i / (n_i * nu_i + n_t * nu_t)
    tp = 2 * n_i * nu_i / (n_t * nu_i + n_i * nu_t)
    return (n_t * nu_t) / (n_i * nu_i) * 0.5 * (ts**2 + tp**2)


def test_matched_indices_reflect_nothing():
    """No interface, no reflection: R = 0 at every angle off grazing."""
    assert np.max(np.asarray(fresnel_r(jnp.asarray(NU), 1.3, 1.3))) < 1e-15


@pytest.mark.parametrize("n", [1.0001, 1.495, 2.5])
def test_normal_incidence(n):
    """R = ((n - 1) / (n + 1))^2 at normal incidence, from either side."""
    want = ((n - 1) / (n + 1)) ** 2
    np.testing.assert_allclose(float(fresnel_r(1.0, 1.0, n)), want, rtol=1e-13)
    np.testing.assert_allclose(float(fresnel_r(1.0, n, 1.0)), want, rtol=1e-13)


def test_total_internal_reflection():
    """Beyond the critical angle (sin > 1/n) R = 1 and the refracted cosine is 0."""
    n = 1.495
    nu_c = np.sqrt(1 - 1 / n**2)
    nu = jnp.asarray(np.linspace(0, nu_c * (1 - 1e-9), 50))
    assert np.all(np.asarray(fresnel_r(nu, n, 1.0)) == 1)
    assert np.all(np.asarray(cos_snell(nu, n, 1.0)) == 0)
    assert float(fresnel_r(nu_c * 1.001, n, 1.0)) < 1


@pytest.mark.parametrize("n_i,n_t", [(1.0, 1.495), (1.495, 1.0), (1.0, 2.5)])
def test_energy_and_reciprocity(n_i, n_t):
    """R + T = 1 (T from the amplitude transmission coefficients), and the
    reflectance is the same for the reverse path (Stokes reciprocity)."""
    nu_t = np.asarray(cos_snell(jnp.asarray(NU), n_i, n_t))
    ok = nu_t > 0
    r = np.asarray(fresnel_r(jnp.asarray(NU), n_i, n_t))
    np.testing.assert_allclose(r[ok] + _transmittance(NU[ok], n_i, n_t), 1, atol=1e-13)
    r_back = np.asarray(fresnel_r(jnp.asarray(nu_t[ok]), n_t, n_i))
    np.testing.assert_allclose(r_back, r[ok], atol=1e-13)


def test_snell_law():
    """n_i sin(theta_i) = n_t sin(theta_t)."""
    nu_t = np.asarray(cos_snell(jnp.asarray(NU), 1.0, 1.495))
    np.testing.assert_allclose(np.sqrt(1 - NU**2), 1.495 * np.sqrt(1 - nu_t**2), atol=1e-13)


def test_brewster_angle():
    """At Brewster's angle tan(theta) = n_t / n_i the p-wave is not reflected,
    so R = r_s^2 / 2 with r_s = cos(2 theta_B) ... = (n_t^2 - n_i^2) / (n_t^2 + n_i^2)."""
    n = 1.495
    theta = np.arctan(n)
    r_s = (n**2 - 1) / (n**2 + 1)
    np.testing.assert_allclose(float(fresnel_r(np.cos(theta), 1.0, n)), 0.5 * r_s**2, rtol=1e-12)


def test_grazing_incidence_reflects_everything():
    assert float(fresnel_r(0.0, 1.0, 1.495)) == 1.0
    assert float(fresnel_r(0.0, 1.0, 1.0)) == 1.0


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_gradients_finite(dtype):
    """d R / d nu and d R / d n are finite at grazing, at the critical angle and at
    normal incidence, in both precisions."""
    n = 1.495
    nu_c = np.sqrt(1 - 1 / n**2)
    points = jnp.asarray([0.0, 1e-6, nu_c, nu_c * 1.0001, 0.5, 1.0], dtype)
    for n_i, n_t in ((1.0, n), (n, 1.0), (1.0, 1.0)):
        f = lambda nu, ni: fresnel_r(nu, ni, jnp.asarray(n_t, dtype))
        g_nu = jax.vmap(jax.grad(f), in_axes=(0, None))(points, jnp.asarray(n_i, dtype))
        g_n = jax.vmap(jax.grad(f, argnums=1), in_axes=(0, None))(points, jnp.asarray(n_i, dtype))
        g_snell = jax.vmap(jax.grad(lambda nu: cos_snell(nu, jnp.asarray(n_i, dtype), jnp.asarray(n_t, dtype))))(points)
        assert np.all(np.isfinite(np.asarray(g_nu))) and np.all(np.isfinite(np.asarray(g_n)))
        assert np.all(np.isfinite(np.asarray(g_snell)))
