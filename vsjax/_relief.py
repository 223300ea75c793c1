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

Tabulated: D given on a grid of slope angles theta_m (degrees at the API),
linear in between; shapes: the table (n,), everything else elementwise.  It is
not stretchable: its visible normals come from quantile tables precomputed at
construction (see `Tabulated`), and a face with it never shares a bounce with a
face of another table (`_walk.step_general`).
"""

import functools
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.scipy.special import erf, erfinv

from ._fastmath import cos_2pi, sin_2pi

# slopes below this are "minus infinity" for the Beckmann inversion (erfc(6) = 2e-17)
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
        C(p) = u1 C(c) is solved by `_BECKMANN_NEWTON` Newton steps from the
        table `_beckmann_quantiles` (the bracketed Newton-bisection it replaces
        took 12 iterations, 42 percent of a rough-faced walk).  Across the view
        the slope is Gaussian, independent: q = erfinv(2 u2 - 1).
        """
        dt = nu.dtype
        sin = jnp.sqrt(jnp.maximum(1 - nu * nu, 0))
        c = jnp.minimum(nu / jnp.maximum(sin, 1e-12), 1e6)
        clip = lambda u: jnp.clip(2 * u - 1, -1 + jnp.finfo(dt).eps, 1 - jnp.finfo(dt).eps)

        def cdf(p):
            return 0.5 * c * (1 + erf(p)) + jnp.exp(-p * p) / (2 * _SQRT_PI)

        target = u1 * cdf(c)
        hi = jnp.minimum(c, -_SLOPE_FLOOR)
        p = _beckmann_guess(c, erfinv(clip(u1)), dt)
        for _ in range(_BECKMANN_NEWTON):
            slope = (c - p) * jnp.exp(-p * p) / _SQRT_PI
            p = jnp.clip(p - (cdf(p) - target) / jnp.where(slope > 0, slope, 1), _SLOPE_FLOOR, hi)
        return p, erfinv(clip(u2))


# The Beckmann inversion's start: p on a grid of x = atan(c) 2 / pi (c = 0 to
# infinity) and z = erfinv(2 u - 1) (where p -> z as c -> infinity, and p is
# nearly linear in z in both tails), bilinear in between.  Measured against a
# float64 bisection to 1e-16 (4e5 random c log-uniform in [1e-3, 1e6], u in
# [1e-6, 1 - 1e-6]): the table alone is within 1.2e-3, one Newton step within
# 4e-6, two within 2e-10 in float64; in float32 two steps reach the rounding
# floor of the CDF (99.9 percent within 1e-5, as 60 steps).
_BECKMANN_NODES = (65, 97)  # x, z
_BECKMANN_Z = 6.0  # z in [-6, 6]
_BECKMANN_NEWTON = 2


@functools.lru_cache(maxsize=None)
def _beckmann_quantiles() -> np.ndarray:
    """The slopes p at the table's nodes, by bisection in float64 (60 halvings
    of [-6, min(c, 6)]: exact to 1e-17)."""
    nx, nz = _BECKMANN_NODES
    x, z = np.meshgrid(np.linspace(0, 1, nx), np.linspace(-_BECKMANN_Z, _BECKMANN_Z, nz), indexing="ij")
    c = np.minimum(np.tan(0.5 * np.pi * np.minimum(x, 1 - 1e-12)), 1e6)
    erf_ = np.vectorize(math.erf)
    cdf = lambda p: 0.5 * c * (1 + erf_(p)) + np.exp(-p * p) / (2 * _SQRT_PI)
    target = 0.5 * (1 + erf_(z)) * cdf(c)
    lo, hi = np.full_like(c, _SLOPE_FLOOR), np.minimum(c, -_SLOPE_FLOOR)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = cdf(mid) < target
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def _beckmann_guess(c, z, dt):
    """`_beckmann_quantiles` interpolated at (c, z)."""
    nx, nz = _BECKMANN_NODES
    table = jnp.asarray(_beckmann_quantiles(), dt)
    x = jnp.arctan(c) * ((nx - 1) * 2 / math.pi)
    y = (jnp.clip(z, -_BECKMANN_Z, _BECKMANN_Z) + _BECKMANN_Z) * ((nz - 1) / (2 * _BECKMANN_Z))
    i = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, nx - 2)
    j = jnp.clip(jnp.floor(y).astype(jnp.int32), 0, nz - 2)
    fx, fy = x - i.astype(dt), y - j.astype(dt)
    return ((table[i, j] * (1 - fy) + table[i, j + 1] * fy) * (1 - fx)
            + (table[i + 1, j] * (1 - fy) + table[i + 1, j + 1] * fy) * fx)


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


# ----------------------------------------------------------------------------
# A tabulated relief
#
# Sizes of the internal tables (fixed, so that every table of the same input
# length has the same array shapes and a new table never recompiles).
_N_NU = 1025  # Smith Lambda: uniform in nu = cos(theta) over [0, 1]
_N_VIEW = 257  # visible slope along the view: view polar angle uniform over [0, 90] deg
_N_SLOPE = 257  # slope across the view: arctan|p| uniform over [0, support]
_N_U = 513  # quantile nodes: s = (2/pi) asin(sqrt(u)) uniform over [0, 1]
_N_QUAD = 2049  # quadrature nodes (per slope) of the precomputation
_N_GAUSS = 8  # Gauss-Legendre nodes per interval of the input table
# the tail of the table beyond the angle where the mass left is below this
# fraction is not sampled (it cannot be seen in any tally)
_TAIL_MASS = 1e-14


def _interval_quadrature(breaks):
    """Gauss-Legendre nodes and weights over each interval of `breaks` (radians):
    exact for the piecewise-linear D times the smooth cos sin of the integrals."""
    x, w = np.polynomial.legendre.leggauss(_N_GAUSS)
    a, b = breaks[:-1, None], breaks[1:, None]
    nodes = 0.5 * (a + b) + 0.5 * (b - a) * x[None, :]
    weights = 0.5 * (b - a) * w[None, :]
    return nodes, weights


def _inverse_cdf(x, cdf, u):
    """Quantiles at `u` of the piecewise-constant density whose CDF at the nodes
    `x` is `cdf` (non-decreasing, any positive scale)."""
    total = cdf[-1]
    if not total > 0:
        return np.zeros_like(u)
    c = cdf / total
    idx = np.clip(np.searchsorted(c, u, side="right"), 1, len(x) - 1)
    lo, hi = c[idx - 1], c[idx]
    frac = np.where(hi > lo, (u - lo) / np.where(hi > lo, hi - lo, 1.0), 1.0)
    return x[idx - 1] + np.clip(frac, 0.0, 1.0) * (x[idx] - x[idx - 1])


def _cumtrapz(y, x, axis=-1):
    y, x = np.moveaxis(y, axis, -1), np.moveaxis(x, axis, -1)
    part = 0.5 * (y[..., 1:] + y[..., :-1]) * np.diff(x, axis=-1)
    out = np.concatenate([np.zeros(part.shape[:-1] + (1,)), np.cumsum(part, axis=-1)], axis=-1)
    return np.moveaxis(out, -1, axis)


def _check_table(theta_m_deg, density):
    """Validated (theta in radians, density) as float64 numpy arrays."""
    t = np.asarray(theta_m_deg, dtype=np.float64)
    d = np.asarray(density, dtype=np.float64)
    if t.ndim != 1 or d.shape != t.shape:
        raise ValueError(f"theta_m_deg and density must be 1-D of the same length, got shapes {t.shape} and {d.shape}")
    if t.size < 3:
        raise ValueError(f"need at least 3 table rows, got {t.size}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(d))):
        raise ValueError("theta_m_deg and density must be finite")
    if np.any(np.diff(t) <= 0):
        i = int(np.nonzero(np.diff(t) <= 0)[0][0])
        raise ValueError(f"theta_m_deg must increase strictly: entry {i + 1} ({t[i + 1]:g}) after {t[i]:g}")
    if t[0] < 0 or t[-1] >= 90:
        raise ValueError(f"theta_m_deg must lie within [0, 90) degrees, got [{t[0]:g}, {t[-1]:g}]")
    if np.any(d < 0):
        i = int(np.nonzero(d < 0)[0][0])
        raise ValueError(f"density must be >= 0: entry {i} ({d[i]:g}) at theta_m = {t[i]:g} deg")
    if not np.any(d > 0):
        raise ValueError("density is zero everywhere")
    return np.radians(t), d


def _tabulate(t, d, sampling=True):
    """Everything `Tabulated` needs from a table (t radians, d >= 0, any scale).

    The relief is D(theta) linear between the table's angles, D(theta) = d[0]
    below the first angle and 0 beyond the last.  In slope space (p, q), a facet
    normal (-p, -q, 1)/sqrt(1 + p^2 + q^2) of slope r = tan(theta_m) has the
    density P22(p, q) = D(theta_m) cos^4(theta_m) = f(r), and the marginal slope
    density is P2(p) = integral of f(sqrt(p^2 + q^2)) dq.  Without `sampling`
    only the normalisation, alpha and the Lambda table (for callers that need G1
    alone, e.g. `_peak`).
    """
    breaks = np.concatenate([[0.0], t]) if t[0] > 0 else t.copy()
    nodes, weights = _interval_quadrature(breaks)
    dn = np.interp(nodes, t, d, left=d[0], right=0.0)
    ring = 2 * np.pi * dn * np.cos(nodes) * np.sin(nodes) * weights  # mass per node
    norm = float(ring.sum())
    d = d / norm
    ring = ring / norm
    alpha = math.sqrt(float(np.sum(ring * np.tan(nodes) ** 2)))  # RMS slope
    # support: where the table ends (or its density is zero from there on),
    # cut further where the mass beyond is negligible
    positive = np.nonzero(d > 0)[0]
    top = t[min(positive[-1] + 1, len(t) - 1)]
    beyond = 1.0 - np.cumsum(ring.sum(axis=1))  # mass above each break
    small = np.nonzero(beyond < _TAIL_MASS)[0]
    if small.size:
        top = min(top, breaks[small[0] + 1])
    R = math.tan(top)

    def f(r):
        return np.interp(np.arctan(r), t, d, left=d[0], right=0.0) / (1 + r * r) ** 2

    # P2 on slopes p = tan(psi), psi uniform over [0, top]; the integral over q
    # in the same angle variable, q = tan(chi) (resolves narrow and wide tails)
    psi = np.linspace(0.0, top, _N_QUAD)
    p = np.tan(psi)
    frac = np.linspace(0.0, 1.0, _N_QUAD)
    # the conditional q tables below use fewer slopes; here all of them
    chi_max = np.arctan(np.sqrt(np.maximum(R * R - p * p, 0.0)))
    P2 = np.empty_like(p)
    for k in range(0, _N_QUAD, 256):  # in blocks: bounded memory
        sl = slice(k, k + 256)
        chi = chi_max[sl, None] * frac[None, :]
        q = np.tan(chi)
        g = f(np.sqrt(p[sl, None] ** 2 + q * q)) / np.cos(chi) ** 2
        P2[sl] = 2 * np.trapezoid(g, chi, axis=1)
    # Smith: Lambda(nu) = Lt(c) / c, c = cot(theta) = nu / sqrt(1 - nu^2),
    # Lt(c) = integral over p > c of (p - c) P2(p) dp (finite at grazing)
    nu = np.linspace(0.0, 1.0, _N_NU)
    c = nu / np.sqrt(np.maximum(1 - nu * nu, 1e-300))
    dp = P2 / np.cos(psi) ** 2  # P2 per unit psi
    Lt = np.trapezoid(np.maximum(p[None, :] - c[:, None], 0.0) * dp[None, :], psi, axis=1)
    Lt[-1] = 0.0
    if not sampling:
        return dict(theta_m=t, density=d, alpha=alpha, support=top, lambda_table=Lt, mass=norm)
    # visible slope along the view: density (c - p) P2(p) on p < c
    s = np.linspace(0.0, 1.0, _N_U)
    u = np.sin(0.5 * np.pi * s) ** 2
    ps = np.concatenate([-p[:0:-1], p])
    P2s = np.concatenate([P2[:0:-1], P2])
    theta_v = np.linspace(0.0, 0.5 * np.pi, _N_VIEW)
    p_table = np.empty((_N_VIEW, _N_U))
    for j, tv in enumerate(theta_v):
        cv = math.cos(tv) / math.sin(tv) if tv > 0 else math.inf
        if cv >= R:
            x, dens = ps, P2s * (cv - ps if math.isfinite(cv) else 1.0)
        else:  # the cut p = c becomes a node of the CDF
            keep = ps < cv
            x = np.concatenate([ps[keep], [cv]])
            dens = np.concatenate([P2s[keep] * (cv - ps[keep]), [0.0]])
        p_table[j] = np.minimum(_inverse_cdf(x, _cumtrapz(dens, x), u), cv)
    # slope across the view given |p|: density f(sqrt(p^2 + q^2)) in q
    psi_q = np.linspace(0.0, top, _N_SLOPE)
    pq = np.tan(psi_q)
    q_table = np.empty((_N_SLOPE, _N_U))
    sym = np.linspace(-1.0, 1.0, _N_QUAD)
    for j, pj in enumerate(pq):
        cm = math.atan(math.sqrt(max(R * R - pj * pj, 0.0)))
        q = np.tan(cm * sym)
        q_table[j] = _inverse_cdf(q, _cumtrapz(f(np.sqrt(pj * pj + q * q)), q), u)
    return dict(
        theta_m=t, density=d, alpha=alpha, support=top, lambda_table=Lt,
        p_table=p_table, q_table=q_table, mass=norm,
    )


def _smith_lambda_numpy(lambda_table, nu):
    """`Tabulated.smith_lambda` in numpy, from a `_tabulate` Lambda table."""
    nu = np.asarray(nu, dtype=np.float64)
    x = np.clip(nu, 0, 1) * (_N_NU - 1)
    i = np.clip(np.floor(x).astype(int), 0, _N_NU - 2)
    w = x - i
    lt = (1 - w) * lambda_table[i] + w * lambda_table[i + 1]
    return lt * np.sqrt(np.maximum(1 - nu * nu, 0)) / np.maximum(nu, np.finfo(np.float64).tiny)


def _lerp_table(table, x):
    """Linear interpolation of a 1-D table over a uniform grid, x in node units."""
    n = table.shape[0]
    x = jnp.clip(x, 0, n - 1)
    i = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, n - 2)
    w = x - i.astype(x.dtype)
    return (1 - w) * table[i] + w * table[i + 1]


def _bilerp_table(table, x, y):
    """Bilinear interpolation of a 2-D table over a uniform grid, (x, y) in node units."""
    nx, ny = table.shape
    x = jnp.clip(x, 0, nx - 1)
    y = jnp.clip(y, 0, ny - 1)
    i = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, nx - 2)
    j = jnp.clip(jnp.floor(y).astype(jnp.int32), 0, ny - 2)
    wx = x - i.astype(x.dtype)
    wy = y - j.astype(y.dtype)
    lo = (1 - wy) * table[i, j] + wy * table[i, j + 1]
    hi = (1 - wy) * table[i + 1, j] + wy * table[i + 1, j + 1]
    return (1 - wx) * lo + wx * hi


def _quantile_coordinate(u, n):
    """Node coordinate of a uniform u in the quantile tables (s = (2/pi) asin(sqrt u):
    nodes crowd towards u = 0 and 1, so the tails of heavy-tailed reliefs are
    resolved: the outermost cell holds a probability of 1e-5)."""
    return (2 / math.pi) * jnp.arcsin(jnp.sqrt(jnp.clip(u, 0, 1))) * (n - 1)


class Tabulated(AbstractRelief):
    """A relief given by a table of its facet-normal density D(theta_m).

    The density is linear in theta_m between the table's angles, equal to the
    first value below the first angle and 0 beyond the last; it is normalised
    at construction (integral of D cos(theta_m) d omega = 1).  `alpha` is the
    RMS slope sqrt(<tan^2 theta_m>) of the table (for Beckmann it equals its
    alpha; informational only: the walk does not use it).

    NOTE: how it is sampled.  In slope space the normals visible from a view
    at polar angle theta_v (azimuth rotated to 0) have the density
    max(0, 1 - p tan(theta_v)) P22(p, q), P22 = D cos^4: the slope p along the
    view has the marginal (c - p) P2(p) on p < c = cot(theta_v), and the slope q
    across it P22(p, q) / P2(p), independent of the view.  Both quantile
    functions are tabulated at construction (numpy, fine quadrature: view
    angles x uniforms, and |p| x uniforms) and interpolated bilinearly per lane,
    so sampling costs two table look-ups and no iteration.  Smith's Lambda is
    Lt(cot theta) / cot(theta) with Lt(c) = integral over p > c of (p - c)
    P2(p) dp, tabulated over nu = cos(theta).  All tables are array fields of
    fixed sizes: a new table of the same length does not recompile.
    Construction is numpy (not traceable); evaluation is elementwise jnp.
    """

    alpha: Array
    theta_m: Array  # (n,) radians
    density: Array  # (n,) normalised D, 1/sr
    support: Array  # largest slope angle sampled, radians
    lambda_table: Array  # (_N_NU,) Lt over nu uniform in [0, 1]
    p_table: Array  # (_N_VIEW, _N_U) visible slope along the view
    q_table: Array  # (_N_SLOPE, _N_U) slope across the view

    def __init__(self, theta_m_deg, density):
        t, d = _check_table(theta_m_deg, density)
        tab = _tabulate(t, d)
        self.alpha = jnp.asarray(tab["alpha"], jnp.float64)
        self.theta_m = jnp.asarray(tab["theta_m"], jnp.float64)
        self.density = jnp.asarray(tab["density"], jnp.float64)
        self.support = jnp.asarray(tab["support"], jnp.float64)
        self.lambda_table = jnp.asarray(tab["lambda_table"], jnp.float64)
        self.p_table = jnp.asarray(tab["p_table"], jnp.float64)
        self.q_table = jnp.asarray(tab["q_table"], jnp.float64)

    @property
    def theta_m_deg(self) -> np.ndarray:
        """The table's slope angles, degrees (numpy)."""
        return np.degrees(np.asarray(self.theta_m))

    def D(self, nu_m: Array) -> Array:
        dt = nu_m.dtype
        theta = jnp.arccos(jnp.clip(nu_m, -1, 1))
        d = jnp.interp(theta, self.theta_m.astype(dt), self.density.astype(dt), right=0.0)
        return jnp.where(nu_m > 0, d, 0)

    def smith_lambda(self, nu: Array) -> Array:
        dt = nu.dtype
        lt = _lerp_table(self.lambda_table.astype(dt), nu * (_N_NU - 1))
        tan = jnp.sqrt(jnp.maximum(1 - nu * nu, 0)) / jnp.maximum(nu, jnp.finfo(dt).tiny)
        return lt * tan

    def sample_visible(self, vx, vy, vz, u1, u2):
        """Visible normal for direction v (unit, vz > 0), from the quantile tables."""
        dt = vz.dtype
        vz = jnp.clip(vz, 0, 1)
        rho = jnp.sqrt(vx * vx + vy * vy)
        flat = rho < 1e-12
        cos_phi = jnp.where(flat, 1, vx / jnp.where(flat, 1, rho))
        sin_phi = jnp.where(flat, 0, vy / jnp.where(flat, 1, rho))
        theta_v = jnp.arccos(vz)
        p = _bilerp_table(
            self.p_table.astype(dt), theta_v * ((_N_VIEW - 1) / (0.5 * math.pi)), _quantile_coordinate(u1, _N_U)
        )
        # the interpolated quantile may pass the cut p = cot(theta_v) by a hair:
        # keep the facet visible
        p = jnp.minimum(p, vz / jnp.maximum(rho, jnp.finfo(dt).tiny))
        x = jnp.arctan(jnp.abs(p)) * ((_N_SLOPE - 1) / jnp.maximum(self.support.astype(dt), jnp.finfo(dt).tiny))
        q = _bilerp_table(self.q_table.astype(dt), x, _quantile_coordinate(u2, _N_U))
        px = cos_phi * p - sin_phi * q
        py = sin_phi * p + cos_phi * q
        inv = 1 / jnp.sqrt(px * px + py * py + 1)
        return -px * inv, -py * inv, inv

    @classmethod
    def from_relief(cls, relief: AbstractRelief, theta_m_deg) -> "Tabulated":
        """Tabulate an analytic relief (e.g. `Beckmann(0.1)`) at the angles
        `theta_m_deg` (degrees, increasing within [0, 90))."""
        t = np.asarray(theta_m_deg, dtype=np.float64)
        d = np.asarray(relief.D(jnp.asarray(np.cos(np.radians(t)), jnp.float64)), dtype=np.float64)
        return cls(t, d)

    @classmethod
    def from_file(cls, path) -> "Tabulated":
        """Read a 2-column CSV `theta_m_deg,density` (degrees; density per
        steradian, any positive scale).  Lines starting with `#` and text after
        a `#` are comments; blank lines are skipped; one header line
        `theta_m_deg,density` is allowed.  Raises ValueError naming the file,
        the row (its line number in the file) and the problem."""
        t, d = [], []
        last = None
        with open(path, encoding="utf-8") as fh:
            lines = fh.read().splitlines()
        for ln, raw in enumerate(lines, start=1):
            text = raw.split("#", 1)[0].strip()
            if not text:
                continue
            cells = [c.strip() for c in text.split(",")]
            if not t and [c.lower() for c in cells] == ["theta_m_deg", "density"]:
                continue  # the header
            if len(cells) != 2:
                raise ValueError(
                    f"{path}: row {ln}: expected 2 comma-separated values (theta_m_deg,density), got {len(cells)}"
                )
            values = []
            for name, cell in zip(("theta_m_deg", "density"), cells):
                try:
                    v = float(cell)
                except ValueError:
                    raise ValueError(f"{path}: row {ln}: {name} = {cell!r} is not a number") from None
                if not math.isfinite(v):
                    raise ValueError(f"{path}: row {ln}: {name} = {cell!r} is not finite")
                values.append(v)
            theta, dens = values
            if not 0 <= theta < 90:
                raise ValueError(f"{path}: row {ln}: theta_m_deg = {theta:g} is outside [0, 90) degrees")
            if dens < 0:
                raise ValueError(f"{path}: row {ln}: density = {dens:g} is negative")
            if last is not None and theta <= last[1]:
                raise ValueError(
                    f"{path}: row {ln}: theta_m_deg = {theta:g} does not increase "
                    f"(row {last[0]} has {last[1]:g})"
                )
            last = (ln, theta)
            t.append(theta)
            d.append(dens)
        if len(t) < 3:
            raise ValueError(f"{path}: {len(t)} data rows, need at least 3")
        if not any(x > 0 for x in d):
            raise ValueError(f"{path}: density is zero in every row")
        return cls(np.asarray(t), np.asarray(d))

    def to_file(self, path) -> None:
        """Write the (normalised) table as the CSV that `from_file` reads."""
        t, d = self.theta_m_deg, np.asarray(self.density)
        with open(path, "w", encoding="utf-8") as fh:
            fh.write("# vsjax tabulated relief: facet-normal density D(theta_m) per steradian,\n")
            fh.write("# normalised so that the integral of D cos(theta_m) d omega is 1\n")
            fh.write(f"# RMS slope {float(self.alpha):.6g}\n")
            fh.write("theta_m_deg,density\n")
            for a, b in zip(t, d):
                fh.write(f"{float(a)!r},{float(b)!r}\n")


Tabulated.__init__.__doc__ = """**Arguments:**

- `theta_m_deg`: slope angles of the facet normals, degrees, at least 3,
  strictly increasing within [0, 90).
- `density`: D at those angles, per steradian, >= 0, any positive scale (it is
  normalised so that the integral of D cos(theta_m) d omega is 1).

Invalid tables raise ValueError.
"""
