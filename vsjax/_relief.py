"""Micro-reliefs of a rough face: isotropic facet-normal distributions.

Protocol: a relief (`AbstractRelief`) gives, in the face's local frame (z along
the macroscopic normal on the side the light comes from):

- `D(nu_m)`: density of facet normals per unit solid angle, normalised so that
  the integral of D(m) cos(theta_m) d omega_m is 1 (unit projected area);
- `smith_lambda(nu)`: Smith's Lambda for a direction of cosine ``nu`` (> 0);
  G1 = 1 / (1 + Lambda) is the fraction of the relief visible from it;
- `sample_visible(vx, vy, vz, u1, u2)`: a facet normal m drawn from the
  distribution of normals *visible* from direction v (v_z > 0, v pointing away
  from the surface), D_v(m) = G1(v) max(0, v.m) D(m) / v_z (Heitz 2014).

All functions are elementwise over arrays (lanes) and pure jnp.  The roughness
`alpha` is an array field, so a new roughness never recompiles.

Beckmann: D = exp(-tan^2/alpha^2) / (pi alpha^2 cos^4), alpha the RMS slope,
Lambda = (erf(a) - 1)/2 + exp(-a^2) / (2 a sqrt(pi)), a = 1 / (alpha tan theta).
GGX (Trowbridge-Reitz): D = alpha^2 / (pi cos^4 (alpha^2 + tan^2)^2),
Lambda = (sqrt(1 + alpha^2 tan^2) - 1) / 2.  Both are "stretchable": the
distribution for roughness alpha is the alpha = 1 one with slopes scaled by alpha,
so visible normals are sampled by stretching v, sampling slopes at alpha = 1,
and un-stretching (Heitz and d'Eon 2014).
"""

import math

import equinox as eqx
import jax.numpy as jnp
from jax import Array
from jax.scipy.special import erf, erfinv

from ._fastmath import cos_2pi, sin_2pi

# Newton-bisection iterations for the Beckmann visible-slope inversion: each halves
# the bracket at worst, and Newton converges quadratically once inside it
_BECKMANN_ITERATIONS = 12
# slopes below this are "minus infinity" for the Beckmann bracket (erfc(6) = 2e-17)
_SLOPE_FLOOR = -6.0
_SQRT_PI = math.sqrt(math.pi)


def _tan2(nu):
    nu2 = nu * nu
    return jnp.maximum(1 - nu2, 0) / jnp.maximum(nu2, jnp.finfo(nu.dtype).tiny)


class AbstractRelief(eqx.Module):
    """An isotropic distribution of facet normals (see the module docstring)."""

    alpha: eqx.AbstractVar[Array]

    def G1(self, nu: Array) -> Array:
        return 1 / (1 + self.smith_lambda(nu))

    def sample_visible(self, vx, vy, vz, u1, u2):
        """Visible normal for direction v (unit, vz > 0): stretch, sample, unstretch."""
        a = self.alpha.astype(vz.dtype)
        sx, sy, sz = a * vx, a * vy, vz
        norm = jnp.sqrt(sx * sx + sy * sy + sz * sz)
        sx, sy, sz = sx / norm, sy / norm, sz / norm
        # azimuth of the stretched direction; the slopes are sampled in its plane
        rho = jnp.sqrt(sx * sx + sy * sy)
        flat = rho < 1e-12
        cos_phi = jnp.where(flat, 1, sx / jnp.where(flat, 1, rho))
        sin_phi = jnp.where(flat, 0, sy / jnp.where(flat, 1, rho))
        slope_x, slope_y = self._unit_visible_slopes(sz, u1, u2)
        # rotate into the frame of v and unstretch; a facet of slopes (p, q)
        # has normal (-p, -q, 1)
        px = a * (cos_phi * slope_x - sin_phi * slope_y)
        py = a * (sin_phi * slope_x + cos_phi * slope_y)
        inv = 1 / jnp.sqrt(px * px + py * py + 1)
        return -px * inv, -py * inv, inv


class Beckmann(AbstractRelief):
    """Beckmann relief; `alpha` is the RMS slope (Walter et al. 2007)."""

    alpha: Array = eqx.field(converter=jnp.asarray)

    def D(self, nu_m: Array) -> Array:
        a2 = self.alpha.astype(nu_m.dtype) ** 2
        nu2 = nu_m * nu_m
        return jnp.where(nu_m > 0, jnp.exp(-_tan2(nu_m) / a2) / (math.pi * a2 * nu2 * nu2), 0)

    def smith_lambda(self, nu: Array) -> Array:
        a = nu / (self.alpha.astype(nu.dtype) * jnp.sqrt(jnp.maximum(1 - nu * nu, jnp.finfo(nu.dtype).tiny)))
        return 0.5 * (erf(a) - 1) + jnp.exp(-a * a) / (2 * _SQRT_PI * a)

    def _unit_visible_slopes(self, nu, u1, u2):
        """Slopes (along, across the view) of a visible facet, alpha = 1.

        Along the view the density is (c - p) exp(-p^2) on p < c = cot(theta),
        with CDF proportional to C(p) = c (1 + erf p) / 2 + exp(-p^2) / (2 sqrt pi);
        it is inverted by safeguarded Newton steps on [_SLOPE_FLOOR, c].  Across
        the view the slope is Gaussian, independent: q = erfinv(2 u2 - 1).
        """
        dt = nu.dtype
        sin = jnp.sqrt(jnp.maximum(1 - nu * nu, 0))
        c = jnp.minimum(nu / jnp.maximum(sin, 1e-12), 1e6)

        def cdf(p):
            return 0.5 * c * (1 + erf(p)) + jnp.exp(-p * p) / (2 * _SQRT_PI)

        target = u1 * cdf(c)
        lo = jnp.full_like(nu, _SLOPE_FLOOR)
        hi = jnp.minimum(c, 6.0)  # beyond 6 the density is negligible (exp(-36))
        p = 0.5 * (lo + hi)
        for _ in range(_BECKMANN_ITERATIONS):
            f = cdf(p) - target
            lo = jnp.where(f < 0, p, lo)
            hi = jnp.where(f < 0, hi, p)
            slope = (c - p) * jnp.exp(-p * p) / _SQRT_PI
            newton = p - f / jnp.where(slope > 0, slope, 1)
            inside = (newton >= lo) & (newton <= hi) & (slope > 0)
            p = jnp.where(inside, newton, 0.5 * (lo + hi))
        q = erfinv(jnp.clip(2 * u2 - 1, -1 + jnp.finfo(dt).eps, 1 - jnp.finfo(dt).eps))
        return p, q


class GGX(AbstractRelief):
    """GGX (Trowbridge-Reitz) relief; `alpha` as in Walter et al. 2007."""

    alpha: Array = eqx.field(converter=jnp.asarray)

    def D(self, nu_m: Array) -> Array:
        a2 = self.alpha.astype(nu_m.dtype) ** 2
        nu2 = nu_m * nu_m
        t = a2 + _tan2(nu_m)
        return jnp.where(nu_m > 0, a2 / (math.pi * nu2 * nu2 * t * t), 0)

    def smith_lambda(self, nu: Array) -> Array:
        a2 = self.alpha.astype(nu.dtype) ** 2
        return 0.5 * (jnp.sqrt(1 + a2 * _tan2(nu)) - 1)

    def _unit_visible_slopes(self, nu, u1, u2):
        """Slopes of a visible facet at alpha = 1, by the projected-disk
        construction: the visible unit-GGX normals seen from v are the normals
        of a hemisphere, whose projection on the plane normal to v is a disk
        (a half-disk of it warped by the hemisphere's tilt)."""
        sin = jnp.sqrt(jnp.maximum(1 - nu * nu, 0))
        r = jnp.sqrt(u1)
        t1 = r * cos_2pi(u2)
        t2 = r * sin_2pi(u2)
        s = 0.5 * (1 + nu)
        t2 = (1 - s) * jnp.sqrt(jnp.maximum(1 - t1 * t1, 0)) + s * t2
        # the hemisphere point t1 e_across + t2 e_in + w v, with v = (sin, 0, nu),
        # e_across = (0, 1, 0) and e_in = v x e_across = (-nu, 0, sin)
        w = jnp.sqrt(jnp.maximum(1 - t1 * t1 - t2 * t2, 0))
        mx = -t2 * nu + w * sin
        my = t1
        mz = jnp.maximum(t2 * sin + w * nu, 1e-12)
        # slopes of that normal (alpha = 1): (p, q) = -(mx, my) / mz
        return -mx / mz, -my / mz
