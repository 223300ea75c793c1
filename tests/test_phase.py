"""Tests of vsjax._phase: phase functions of the scattering-angle cosine.

References are computed independently of the code under test: the
normalisation and moments by composite Gauss-Legendre quadrature (float64
numpy) of the *unnormalised* kernel (1 + g^2 - 2 g c)^(-gamma), on panels
graded geometrically towards the forward (or backward) peak, so that
g = 0.999 with gamma = 10 (peak width ~1e-6 in c) is integrated to rounding.
Tolerances are stated in units of the working precision eps (or, for the
chi-square test, from the chi-square distribution with a Bonferroni
correction), with the reason next to each.
"""

import functools
import math
import pathlib
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

_ROOT = str(pathlib.Path(__file__).resolve().parents[1])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from vsjax._phase import (  # noqa: E402
    GeneralizedHG,
    HenyeyGreenstein,
    Isotropic,
    ghg_g_for_mean_cosine,
    ghg_mean_cosine,
)

F64, F32 = jnp.float64, jnp.float32
EPS64 = float(np.finfo(np.float64).eps)
EPS32 = float(np.finfo(np.float32).eps)

# The ranges the module must cover: g -> 0 (exactly 0 and 1e-6), |g| up to
# 0.999 of both signs; gamma from 0.05 through 1 and 2 (the removable
# singularities of the textbook formulas), 3/2 (HG) and up to 10.
G_EXTREME = (0.0, 1e-6, -1e-6, 0.3, -0.7, 0.999, -0.999)
GAMMA_EXTREME = (0.05, 1.0, 1.5, 2.0, 10.0)
# Finer grid for the deterministic (quadrature) checks, near-singular too.
G_GRID = (0.0, 1e-6, -1e-4, 0.01, 0.049, 0.05, 0.3, -0.5, 0.9, 0.99, 0.999, -0.999)
GAMMA_GRID = (0.05, 0.3, 0.5, 1.0 - 1e-7, 1.0, 1.0 + 1e-7, 1.5, 2.0 - 1e-7, 2.0, 2.0 + 1e-7, 3.0, 10.0)

# ---------------------------------------------------------------------------
# Independent numpy quadrature of the unnormalised kernel
# ---------------------------------------------------------------------------

_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)


def _v_edges(g, n=64):
    """Panel edges in v = 1 - e c (distance from the peak end e = sign g).

    Uniform in v, merged with (for |g| >= 0.01) edges uniform in log s,
    where the kernel s^-gamma varies by a bounded factor per panel; 16-point
    Gauss-Legendre is then exact to rounding on every panel.  Always 2n + 1
    panels (repeated edges give empty panels), so jitted code sees one shape.
    """
    uniform = np.linspace(0.0, 2.0, n + 1)
    a = abs(g)
    if a >= 0.01:
        s0, s1 = (1 - a) ** 2, (1 + a) ** 2
        graded = np.clip((np.geomspace(s0, s1, n + 1) - s0) / (2 * a), 0.0, 2.0)
    else:
        graded = uniform
    return np.sort(np.concatenate([uniform, graded]))


def _panel_nodes(edges):
    mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * (edges[1:] - edges[:-1])
    return mid[:, None] + half[:, None] * _GL_X, half[:, None] * _GL_W


def _kernel_v(v, g, gamma):
    """(1 + g^2 - 2 g c)^-gamma at c = e (1 - v), via the exact identity
    1 + g^2 - 2 g c = (1 - |g|)^2 + 2 |g| v (no cancellation at the peak)."""
    a = abs(g)
    return ((1 - a) ** 2 + 2 * a * v) ** (-gamma)


def _peak_sign(g):
    return -1.0 if g < 0 else 1.0


def _ref_mean_cosine(g, gamma):
    """<c> by quadrature; the c-space form for small |g| avoids 1 - <v>."""
    if g == 0:
        return 0.0
    if abs(g) < 0.05:
        c, w = _panel_nodes(np.linspace(-1.0, 1.0, 33))
        dk = np.expm1(-gamma * np.log1p(g * g - 2 * g * c))  # kernel - 1
        return float(np.sum(w * c * dk) / np.sum(w * (1 + dk)))
    v, w = _panel_nodes(_v_edges(g))
    k = _kernel_v(v, g, gamma)
    return _peak_sign(g) * (1 - float(np.sum(w * v * k) / np.sum(w * k)))


def _ref_bins(g, gamma, n_bins=40):
    """Bin edges in v and their probabilities from the kernel alone.

    Fine panels are merged until each bin holds >= 1/n_bins of the mass
    (the far tail of peaked cases goes into one wide bin)."""
    edges = _v_edges(g, n=256)
    v, w = _panel_nodes(edges)
    mass = np.sum(w * _kernel_v(v, g, gamma), axis=1)
    mass = mass / mass.sum()
    out_edges, out_p, acc = [edges[0]], [], 0.0
    for right, m in zip(edges[1:], mass):
        acc += m
        if acc >= 1.0 / n_bins:
            out_edges.append(right)
            out_p.append(acc)
            acc = 0.0
    if acc > 0:  # remainder joins the last bin
        out_edges[-1] = edges[-1]
        out_p[-1] += acc
    return np.asarray(out_edges), np.asarray(out_p)


def _log_sinhc(x):
    x = abs(x)
    return 0.0 if x == 0 else x + math.log(-math.expm1(-2 * x) / (2 * x))


def _log_pdf_magnitude(g, gamma, c):
    """Sum of |terms| of log p = alpha log(1-g^2) - log 2 - log(atanh g / g)
    - log(sinh(alpha l)/(alpha l)) - gamma log s: the rounding error of log p
    (hence the relative error of p) is a few ulps of this."""
    a = abs(g)
    alpha = gamma - 1
    ell = math.log1p(a) - math.log1p(-a)
    atanhc = 1.0 if a == 0 else ell / (2 * a)
    s = (1 - a) ** 2 + 2 * a * (1 - _peak_sign(g) * np.asarray(c, np.float64))
    return (
        abs(alpha * math.log1p(-a * a))
        + math.log(2)
        + math.log(atanhc)
        + _log_sinhc(alpha * ell)
        + gamma * np.abs(np.log(s))
    )


def _sample_amplification(g):
    """Bound on |dc/dtau| for the GHG sampler, c = g - (1-g^2)(atanh g/g)
    expm1(l tau)/l, plus 1: (1 + |g|)^2 atanh|g|/|g| + 1 (2 at g = 0)."""
    a = abs(g)
    atanhc = 1.0 if a == 0 else math.atanh(a) / a
    return 1 + (1 + a) ** 2 * atanhc


# ---------------------------------------------------------------------------
# Jitted helpers: one compile per dtype (and shape), shared by the tests
# ---------------------------------------------------------------------------


def _ghg_all(g, gamma, c, u):
    ph = GeneralizedHG(g, gamma)
    return ph.log_pdf(c), ph.pdf(c), ph.sample(u), ph.mean_cosine()


_ghg_all_single = jax.jit(_ghg_all)
_ghg_all_batched = jax.jit(jax.vmap(_ghg_all, in_axes=(0, 0, None, None)))
_ghg_pdf_rows = jax.jit(jax.vmap(lambda g, gamma, c: GeneralizedHG(g, gamma).pdf(c)))
_hg_pdf_rows = jax.jit(jax.vmap(lambda g, c: HenyeyGreenstein(g).pdf(c)))
_ghg_mean = jax.jit(ghg_mean_cosine)


@jax.jit
@functools.partial(jax.vmap, in_axes=(0, None, None))
def _hg_and_ghg15(g, u, c):
    hg, ghg = HenyeyGreenstein(g), GeneralizedHG(g, jnp.asarray(1.5, g.dtype))
    return hg.sample(u), ghg.sample(u), hg.pdf(c), ghg.pdf(c)


N_SAMPLES = 200_000


@jax.jit
def _ghg_sample_random(g, gamma, key):
    u = jax.random.uniform(key, (N_SAMPLES,), F64)
    return GeneralizedHG(g, gamma).sample(u)


@jax.jit
def _hg_sample_random(g, key):
    u = jax.random.uniform(key, (N_SAMPLES,), F64)
    return HenyeyGreenstein(g).sample(u)


def _grid(gs, gammas):
    gg, GG = np.meshgrid(np.asarray(gs, np.float64), np.asarray(gammas, np.float64), indexing="ij")
    return gg.ravel(), GG.ravel()


def _nodes_for(gs):
    """Quadrature nodes c (rows, one per g) and weights on the v-panels."""
    cs, ws, vs = [], [], []
    for g in gs:
        v, w = _panel_nodes(_v_edges(g))
        vs.append(v.ravel())
        ws.append(w.ravel())
        cs.append(_peak_sign(g) * (1 - v.ravel()))
    return np.asarray(cs), np.asarray(ws), np.asarray(vs)


# ---------------------------------------------------------------------------
# Normalisation and moments
# ---------------------------------------------------------------------------


def test_pdf_integrates_to_one():
    """Probability conservation: int_{-1}^{1} p(c) dc = 1 over the whole
    (g, gamma) range, including g = 0, gamma = 1, 2 and the g = 0.999,
    gamma = 10 forward spike (GHG and the separate HG code)."""
    gs, gammas = _grid(G_GRID, GAMMA_GRID)
    c, w, _ = _nodes_for(gs)
    p = np.asarray(_ghg_pdf_rows(jnp.asarray(gs), jnp.asarray(gammas), jnp.asarray(c)))
    totals = np.sum(w * p, axis=1)
    p_hg = np.asarray(_hg_pdf_rows(jnp.asarray(gs), jnp.asarray(c)))
    totals_hg = np.sum(w * p_hg, axis=1)
    for i, (g, gamma) in enumerate(zip(gs, gammas)):
        # Rounding: a few ulps of log p's terms (relative error of p), plus
        # rounding of the nodes c near the peak, where |d log p/dc| =
        # 2 gamma |g| / s <= 2 gamma |g| / (1 - |g|)^2.
        peak = 2 * abs(g) / (1 - abs(g)) ** 2
        tol = 16 * EPS64 * (float(np.max(_log_pdf_magnitude(g, gamma, c[i]))) + gamma * peak)
        assert abs(totals[i] - 1) <= tol, (g, gamma, totals[i], tol)
        tol_hg = 16 * EPS64 * (float(np.max(_log_pdf_magnitude(g, 1.5, c[i]))) + 1.5 * peak)
        assert abs(totals_hg[i] - 1) <= tol_hg, (g, totals_hg[i])


@pytest.mark.parametrize("dtype", [F64, F32])
def test_mean_cosine_matches_quadrature(dtype):
    """Asymmetry parameter: <c> from the closed form equals int c p(c) dc by
    quadrature, for all (g, gamma) incl. g = 0, 1e-6, gamma = 1, 2 (exact and
    +-1e-7) and |g| = 0.999 -- to the module's accuracy target (relative 1e-5
    in float64, 1e-3 in float32) and to its error bound."""
    eps = float(jnp.finfo(dtype).eps)
    target = {F64: 1e-5, F32: 1e-3}[dtype]
    gs, gammas = _grid(G_GRID, GAMMA_GRID)
    gs = gs.astype(dtype).astype(np.float64)  # the values actually used
    gammas = gammas.astype(dtype).astype(np.float64)
    mu = np.asarray(_ghg_mean(jnp.asarray(gs, dtype), jnp.asarray(gammas, dtype)), np.float64)
    for g, gamma, m in zip(gs, gammas, mu):
        ref = _ref_mean_cosine(g, gamma)
        # The code forms g [1 - X] with X = O(1) to a few ulps: absolute error a
        # few ulps of |g| (32 allowed); the reference 1 - <v> has a few float64
        # ulps of 1 (of |ref| in its c-space branch, |g| < 0.05).
        ref_scale = abs(ref) if abs(g) < 0.05 else 1.0
        tol = 32 * eps * abs(g) + 32 * EPS64 * ref_scale
        assert abs(m - ref) <= tol, (g, gamma, m, ref)
        if g != 0:
            assert abs(m / ref - 1) <= target, (g, gamma, m, ref)
        else:
            assert m == 0.0


def test_hg_mean_cosine_is_g():
    """For Henyey-Greenstein the mean cosine is g: exactly for the HG class
    and for GeneralizedHG at gamma = 3/2 (Q = 0 in the stable form), and by
    quadrature of the HG pdf."""
    gs = np.asarray(G_GRID)
    assert np.all(np.asarray(HenyeyGreenstein(jnp.asarray(gs)).mean_cosine()) == gs)
    assert np.all(np.asarray(_ghg_mean(jnp.asarray(gs), jnp.full(gs.shape, 1.5))) == gs)
    c, w, v = _nodes_for(gs)
    p = np.asarray(_hg_pdf_rows(jnp.asarray(gs), jnp.asarray(c)))
    for i, g in enumerate(gs):
        # <c> = e (1 - <v>) by quadrature: a few ulps of 1, plus the pdf's
        # relative error (see test_pdf_integrates_to_one) times |<c>| <= 1.
        m = _peak_sign(g) * (1 - np.sum(w[i] * v[i] * p[i]) / np.sum(w[i] * p[i]))
        tol = 16 * EPS64 * (4 + float(np.max(_log_pdf_magnitude(g, 1.5, c[i]))) + 3 * abs(g) / (1 - abs(g)) ** 2)
        assert abs(m - g) <= tol, (g, m)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_mean_cosine_small_g_series(dtype):
    """Weak-anisotropy limit: <c> = 2 g gamma / 3 + c3 g^3 + c5 g^5 + ..., with
    c3 = -d [(d - 1)/9 - 2 (a^2 + b^2)/45], d = 3 - 2 gamma, a = gamma - 1,
    b = 2 - gamma (expansion of the closed form; c3 = 0 for HG, -4/15 at
    gamma = 2).  For small g the g^5 remainder is below rounding, so the
    two-term series must hold to rounding; a wrong leading coefficient
    or a wrong c3 (c3 g^2 ~ 1e-8 at g = 1e-4 in float64) fails.  (gamma = 1/2
    gives exactly g/3: the kernel is then the Legendre generating function.)"""
    eps = float(jnp.finfo(dtype).eps)
    gs = (1e-6, -1e-5, 1e-4) if dtype == F64 else (1e-6, -1e-4, 1e-3)
    g_, gamma_ = _grid(gs, GAMMA_GRID)
    g_, gamma_ = g_.astype(dtype).astype(np.float64), gamma_.astype(dtype).astype(np.float64)
    m = np.asarray(_ghg_mean(jnp.asarray(g_, dtype), jnp.asarray(gamma_, dtype)), np.float64)
    d, a, b = 3 - 2 * gamma_, gamma_ - 1, 2 - gamma_
    c3 = -d * ((d - 1) / 9 - 2 * (a * a + b * b) / 45)
    series = 2 * g_ * gamma_ / 3 + c3 * g_**3
    # same error bound as above: a few ulps of |g|; remainder c5 g^5 with
    # |c5| < (1 + gamma)^4 / 3 on this grid (checked with 80-digit
    # arithmetic: c5 = 0.023 at gamma = 1, 4354 at gamma = 10).
    tol = 32 * eps * np.abs(g_) + (1 + gamma_) ** 4 * np.abs(g_) ** 5
    assert np.all(np.abs(m - series) <= tol), np.max(np.abs(m - series) / tol)


# ---------------------------------------------------------------------------
# Sampling
# ---------------------------------------------------------------------------

CHI2_FAMILY_ALPHA = 1e-3  # chance of a false failure of the whole grid


def _chi2(c_samples, g, gamma):
    edges_v, probs = _ref_bins(g, gamma)
    v = 1 - _peak_sign(g) * np.asarray(c_samples, np.float64)
    observed, _ = np.histogram(v, bins=edges_v)
    expected = probs * len(v)
    return float(np.sum((observed - expected) ** 2 / expected)), len(probs) - 1


def _sampling_cases():
    ghg = [("ghg", g, gamma) for g in G_EXTREME for gamma in GAMMA_EXTREME]
    hg = [("hg", g, 1.5) for g in (0.0, 0.3, -0.7, 0.999)]
    return ghg + hg


def test_sampling_chi_square():
    """The sampler draws from the pdf: chi-square goodness of fit of 2e5
    samples per (g, gamma) against bin probabilities from quadrature of the
    kernel (independent of the sampler and of the normalisation), over the
    grid of extremes.  Per-case level alpha/N (Bonferroni), so the grid
    fails by chance with probability <= 1e-3."""
    cases = _sampling_cases()
    alpha_case = CHI2_FAMILY_ALPHA / len(cases)
    key = jax.random.key(20240611)
    failures = []
    for i, (kind, g, gamma) in enumerate(cases):
        k = jax.random.fold_in(key, i)
        if kind == "ghg":
            c = _ghg_sample_random(jnp.asarray(g), jnp.asarray(gamma), k)
        else:
            c = _hg_sample_random(jnp.asarray(g), k)
        c = np.asarray(c)
        assert c.min() >= -1 and c.max() <= 1
        stat, dof = _chi2(c, g, gamma)
        if stat > stats.chi2.isf(alpha_case, dof):
            failures.append((kind, g, gamma, stat, dof))
    assert not failures, failures


def test_chi_square_has_power():
    """The chi-square check above can fail: samples drawn with gamma off by
    5 %, or mirrored (g of the wrong sign, c -> -c), are rejected at the
    same per-case level.  (An orientation error u -> 1 - u leaves the
    distribution unchanged; test_sample_orientation_and_range catches it.)"""
    alpha_case = CHI2_FAMILY_ALPHA / len(_sampling_cases())
    key = jax.random.key(7)
    g, gamma = 0.3, 1.5
    for g_wrong, gamma_wrong in [(g, gamma * 1.05), (-g, gamma)]:
        c = np.asarray(_ghg_sample_random(jnp.asarray(g_wrong), jnp.asarray(gamma_wrong), key))
        stat, dof = _chi2(c, g, gamma)
        assert stat > stats.chi2.isf(alpha_case, dof), (g_wrong, gamma_wrong, stat)


def test_sample_orientation_and_range():
    """Inverse CDF orientation: c increases with u, u = 0 -> c = -1 and
    u = 1 -> c = +1 exactly, and c stays in [-1, 1], for every family."""
    u = jnp.linspace(0.0, 1.0, 4097)
    c0 = jnp.zeros(1)
    gs, gammas = _grid((0.0, 1e-6, 0.5, -0.999, 0.999), GAMMA_EXTREME + (0.3, 0.8, 1.2, 3.0))
    samples = [np.asarray(Isotropic().sample(u))]
    samples += list(np.asarray(_ghg_all_batched(jnp.asarray(gs), jnp.asarray(gammas), c0, u)[2]))
    samples += list(np.asarray(_hg_and_ghg15(jnp.asarray([0.0, 0.999, -0.5]), u, c0)[0]))
    for c in samples:
        assert np.all(np.diff(c) >= 0)
        assert c[0] == -1.0 and c[-1] == 1.0
        assert np.all(np.abs(c) <= 1)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_ghg_reduces_to_hg_and_isotropic(dtype):
    """Special cases: GeneralizedHG at gamma = 3/2 is Henyey-Greenstein (same
    c for the same u, same pdf; the two use different formulas), and at g = 0
    every family gives the isotropic c = 2u - 1 and p = 1/2."""
    eps = float(jnp.finfo(dtype).eps)
    u = jax.random.uniform(jax.random.key(3), (20_000,), dtype)
    u = jnp.concatenate([u, jnp.asarray([0.0, 1e-7, 0.5, 1 - 1e-7, 1.0], dtype)])
    c = jnp.linspace(-1, 1, 2001, dtype=dtype)
    gs = np.asarray([1e-6, -1e-6, 0.25, 0.3, -0.5, 0.9, 0.99, 0.999, -0.999], dtype)
    outs = _hg_and_ghg15(jnp.asarray(gs), u, c)
    assert all(x.dtype == dtype for x in outs)
    s_hg, s_ghg, p_hg, p_ghg = (np.asarray(x, np.float64) for x in outs)
    c64 = np.asarray(c, np.float64)
    for i, g in enumerate(gs.astype(np.float64)):
        # both samplers are a few ulps accurate; the GHG one amplifies an
        # error in tau by at most _sample_amplification(g)
        tol_c = 8 * eps * _sample_amplification(g)
        assert np.max(np.abs(s_hg[i] - s_ghg[i])) <= tol_c, g
        tol_p = 8 * eps * (1 + np.max(_log_pdf_magnitude(g, 1.5, c64)))
        assert np.max(np.abs(p_hg[i] / p_ghg[i] - 1)) <= tol_p, g
    iso = Isotropic().sample(u)
    assert iso.dtype == dtype
    iso_c = np.asarray(iso, np.float64)
    assert np.max(np.abs(iso_c - (2 * np.asarray(u, np.float64) - 1))) <= eps
    zero = jnp.zeros(len(GAMMA_EXTREME), dtype)
    _, p0, s0, _ = _ghg_all_batched(zero, jnp.asarray(GAMMA_EXTREME, dtype), c, u)
    s_hg0, _, p_hg0, _ = _hg_and_ghg15(zero[:1], u, c)
    assert s0.dtype == dtype and p0.dtype == dtype
    # exact in exact arithmetic for all of them: allow one ulp
    samples = np.concatenate([np.asarray(s0, np.float64), np.asarray(s_hg0, np.float64)])
    pdfs = np.concatenate([np.asarray(p0, np.float64), np.asarray(p_hg0, np.float64)])
    assert np.max(np.abs(samples - iso_c)) <= eps
    assert np.max(np.abs(pdfs - 0.5)) <= eps


# ---------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------


def _all_outputs(g, gamma, c, u):
    ghg, hg = GeneralizedHG(g, gamma), HenyeyGreenstein(g)
    return jnp.stack([ghg.pdf(c), ghg.log_pdf(c), ghg.sample(u), ghg.mean_cosine(), hg.pdf(c), hg.sample(u)])


# reverse mode (jacrev): the mode in which a NaN in the unused branch of a
# jnp.where leaks (0 * inf in the cotangent)
def _outputs_and_aux(*args):
    out = _all_outputs(*args)
    return out, out  # differentiate out, and return its value as aux


_all_jacobians = jax.jit(jax.vmap(jax.jacrev(_outputs_and_aux, argnums=(0, 1, 2, 3), has_aux=True)))


@pytest.mark.parametrize("dtype", [F64, F32])
def test_gradients_finite_at_extremes(dtype):
    """Differentiability for fitting: d/dg, d/dgamma, d/dc and d/du of pdf,
    log_pdf, sample and mean_cosine (GHG and HG) are finite at g = 0, +-1e-6,
    +-0.999, gamma = 0.05, 1, 1.5, 2, 10, c = +-1 and u = 0, 1 (no NaN leaks
    from the unused branch of a where)."""
    gs, gammas = _grid((0.0, 1e-6, -1e-6, 0.5, 0.999, -0.999), GAMMA_EXTREME)
    pairs = [(-1.0, 0.0), (0.0, 1e-7), (0.999, 0.5), (1.0, 1 - 1e-7), (1.0, 1.0), (-0.3, 0.02)]
    g = np.repeat(gs, len(pairs))
    gamma = np.repeat(gammas, len(pairs))
    c = np.tile([p[0] for p in pairs], len(gs))
    u = np.tile([p[1] for p in pairs], len(gs))
    args = [jnp.asarray(x, dtype) for x in (g, gamma, c, u)]
    jacobians, values = _all_jacobians(*args)
    # float32 log_pdf is finite even where pdf underflows (gamma = 10, g = 0.999)
    assert bool(jnp.all(jnp.isfinite(values)))
    for jac, name in zip(jacobians, ("g", "gamma", "c", "u")):
        bad = ~np.all(np.isfinite(np.asarray(jac)), axis=1)
        assert not bad.any(), (name, list(zip(g[bad], gamma[bad], c[bad], u[bad])))


_FD_C = jnp.asarray([-0.8, 0.1, 0.95])
_FD_U = jnp.asarray([0.02, 0.5, 0.97])


def _fd_outputs(g, gamma, u):
    ph = GeneralizedHG(g, gamma)
    return jnp.concatenate([ph.log_pdf(_FD_C), ph.sample(u), ph.mean_cosine()[None]])


_fd_values = jax.jit(_fd_outputs)
_fd_jacobian = jax.jit(jax.jacrev(_fd_outputs, argnums=(0, 1, 2)))


def _richardson(f, x0, direction):
    """Central differences at h and h/2 and their Richardson extrapolation;
    |d(h) - d(h/2)| bounds the truncation error of the extrapolated value."""
    h = 1e-4
    d1 = (f(x0 + h * direction) - f(x0 - h * direction)) / (2 * h)
    d2 = (f(x0 + h / 2 * direction) - f(x0 - h / 2 * direction)) / h
    return (4 * d2 - d1) / 3, np.abs(d2 - d1) + 64 * EPS64 * np.maximum(np.abs(f(x0)), 1.0) / h


@pytest.mark.parametrize(
    "g,gamma",
    [(1e-4, 1.0), (1e-4, 2.0), (0.3, 1.0), (-0.3, 2.0), (0.6, 0.5), (-0.9, 3.0), (0.99, 1.5)],
)
def test_gradients_match_finite_differences(g, gamma):
    """The derivatives used for fitting g and gamma are the true ones: AD
    gradients of log_pdf, sample and mean_cosine w.r.t. g, gamma (and of
    sample w.r.t. u) agree with finite differences (float64) at interior and
    near-singular points (g = 1e-4, gamma = 1, 2)."""
    x0 = np.asarray([g, gamma])
    u0 = np.asarray(_FD_U)

    def f(x):
        return np.asarray(_fd_values(jnp.asarray(x[0]), jnp.asarray(x[1]), jnp.asarray(x[2:])))

    xu = np.concatenate([x0, u0])
    d_g, d_gamma, d_u = (np.asarray(j) for j in _fd_jacobian(jnp.asarray(g), jnp.asarray(gamma), _FD_U))
    for k, ad in ((0, d_g), (1, d_gamma)):
        fd, tol = _richardson(f, xu, np.eye(len(xu))[k])
        assert np.all(np.abs(ad - fd) <= tol), (k, ad, fd, tol)
    for j in range(len(u0)):  # d sample(u_j) / d u_j, rows 3..5
        fd, tol = _richardson(f, xu, np.eye(len(xu))[2 + j])
        row = len(_FD_C) + j
        assert abs(d_u[row, j] - fd[row]) <= tol[row], (j, d_u[row, j], fd[row])


# ---------------------------------------------------------------------------
# Precision
# ---------------------------------------------------------------------------


def test_float32_agrees_with_float64():
    """Single precision is usable across the range: float32 log_pdf, pdf,
    samples and mean cosine agree with float64 at the same
    (float32-representable) inputs, within a small multiple of float32 eps
    times the condition of each quantity (log_pdf: magnitude of its terms;
    sample: the dc/dtau bound; mean: ulps of |g|)."""
    gs, gammas = _grid(G_EXTREME + (1e-4, 0.05), GAMMA_EXTREME + (0.5, 3.0))
    gs, gammas = gs.astype(np.float32), gammas.astype(np.float32)
    c = np.concatenate([np.linspace(-1, 1, 201), 1 - np.logspace(-7, -1, 13), np.logspace(-7, -1, 13) - 1])
    c = c.astype(np.float32)
    u = np.concatenate([np.linspace(0, 1, 201), np.logspace(-7, -1, 13), 1 - np.logspace(-7, -1, 13)])
    u = u.astype(np.float32)
    out32 = _ghg_all_batched(jnp.asarray(gs), jnp.asarray(gammas), jnp.asarray(c), jnp.asarray(u))
    out64 = _ghg_all_batched(*(jnp.asarray(x, F64) for x in (gs, gammas, c, u)))
    l32, p32, s32, m32 = (np.asarray(x, np.float64) for x in out32)
    l64, p64, s64, m64 = (np.asarray(x) for x in out64)
    for i, (g, gamma) in enumerate(zip(gs.astype(np.float64), gammas.astype(np.float64))):
        tol = 16 * EPS32 * (1 + _log_pdf_magnitude(g, gamma, c))
        assert np.all(np.abs(l32[i] - l64[i]) <= tol), (g, gamma, np.max(np.abs(l32[i] - l64[i]) / tol))
        normal = p64[i] > 1e3 * np.finfo(np.float32).tiny  # no float32 underflow
        # |dp/p| <= |d log p| (1 + |d log p|)
        ptol = tol * (1 + tol)
        assert np.all(np.abs(p32[i] - p64[i])[normal] <= ptol[normal] * p64[i][normal]), (g, gamma)
        assert np.max(np.abs(s32[i] - s64[i])) <= 8 * EPS32 * _sample_amplification(g), (g, gamma)
        assert abs(m32[i] - m64[i]) <= 32 * EPS32 * abs(g), (g, gamma, m32[i], m64[i])


def test_dtype_and_shape_conventions():
    """Shapes and dtypes follow the protocol: pdf has c's shape and the
    parameters' dtype, sample has u's shape and dtype (parameters are cast),
    mean_cosine is a scalar for scalar parameters; c outside [-1, 1] (from
    rounding in dot products) is clipped, not NaN."""
    c = jax.ShapeDtypeStruct((3, 4), F32)
    u = jax.ShapeDtypeStruct((2, 3), F32)
    phases32 = (Isotropic(), HenyeyGreenstein(jnp.float32(0.4)), GeneralizedHG(jnp.float32(0.4), jnp.float32(2.5)))
    for ph in phases32:
        for method, arg, shape in ((ph.pdf, c, (3, 4)), (ph.log_pdf, c, (3, 4)), (ph.sample, u, (2, 3))):
            out = jax.eval_shape(method, arg)
            assert out.shape == shape and out.dtype == F32, (ph, method)
        assert jax.eval_shape(ph.mean_cosine).shape == ()
    ph64 = GeneralizedHG(0.4, 2.5)  # Python floats: float64 parameters
    assert jax.eval_shape(ph64.sample, u).dtype == F32
    assert jax.eval_shape(ph64.pdf, c).dtype == F64
    assert jax.eval_shape(ph64.mean_cosine).dtype == F64
    outside = jnp.asarray([-1.0 - 1e-9, 1.0 + 1e-9])
    ends = jnp.asarray([-1.0, 1.0])
    _, p_out, _, _ = _ghg_all_single(jnp.asarray(0.999), jnp.asarray(10.0), outside, ends)
    _, p_end, _, _ = _ghg_all_single(jnp.asarray(0.999), jnp.asarray(10.0), ends, ends)
    np.testing.assert_array_equal(p_out, p_end)
    hg = HenyeyGreenstein(0.999)
    np.testing.assert_array_equal(hg.pdf(outside), hg.pdf(ends))


# ---------------------------------------------------------------------------
# Transformations
# ---------------------------------------------------------------------------


def test_vmap_jit_and_no_retrace():
    """Batched media and compiled transport: vmap over parameters (plain and
    through batched modules) equals per-element results, and a filter_jit-ed
    function taking the module is traced once for new parameter values."""
    u = jax.random.uniform(jax.random.key(1), (64,), F64)
    c = jnp.linspace(-1, 1, 64)
    gs = jnp.asarray([0.0, 1e-6, 0.5, -0.999])
    gammas = jnp.asarray([0.05, 1.0, 1.5, 10.0])
    batched = _ghg_all_batched(gs, gammas, c, u)
    phases = GeneralizedHG(gs, gammas)
    pdf_modules = eqx.filter_jit(eqx.filter_vmap(lambda ph: ph.pdf(c)))(phases)
    for i in range(4):
        single = _ghg_all_single(gs[i], gammas[i], c, u)
        for b, s in zip(batched, single):
            np.testing.assert_allclose(b[i], s, rtol=64 * EPS64, atol=0)
        np.testing.assert_allclose(pdf_modules[i], single[1], rtol=64 * EPS64, atol=0)

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def transport_step(phase, u, c):
        return phase.sample(u), phase.pdf(c), phase.mean_cosine()

    for g in (0.1, -0.7, 0.999, 0.0):
        s_jit, p_jit, m_jit = transport_step(GeneralizedHG(jnp.asarray(g), jnp.asarray(1.3)), u, c)
        _, p_ref, s_ref, m_ref = _ghg_all_single(jnp.asarray(g), jnp.asarray(1.3), c, u)
        np.testing.assert_allclose(s_jit, s_ref, rtol=0, atol=16 * EPS64)
        np.testing.assert_allclose(p_jit, p_ref, rtol=64 * EPS64)
        np.testing.assert_allclose(m_jit, m_ref, rtol=16 * EPS64, atol=0)


# ---------------------------------------------------------------------------
# Solving for g at a given mean cosine
# ---------------------------------------------------------------------------

_g_for_mean = jax.jit(ghg_g_for_mean_cosine)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_g_for_mean_cosine_roundtrip(dtype):
    """Comparing Gammas at fixed asymmetry: ghg_g_for_mean_cosine inverts
    mean_cosine (jitted, vectorised), is the identity for HG, and returns
    NaN for mean cosines no g can reach (gamma < 1 caps <c> at
    gamma / (2 - gamma))."""
    eps = float(jnp.finfo(dtype).eps)
    ms = np.asarray([-0.9, -0.3, -1e-6, 0.0, 1e-6, 0.01, 0.02, 0.3, 0.8, 0.9], dtype)
    gammas = np.asarray([0.05, 0.5, 1.0, 1.5, 2.0, 10.0], dtype)
    M, G = np.meshgrid(ms, gammas)
    g = _g_for_mean(jnp.asarray(M), jnp.asarray(G))
    assert g.dtype == dtype
    back = np.asarray(_ghg_mean(g, jnp.asarray(G)), np.float64)
    G64 = G.astype(np.float64)
    cap = np.where(G64 < 1, G64 / np.maximum(2 - G64, 1.0), 1.0)
    reachable = np.abs(M) < cap
    assert np.all(np.isnan(np.asarray(g)[~reachable]))
    g64 = np.asarray(g, np.float64)[reachable]
    # the solver's g is within an ulp or so of the root, so mean_cosine(g)
    # misses m by |dmu/dg| (<= 2 here) ulps of g, plus mean_cosine's own error
    assert np.all(np.abs(back[reachable] - M[reachable]) <= 64 * eps * np.maximum(np.abs(g64), eps))
    np.testing.assert_allclose(np.asarray(g)[G == 1.5], M[G == 1.5], rtol=4 * eps, atol=0)


def test_g_for_mean_cosine_gradient():
    """dg/dm and dg/dgamma of the solver are the implicit-function
    derivatives 1/mu_g and -mu_gamma/mu_g."""
    solver_grad = jax.jit(jax.grad(ghg_g_for_mean_cosine, argnums=(0, 1)))
    mean_grad = jax.jit(jax.grad(ghg_mean_cosine, argnums=(0, 1)))
    for m, gamma in [(0.3, 2.0), (-0.6, 1.0), (0.01, 0.5), (0.85, 10.0)]:
        m, gamma = jnp.asarray(m), jnp.asarray(gamma)
        dm, dG = solver_grad(m, gamma)
        mu_g, mu_G = mean_grad(_g_for_mean(m, gamma), gamma)
        np.testing.assert_allclose(dm, 1 / mu_g, rtol=1e3 * EPS64)
        np.testing.assert_allclose(dG, -mu_G / mu_g, rtol=1e3 * EPS64)
