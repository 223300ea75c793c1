r"""Single-scattering phase functions of the scattering-angle cosine.

Protocol
--------
A phase function is an :class:`AbstractPhase` (an ``equinox.Module``) with

``pdf(c)``
    Density per unit cosine ``c`` of the scattering angle, normalised so that
    :math:`\int_{-1}^{1} p(c)\,dc = 1` (divide by :math:`2\pi` for a density
    per steradian).  Same shape as ``c`` (parameters broadcast against it).
    ``c`` is clipped to ``[-1, 1]`` first, so that cosines from dot products
    that round slightly past +-1 are harmless.  Dtype: the parameters' dtype
    (``c`` is cast to it); for :class:`Isotropic`, ``c``'s floating dtype.
``sample(u)``
    Inverse CDF.  ``u`` in ``(0, 1)``, any shape, gives ``c`` in ``[-1, 1]``,
    same shape and dtype as ``u`` (the parameters are cast to ``u``'s dtype).
    The map is *increasing*: ``u -> 0`` gives ``c -> -1`` (back scattering),
    ``u -> 1`` gives ``c -> +1``; :class:`Isotropic` is ``c = 2u - 1``.  All
    classes use this orientation, so for the same ``u`` the Henyey-Greenstein
    sampler and the generalized one at ``gamma = 3/2`` agree to rounding, and
    every family at ``g = 0`` agrees with :class:`Isotropic`.
``mean_cosine()``
    :math:`\langle c\rangle = \int c\,p(c)\,dc`, an array of the parameters'
    broadcast shape (a scalar for scalar parameters).
``log_pdf(c)``
    Concrete helper, ``log(pdf(c))`` by default; :class:`GeneralizedHG`
    evaluates it directly, so it stays finite where ``pdf`` underflows
    (float32, ``gamma = 10``, ``g = 0.999`` away from the peak).

Module functions: ``ghg_mean_cosine(g, gamma)`` and its inverse in ``g``,
``ghg_g_for_mean_cosine(mean_cosine, gamma)``, for comparing Gammas at a
fixed asymmetry.

Everything is ``jnp`` only: no Python branching on values, so ``jit``,
``vmap`` and ``grad`` (with respect to ``u`` and to the parameters) work, and
gradients are finite on the whole documented domain ``|g| < 1``,
``gamma > 0``.

Generalized Henyey-Greenstein (Reynolds-McCormick, Gegenbauer kernel)
---------------------------------------------------------------------
:math:`p(c) = K\,s^{-\Gamma}` with :math:`s = 1 + g^2 - 2gc`, ``g`` in
``(-1, 1)`` (``g > 0`` forward), :math:`\Gamma > 0`; :math:`\Gamma = 3/2` is
Henyey-Greenstein and :math:`\Gamma \to 0` is isotropic.  Write
:math:`\alpha = \Gamma - 1`.  The textbook forms

* :math:`K = 2\alpha g (1-g^2)^{2\alpha} / [(1+g)^{2\alpha} - (1-g)^{2\alpha}]`,
* :math:`\langle c\rangle = [2g\alpha L - (1+g^2)] / [2g(\alpha-1)]`,
  :math:`L = [(1+g)^{2\alpha} + (1-g)^{2\alpha}] / [(1+g)^{2\alpha} - (1-g)^{2\alpha}]`,
* :math:`c = [1 + g^2 - t^{-1/\alpha}] / (2g)`,
  :math:`t = u(1-g)^{-2\alpha} + (1-u)(1+g)^{-2\alpha}`,

are 0/0 at ``g = 0``, at :math:`\alpha = 0` (``gamma = 1``) and, for the
mean, at :math:`\alpha = 1` (``gamma = 2``); near those points they cancel
catastrophically (in float32 ``(1+g)^(2a) - (1-g)^(2a)`` keeps 4 of 7 digits
at ``g = 1e-4``, 2 at ``1e-6`` and none at ``1e-8``), their powers overflow float32 for ``gamma = 10``,
``g = 0.999`` (``(1-g)^-20 = 1e60``), and ``1 + g^2 - 2gc`` cancels near the
forward peak.

Stable forms.  Substitute :math:`s = (1-g^2)\,e^{w}`.  The endpoints
:math:`c = \mp 1` become :math:`w = \pm\ell` with
:math:`\ell = \log\frac{1+g}{1-g} = 2\,\mathrm{atanh}\,g`, and
:math:`p(c)\,dc \propto s^{-\alpha}\,dw \propto e^{-\alpha w}\,dw`: ``w`` is
a truncated exponential on ``[-l, l]``.  With
:math:`F(x) = \log(\sinh x / x)` (even, smooth, :math:`F(0) = 0`):

* :math:`\log K = \alpha\log(1-g^2) - \log 2 - \log\frac{\mathrm{atanh}\,g}{g}
  - F(\alpha\ell)`, evaluated in logs (``pdf = exp(log K - gamma log s)``)
  so that nothing overflows, with :math:`\log(1-g^2)` as
  ``log1p(g) + log1p(-g)``.
* :math:`s = (1-g)^2 + 2g(1-c)` for ``g >= 0`` and
  :math:`(1+g)^2 - 2g(1+c)` for ``g < 0``: both terms are non-negative, so
  the forward peak is resolved to the precision of ``c``.
* :math:`\langle s\rangle = (1-g^2)\,R`,
  :math:`R = \mathrm{sinhc}((1-\alpha)\ell) / \mathrm{sinhc}(\alpha\ell)`, so
  :math:`\langle c\rangle = g - (1-g^2)\,\mathrm{expm1}(D) / (2g)` with
  :math:`D = F((1-\alpha)\ell) - F(\alpha\ell) = Q\ell^2`.  With
  :math:`\tilde F(x) = F(x)/x^2` (finite at 0),
  :math:`Q = (1-\alpha)^2\tilde F((1-\alpha)\ell) - \alpha^2\tilde F(\alpha\ell)`
  and :math:`\ell^2/(2g) = 2g\,(\mathrm{atanh}\,g/g)^2` this is
  :math:`\langle c\rangle = g\,[1 - 2(1-g^2)(\mathrm{atanh}\,g/g)^2\,
  \frac{\mathrm{expm1}(D)}{D}\,Q]`: no division by ``g``, ``alpha`` or
  ``alpha - 1`` remains; ``gamma = 3/2`` gives ``Q = 0`` and exactly ``g``.
* Inverse CDF: with :math:`\tau = w/\ell \in [-1, 1]` and
  :math:`x = \alpha\ell`, ``tau`` has density :math:`\propto e^{-x\tau}` and
  :math:`u = P(T \ge \tau)`, so
  :math:`\tau = 1 - \log(1 + u\,\mathrm{expm1}(2x))/x` (this is the
  textbook ``t^(-1/alpha)`` in other clothes).  For ``x <= 0`` the quotient
  is :math:`h = 1 - \tau = 2u\,E(2x)\,\Lambda(r)` with
  :math:`E(z) = \mathrm{expm1}(z)/z`, :math:`r = u\,\mathrm{expm1}(2x)`,
  :math:`\Lambda(r) = \log(1+r)/r` (no division by ``x``; exact at
  ``gamma = 1``, where ``tau = 1 - 2u``); ``x > 0`` uses the mirror identity
  :math:`\tau(x, u) = -\tau(-x, 1-u)`, so ``expm1`` never overflows.  From
  ``s = (1-g^2) e^(l tau)`` and :math:`e^\ell = (1+g)/(1-g)`:
  :math:`1 - c = (1-g)^2\,(\mathrm{atanh}\,g/g)\,(1+\tau)\,E(\ell(1+\tau))`
  and :math:`1 + c = (1+g)^2\,(\mathrm{atanh}\,g/g)\,(1-\tau)\,E(-\ell(1-\tau))`,
  products of non-negative factors, so ``c`` is formed from whichever is
  below 1 without cancellation, and ``u = 0, 1`` give ``c = -1, +1``
  exactly.  At ``g = 0`` this is ``c = 2u - 1`` bit for bit.

Each "relative" function (``atanh(g)/g``, ``F~``, ``E``, ``Lambda``) is
evaluated by its Taylor series near its removable
singularity and by the closed form elsewhere, with the "double where" trick:
the argument of the unused branch is replaced by a safe value, so neither
value nor gradient ever sees 0/0 (a ``jnp.where`` alone would still
propagate NaN gradients from the unused branch).  The series switch points
are the module constants below; each is chosen so that the truncated series
is exact to float64 rounding there, while the closed form above it loses at
most a few tens of ulps (to cancellation in its derivative, mostly).
"""

from __future__ import annotations

import abc
import math
from fractions import Fraction

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

__all__ = [
    "AbstractPhase",
    "GeneralizedHG",
    "HenyeyGreenstein",
    "Isotropic",
    "ghg_g_for_mean_cosine",
    "ghg_mean_cosine",
]


# ---------------------------------------------------------------------------
# Numerical guards
# ---------------------------------------------------------------------------

# atanh(g)/g: Taylor series (sum of g^(2k)/(2k+1), 15 terms) below this |g|.
# Truncation there is 0.25^30/31 < 1e-19.  The quotient form is accurate to an
# ulp or two in value, but its derivative cancels like eps/g^2 (~25 ulps at the
# switch, unbounded as g -> 0).
_ATANHC_SERIES_MAX = 0.25
_ATANHC_COEFFS = tuple(1.0 / (2 * k + 1) for k in range(15))

# F~(x) = log(sinh x / x) / x^2: Taylor series below this |x|.  The closed form
# |x| + log((1 - e^(-2|x|)) / (2|x|)) cancels ~|x| against ~|x| leaving x^2/6,
# a relative error ~6 eps/|x| (6 ulps at the switch); the series (radius pi,
# 18 terms) is truncated there at pi^-36/19 < 1e-19.
_LOG_SINHC_SERIES_MAX = 1.0


def _bernoulli(n_max: int) -> list[Fraction]:
    """B_0..B_n_max (B_1 = -1/2), exact; used once at import for coefficients."""
    b = [Fraction(1)]
    for m in range(1, n_max + 1):
        b.append(-sum(math.comb(m + 1, k) * b[k] for k in range(m)) / (m + 1))
    return b


# log(sinh x / x) = sum_{n>=1} 2^(2n) B_2n x^(2n) / (2n (2n)!);  F~ = that / x^2.
_B = _bernoulli(36)
_LOG_SINHC_COEFFS = tuple(
    float(Fraction(2) ** (2 * n) * _B[2 * n] / (2 * n * math.factorial(2 * n)))
    for n in range(1, 19)
)

# E(z) = expm1(z)/z: series sum z^n/(n+1)! (15 terms) below this |z|; truncation
# 0.5^15/16! < 1e-17.  Above it the quotient's derivative loses ~eps/|z|.
_EXPREL_SERIES_MAX = 0.5
_EXPREL_COEFFS = tuple(1.0 / math.factorial(n + 1) for n in range(15))

# Truncated-exponential quantile, h = log(1 + r)/z with r = q expm1(2z) in
# (-1, 0]: for |r| below this, h = 2 q E(2z) Lambda(r) with Lambda(r) =
# log(1 + r)/r by its series sum (-r)^n/(n+1) (16 terms, truncation
# 0.1^16/17 < 1e-17); this covers z -> 0 (gamma -> 1 or g -> 0), where the
# quotient by z is 0/0.  Above it |2z| > 0.1 and the quotient is safe.
_QUANTILE_SERIES_MAX_R = 0.1
_LOG1P_REL_COEFFS = tuple((-1.0) ** n / (n + 1) for n in range(16))
# For r below -this, log(1 + r) is log(p + q e^(2z)) from its two positive
# parts: 1 + r formed as a sum cancels when r -> -1 (u near the end of (0, 1)
# away from the peak, with |alpha l| large); log1p is used in between.
_QUANTILE_FAR_R = 0.5

# Bisection bracket of ghg_g_for_mean_cosine is |g| <= 1 - this * eps, so that
# 1 - g and log(1 - g) stay finite and non-zero in the working dtype.
_G_MAX_EPS = 4


# ---------------------------------------------------------------------------
# Stable elementary pieces
# ---------------------------------------------------------------------------


def _const(value: float, like: Array) -> Array:
    return jnp.asarray(value, like.dtype)


def _horner(coeffs: tuple[float, ...], x: Array) -> Array:
    """sum_k coeffs[k] x**k."""
    acc = _const(coeffs[-1], x)
    for coeff in reversed(coeffs[:-1]):
        acc = acc * x + _const(coeff, x)
    return acc


def _float_dtype(*xs: ArrayLike) -> jnp.dtype:
    dtype = jnp.result_type(*xs)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)  # default float (float64 under x64)
    return dtype


@jax.custom_jvp
def _log1p(x: Array) -> Array:
    """log(1 + x) to a few ulps: x log(w) / (w - 1) with w = 1 + x rounded.

    Used instead of jnp.log1p, which on XLA's CPU backend errs by ~100 ulps in
    float64 for x in (-0.5, -0.1) (log1p(-g) and log1p(r) hit that range).
    """
    w = 1 + x
    exact = w == 1
    den = jnp.where(exact, jnp.ones_like(x), w - 1)
    return jnp.where(exact, x, jnp.log(w) * (x / den))


@_log1p.defjvp
def _log1p_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return _log1p(x), dx / (1 + x)


def _atanhc(g: Array) -> Array:
    """atanh(g)/g, smooth through g = 0."""
    small = jnp.abs(g) < _ATANHC_SERIES_MAX
    g_big = jnp.where(small, _const(0.5, g), g)
    direct = 0.5 * (_log1p(g_big) - _log1p(-g_big)) / g_big
    g_small = jnp.where(small, g, jnp.zeros_like(g))
    return jnp.where(small, _horner(_ATANHC_COEFFS, g_small * g_small), direct)


def _exprel(z: Array) -> Array:
    """E(z) = expm1(z)/z, smooth through z = 0."""
    small = jnp.abs(z) < _EXPREL_SERIES_MAX
    z_big = jnp.where(small, jnp.ones_like(z), z)
    z_small = jnp.where(small, z, jnp.zeros_like(z))
    return jnp.where(small, _horner(_EXPREL_COEFFS, z_small), jnp.expm1(z_big) / z_big)


def _log_sinhc_over_sq(x: Array) -> Array:
    """F~(x) = log(sinh(x)/x) / x**2, even, smooth, 1/6 at 0; no overflow."""
    small = jnp.abs(x) < _LOG_SINHC_SERIES_MAX
    xa = jnp.where(small, jnp.ones_like(x), jnp.abs(x))
    # sinh(x)/x = e^|x| (1 - e^(-2|x|)) / (2|x|) = e^|x| E(-2|x|)
    direct = (xa + jnp.log(_exprel(-2 * xa))) / (xa * xa)
    x_small = jnp.where(small, x, jnp.zeros_like(x))
    return jnp.where(small, _horner(_LOG_SINHC_COEFFS, x_small * x_small), direct)


def _log1p_rel_series(r: Array) -> Array:
    """Lambda(r) = log(1 + r)/r by its Taylor series (|r| < 0.1 only)."""
    return _horner(_LOG1P_REL_COEFFS, r)


def _trunc_exp_quantile(x: Array, u: Array) -> tuple[Array, Array]:
    """Quantile of tau in [-1, 1] with density ~ exp(-x tau), u = P(T >= tau).

    tau = 1 - h with h = log(1 + u expm1(2x)) / x for x <= 0; for x > 0 the
    mirror identity tau(x, u) = -tau(-x, 1 - u) gives tau = h - 1 with h of
    (-x, 1 - u).  So only z = -|x| <= 0 is used (expm1(2z) in (-1, 0], no
    overflow): h = log(1 + r)/z in [0, 2] with r = q expm1(2z) and q = u or
    1 - u, p = 1 - q.  For |r| < 0.1 (which covers x -> 0) h is written
    2 q E(2z) Lambda(r), with no division by z.  Returns (1 + tau, 1 - tau);
    h is the one that is small at its own end, so neither cancels.
    """
    nonpos = x <= 0
    z = jnp.where(nonpos, x, -x)  # -|x|, with derivative +-1 also at x = 0
    one = jnp.ones_like(u)
    q = jnp.where(nonpos, u, one - u)
    p = jnp.where(nonpos, one - u, u)
    two_z = 2 * z
    r = q * jnp.expm1(two_z)  # in (-1, 0]

    small = jnp.abs(r) < _QUANTILE_SERIES_MAX_R
    h_small = 2 * q * _exprel(two_z) * _log1p_rel_series(jnp.where(small, r, jnp.zeros_like(r)))
    # |r| >= 0.1 implies |2z| > 0.1: dividing by z is safe there.
    z_big = jnp.where(small, -one, z)
    far = r < -_QUANTILE_FAR_R
    log1p_near = _log1p(jnp.where(far | small, -_const(0.5, r), r))
    # 1 + r = p + q e^(2z) from positive parts; there q > 1/2, and p = 0
    # (u at an end) gives log p = -inf, i.e. exactly h = 2.
    p_pos = far & (p > 0)
    log_p = jnp.where(p_pos, jnp.log(jnp.where(p_pos, p, one)), jnp.full_like(r, -jnp.inf))
    log_q = jnp.log(jnp.where(far, q, one))
    log1p_far = jnp.logaddexp(log_p, log_q + two_z)
    h_big = jnp.where(far, log1p_far, log1p_near) / z_big
    h = jnp.where(small, h_small, h_big)
    h = jnp.where(p == 0, 2 * one, h)  # u at the far end: tau = -sigma exactly
    h = jnp.clip(h, 0 * one, 2 * one)
    # tau = sigma (1 - h): sigma = +1 (x <= 0) gives 1 - tau = h.
    one_plus_tau = jnp.where(nonpos, 2 - h, h)
    one_minus_tau = jnp.where(nonpos, h, 2 - h)
    return one_plus_tau, one_minus_tau


def _s_stable(c: Array, g: Array) -> Array:
    """s = 1 + g^2 - 2 g c as a sum of non-negative terms."""
    one = jnp.ones_like(c)
    s_pos = (one - g) ** 2 + 2 * g * (one - c)
    s_neg = (one + g) ** 2 - 2 * g * (one + c)
    return jnp.where(g >= 0, s_pos, s_neg)


# ---------------------------------------------------------------------------
# Generalized Henyey-Greenstein kernels (functions of arrays)
# ---------------------------------------------------------------------------


def _ghg_log_pdf(c: Array, g: Array, gamma: Array) -> Array:
    alpha = gamma - 1
    atanhc = _atanhc(g)
    x = alpha * 2 * g * atanhc  # alpha * l
    log_norm = (
        alpha * (_log1p(g) + _log1p(-g))
        - _const(math.log(2.0), g)
        - jnp.log(atanhc)
        - x * x * _log_sinhc_over_sq(x)
    )
    return log_norm - gamma * jnp.log(_s_stable(c, g))


def _ghg_sample(u: Array, g: Array, gamma: Array) -> Array:
    alpha = gamma - 1
    atanhc = _atanhc(g)
    ell = 2 * g * atanhc
    one_plus_tau, one_minus_tau = _trunc_exp_quantile(alpha * ell, u)
    one = jnp.ones_like(u)
    # 1 -+ c = (1 -+ g)^2 (atanh g / g) (1 +- tau) E(+-l (1 +- tau)): products of
    # non-negative factors, so each is exact to a few ulps near its own end.
    one_minus_c = (one - g) ** 2 * atanhc * one_plus_tau * _exprel(ell * one_plus_tau)
    one_plus_c = (one + g) ** 2 * atanhc * one_minus_tau * _exprel(-ell * one_minus_tau)
    c = jnp.where(one_minus_c < one, one - one_minus_c, one_plus_c - one)
    return jnp.clip(c, -one, one)


@jax.jit  # called on the host too: one program, not one per operation
def ghg_mean_cosine(g: ArrayLike, gamma: ArrayLike) -> Array:
    """Mean cosine of the generalized Henyey-Greenstein phase function.

    Uses <c> = g [1 - 2 (1-g^2) (atanh g / g)^2 E(D) Q] (module docstring), which
    is finite and accurate through g = 0, gamma = 1 and gamma = 2.  Near g = 0
    it is 2 g gamma / 3 + O(g^3); gamma = 3/2 gives g exactly.
    """
    dtype = _float_dtype(g, gamma)
    g = jnp.asarray(g, dtype)
    gamma = jnp.asarray(gamma, dtype)
    a = gamma - 1  # alpha
    b = 2 - gamma  # 1 - alpha, formed from gamma directly
    atanhc = _atanhc(g)
    ell = 2 * g * atanhc
    q = b * b * _log_sinhc_over_sq(b * ell) - a * a * _log_sinhc_over_sq(a * ell)
    d = q * ell * ell  # log(<s> / (1 - g^2))
    one = jnp.ones_like(g)
    return g * (one - 2 * (one - g) * (one + g) * atanhc * atanhc * _exprel(d) * q)


def ghg_g_for_mean_cosine(mean_cosine: ArrayLike, gamma: ArrayLike) -> Array:
    """Asymmetry g of the generalized HG function with the given mean cosine.

    Solves ``ghg_mean_cosine(g, gamma) == mean_cosine`` elementwise
    (arguments broadcast) by bisection on ``|g| <= 1 - 4 eps`` (the mean
    cosine increases with g), with as many steps as the dtype has mantissa
    bits, followed by one Newton step from the (gradient-stopped) bisection
    point.  The Newton step polishes the root and carries the
    implicit-function derivatives ``dg/dm = 1/mu_g`` and
    ``dg/dgamma = -mu_gamma/mu_g``, so the result is differentiable.

    Not every mean cosine is reachable: for gamma < 1 the supremum is
    gamma / (2 - gamma) (the g -> 1 limit), and in finite precision the
    reachable range is that of g in the bracket.  Targets outside the
    reachable range give NaN.  Jittable; the iteration count is static.
    """
    dtype = _float_dtype(mean_cosine, gamma)
    m, gamma = jnp.broadcast_arrays(jnp.asarray(mean_cosine, dtype), jnp.asarray(gamma, dtype))
    m_s, gamma_s = jax.lax.stop_gradient(m), jax.lax.stop_gradient(gamma)

    finfo = jnp.finfo(dtype)
    g_max = jnp.full(m.shape, 1 - _G_MAX_EPS * finfo.eps, dtype)
    lo, hi = -g_max, g_max

    def bisect(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        above = ghg_mean_cosine(mid, gamma_s) > m_s
        return jnp.where(above, lo, mid), jnp.where(above, mid, hi)

    lo, hi = jax.lax.fori_loop(0, finfo.nmant + 3, bisect, (lo, hi))
    g0 = jax.lax.stop_gradient(0.5 * (lo + hi))

    mu, dmu_dg = jax.jvp(lambda g: ghg_mean_cosine(g, gamma), (g0,), (jnp.ones_like(g0),))
    dmu_dg = jnp.maximum(dmu_dg, _const(finfo.tiny, g0))  # mu is increasing in g
    g1 = jnp.clip(g0 - (mu - m) / dmu_dg, -g_max, g_max)

    reachable = (m_s > ghg_mean_cosine(-g_max, gamma_s)) & (m_s < ghg_mean_cosine(g_max, gamma_s))
    return jnp.where(reachable, g1, jnp.full_like(g1, jnp.nan))


# ---------------------------------------------------------------------------
# Modules
# ---------------------------------------------------------------------------


class AbstractPhase(eqx.Module):
    """Phase function of the scattering-angle cosine (see module docstring)."""

    @abc.abstractmethod
    def pdf(self, c: ArrayLike) -> Array:
        """Density per unit cosine, integrating to 1 over [-1, 1]."""

    @abc.abstractmethod
    def sample(self, u: ArrayLike) -> Array:
        """Increasing inverse CDF: u in (0, 1) -> c in [-1, 1], shape and dtype of u."""

    @abc.abstractmethod
    def mean_cosine(self) -> Array:
        """<c> = int c p(c) dc."""

    def log_pdf(self, c: ArrayLike) -> Array:
        """log pdf(c); subclasses override it where pdf alone under/overflows."""
        return jnp.log(self.pdf(c))


class Isotropic(AbstractPhase):
    """p(c) = 1/2."""

    def pdf(self, c: ArrayLike) -> Array:
        c = jnp.asarray(c, _float_dtype(c))
        return jnp.full_like(c, 0.5)

    def sample(self, u: ArrayLike) -> Array:
        u = jnp.asarray(u, _float_dtype(u))
        one = jnp.ones_like(u)
        return jnp.clip(2 * u - one, -one, one)

    def mean_cosine(self) -> Array:
        return jnp.zeros((), jnp.result_type(float))


class HenyeyGreenstein(AbstractPhase):
    """p(c) = (1 - g^2) / [2 (1 + g^2 - 2 g c)^(3/2)], mean cosine g.

    Evaluated with its own closed forms (not through :class:`GeneralizedHG`).
    Inverse CDF: with d = (1-g)(1-u) + (1+g)u and r = (1-g^2)/d = sqrt(s),
    1 - c = (1-g)(1-u)(1-g+r)/d and 1 + c = (1+g)u(1+g+r)/d: products of
    positive factors, no division by g, each exact near its own end.
    """

    g: Array = eqx.field(converter=jnp.asarray)

    def pdf(self, c: ArrayLike) -> Array:
        g = jnp.asarray(self.g, _float_dtype(self.g))
        one = jnp.ones_like(g)
        c = jnp.clip(jnp.asarray(c, g.dtype), -one, one)
        s = _s_stable(c, g)
        return 0.5 * (one - g) * (one + g) / (s * jnp.sqrt(s))

    def sample(self, u: ArrayLike) -> Array:
        u = jnp.asarray(u, _float_dtype(u))
        g = jnp.asarray(self.g, u.dtype)
        one = jnp.ones_like(u)
        gm, gp = one - g, one + g
        d = gm * (one - u) + gp * u
        r = gm * gp / d
        one_minus_c = gm * (one - u) * (gm + r) / d
        one_plus_c = gp * u * (gp + r) / d
        c = jnp.where(one_minus_c < one, one - one_minus_c, one_plus_c - one)
        return jnp.clip(c, -one, one)

    def mean_cosine(self) -> Array:
        return jnp.asarray(self.g, _float_dtype(self.g))


class GeneralizedHG(AbstractPhase):
    """Generalized Henyey-Greenstein p(c) = K (1 + g^2 - 2 g c)^(-gamma).

    ``g`` in (-1, 1), ``gamma`` > 0 (the Gegenbauer exponent Gamma);
    ``gamma = 3/2`` is Henyey-Greenstein, ``gamma -> 0`` isotropic.  ``g`` and
    ``gamma`` should share a dtype (or be Python scalars) under strict
    promotion.
    """

    g: Array = eqx.field(converter=jnp.asarray)
    gamma: Array = eqx.field(converter=jnp.asarray)

    def _params(self, dtype=None) -> tuple[Array, Array]:
        dtype = _float_dtype(self.g, self.gamma) if dtype is None else dtype
        return jnp.asarray(self.g, dtype), jnp.asarray(self.gamma, dtype)

    def log_pdf(self, c: ArrayLike) -> Array:
        """log pdf(c), finite where pdf itself underflows (e.g. float32,
        gamma = 10, g = 0.999 away from the peak)."""
        g, gamma = self._params()
        one = jnp.ones((), g.dtype)
        c = jnp.clip(jnp.asarray(c, g.dtype), -one, one)
        return _ghg_log_pdf(c, g, gamma)

    def pdf(self, c: ArrayLike) -> Array:
        return jnp.exp(self.log_pdf(c))

    def sample(self, u: ArrayLike) -> Array:
        u = jnp.asarray(u, _float_dtype(u))
        g, gamma = self._params(u.dtype)
        return _ghg_sample(u, g, gamma)

    def mean_cosine(self) -> Array:
        g, gamma = self._params()
        return ghg_mean_cosine(g, gamma)
