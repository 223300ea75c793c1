"""The relief of a plate's front face from the specular peak of its BRDF.

Protocol
--------
``recover_relief(theta_deg, phi_deg, brdf, incidence_deg, n)`` takes a measured
BRDF on a grid of exit directions, shape (n_incidence, n_theta, n_phi) (1/sr, NaN
where not measured), with exit polar angles ``theta_deg`` (n_theta,) and azimuths
``phi_deg`` (n_phi,) (degrees, phi = 0 on the forward side of the plane of
incidence; either side or both, the model is symmetric), incidence angles
``incidence_deg`` (n_incidence,) and the host index ``n``; it returns a `PeakFit`:
the front face's facet-normal density as a table (``theta_m_deg``, ``density``,
normalised as `vsjax.Tabulated`, ``fit.relief()`` is the `Tabulated`), the fitted
base, the relative residual of the peak at the fitted incidence (10 degrees by
default) and at the check incidences (20 and 30), and the number of iterations.
``check_relief(relief, ...)`` gives the same residuals for any relief;
``peak_model`` the modelled peak; ``plot_peaks(fit)`` a matplotlib Figure;
``recover_relief_from_dataset(ds)`` does all this for a plate of a dataset.

The model (the paper's procedure: a low, smooth relief seen at small incidence)
---------------------------------------------------------------------------
Around the specular direction the BRDF is a smooth base, the light that the
volume returns, plus the light reflected once by the relief,

    f(i, o) = base(o) + D(theta_h) F(i.h) G1(i) G1(o) / (4 cos(theta_i) cos(theta_o)),

h the half-vector of i and o, F the unpolarized Fresnel reflectance from air into
the host (`vsjax.fresnel_r`), G1 the separable Smith masking of the relief.

- D is piecewise linear in the slope angle theta_m on nodes ``step_deg`` apart
  (default 0.5; exactly the interpolation of `Tabulated`, which the table
  becomes) up to ``table_max_deg`` (80).  The nodes fall in three parts:
  - the core, below the first node the data support (`PeakFit.core_deg`): the
    cone hides the half-vector angles below about cone_deg / 2;
  - the free nodes, fitted, up to where D falls below ``tail_level`` (1e-2) of
    its peak, at most ``slope_max_deg`` (default region_deg / 3);
  - the tail beyond.
  Core and tail follow a shape fitted to the free nodes next to them (the core
  to those within ``core_fit_deg`` of it, the tail to those between tail_level
  and half the peak on the outer side): ln(D cos^4) = ln P22 = a - k ln(1 +
  tan^2 / c), or its limit a - b tan^2, the family that holds GGX (k = 2,
  c = alpha^2) and Beckmann (the limit, b = 1 / alpha^2), so Gaussian and
  power-law tails alike are continued.  Each part is tied linearly to its free
  neighbour node by that shape (taken from the previous step), so every step
  is a linear least-squares problem.
- Why the free nodes stop: the points farther from the specular direction
  than about twice slope_max_deg see the base and the (modelled) tail only, and
  fix the base.  A free D reaching over the whole region would trade a broad
  plateau for the base's constant term (nearly the same function of the exit
  direction), and the fit would wander along that valley.  The paper's peak is
  gone by about 15 degrees of exit angle from the specular direction (7.5 of
  slope), well inside the default 10.
- The base is a polynomial of degree ``base_degree`` (default 2: 1, X, X^2, Y^2)
  in X = sin(theta) cos(phi) - sin(theta_i), Y = sin(theta) sin(phi), the
  exit direction's offset from the specular one, even in Y (the plane of
  incidence is a plane of symmetry).  Its coefficients are fitted together with
  D, over the same points: the base and the peak are separated by their shapes,
  not by a guessed boundary.
- Only the points within ``region_deg`` (default 30) of the specular direction,
  outside the unmeasured cone ``cone_deg`` (default 2) and at theta <= 85 degrees
  are used.
- Noise is taken as relative (a goniometer's declared accuracy is a percentage):
  points are weighted by 1 / model^2 (the data themselves at the first step).
  The second differences of D / S over the free nodes are penalised, S the
  member of the shape family above fitted to the previous D (over the free
  nodes above tail_level), with weight ``smoothing`` (0.1) times the data's
  mean information per node in these units: what is smoothed is the departure
  from a Beckmann- or GGX-like shape, not the shape (a penalty on D itself, or
  on D's relative curvature, flattens a narrow core and cuts a Gaussian tail
  short), and the noisy low tail is held to the shape most.  D is kept
  >= 0 (negative nodes are fixed at 0 and the rest refitted).  For noise-free
  data use ``smoothing`` of about 1e-2 and ``step_deg`` 0.25.
- Iteration: D and base from the data with G1, the core and tail shapes and
  the weights of the previous step (at the first: G1 = 1, a flat core, no tail,
  data weights, a flat scale in the penalty, and the base fitted beforehand to
  the points beyond twice slope_max_deg alone), then G1 recomputed from the new D
  (as `Tabulated` computes it), until the largest change of D is below ``tol``
  (1e-3) of its peak.  The start of the tail may move during the first 3
  steps only.

Bin averages: a Monte Carlo tally (or an instrument with a finite aperture)
gives the mean of f over each bin, per unit projected solid angle.  With
``theta_edges``/``phi_edges`` the model is averaged over each bin the same way
(``subsamples`` points per side, uniform in sin^2(theta) and phi), so the
recovered D is the relief's own, not a blurred one; without them the data are
point values at (theta_deg, phi_deg).

Residual: at each incidence, the base alone is refitted (weighted least
squares over the region, weights 1 / model^2) under the relief's peak, and

    residual = sqrt(sum (f_model - f_data)^2 / sum (f_data - base)^2)

over the points within ``residual_region_deg`` (default 15) of the specular
direction (where the peak is, by the paper's account): the RMS misfit relative
to the RMS measured peak, about the relative noise of the data near the peak
for the right relief.  The relief used is normalised (the peak's height then
follows from Fresnel alone); `PeakFit.mass`, the integral of D cos(theta_m)
d omega of the fitted D before normalisation, says how well the measured peak
height agrees (1 if the data are not rescaled).

Everything is numpy; the jax functions (`vsjax.fresnel_r`, a relief's D and
G1) are evaluated once on fixed grids and interpolated, and inside the
iteration G1 comes from the same Lambda table `Tabulated` builds.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from ._interface import fresnel_r
from ._relief import AbstractRelief, Tabulated, _check_table, _smith_lambda_numpy, _tabulate

THETA_MAX_DEG = 85.0  # grazing exits are not used (instrument limit, design.md)
# a node is constrained by the data when its hat function sums to this many
# points (fewer: it belongs to the extrapolated core or is left at 0 beyond)
_MIN_SUPPORT = 3.0
_NNLS_ROUNDS = 50  # refits with negative nodes fixed at 0
_EXTENT_ITERATIONS = 3  # iterations that may move the start of the tail


@dataclasses.dataclass(frozen=True)
class PeakFit:
    """A relief recovered from the specular peak (see the module docstring).

    **Fields:**

    - `theta_m_deg`, `density`: the recovered D(theta_m), degrees and 1/sr,
      normalised (integral of D cos(theta_m) d omega = 1); `relief()` makes
      the `Tabulated`.
    - `mass`: that integral before normalisation (1 when the peak's height
      agrees with Fresnel reflection; a rescaled measurement shows here).
    - `alpha_rms`: RMS slope of the recovered relief (`Tabulated.alpha`).
    - `fit_incidence_deg`, `check_incidence_deg`: where D was fitted and checked.
    - `residual`: {incidence: relative RMS residual of the peak} for the fit and
      every check incidence.
    - `base`, `model`: {incidence: (n_theta, n_phi)} fitted base and base + peak
      on the data grid, within `region_deg` of the specular direction (NaN
      elsewhere; also inside the cone, where the data are not).
    - `base_coefficients`: {incidence: coefficients of the base polynomial}.
    - `iterations`, `converged`: iterations of D and G1 done, and whether the
      change fell below the tolerance.
    - `core_deg`: slope angle below which D is extrapolated (hidden by the cone);
      `constrained_deg`: (low, high) range of slope angles the data constrain.
    - `theta_deg`, `phi_deg`, `brdf`, `incidence_deg`, `n`, `region_deg`,
      `cone_deg`: the inputs, for plotting.
    """

    theta_m_deg: np.ndarray
    density: np.ndarray
    mass: float
    alpha_rms: float
    fit_incidence_deg: float
    check_incidence_deg: tuple[float, ...]
    residual: dict
    base: dict
    model: dict
    base_coefficients: dict
    iterations: int
    converged: bool
    core_deg: float
    constrained_deg: tuple[float, float]
    theta_deg: np.ndarray
    phi_deg: np.ndarray
    brdf: np.ndarray
    incidence_deg: np.ndarray
    n: float
    region_deg: float
    cone_deg: float

    def relief(self) -> Tabulated:
        """The recovered relief as a `Tabulated` (for `vsjax.Rough`)."""
        return Tabulated(self.theta_m_deg, self.density)


# ----------------------------------------------------------------------------
# Geometry of the points


@dataclasses.dataclass(frozen=True)
class _Points:
    """The used points of one incidence with their sub-samples, shape (k, s)."""

    index: tuple[np.ndarray, np.ndarray]  # grid indices (theta, phi) of the k points
    y: np.ndarray  # (k,) data (NaN for model-only points)
    theta_h: np.ndarray  # (k, s) half-vector angle, radians
    fresnel: np.ndarray  # (k, s) F(i.h)
    nu_o: np.ndarray  # (k, s) cos(theta_o)
    nu_i: float
    basis: np.ndarray  # (k, n_base) base functions, averaged over the sub-samples
    psi: np.ndarray  # (k,) angle of the point from the specular direction, degrees


def _directions(theta_deg, phi_deg, theta_edges, phi_edges, it, ip, subsamples):
    """Exit directions (theta, phi in radians, shape (k, s)) of points (it, ip):
    the point itself, or sub-samples of its bin uniform in sin^2(theta) and phi."""
    if theta_edges is None:
        return np.radians(theta_deg[it])[:, None], np.radians(phi_deg[ip])[:, None]
    x = (np.arange(subsamples) + 0.5) / subsamples
    te, pe = np.radians(theta_edges), np.radians(phi_edges)
    u0, u1 = np.sin(te[it]) ** 2, np.sin(te[it + 1]) ** 2
    u = u0[:, None, None] + (u1 - u0)[:, None, None] * x[None, :, None]
    p = pe[ip][:, None, None] + (pe[ip + 1] - pe[ip])[:, None, None] * x[None, None, :]
    u, p = np.broadcast_arrays(u, p)
    k = len(it)
    return np.arcsin(np.sqrt(u)).reshape(k, -1), p.reshape(k, -1)


def _base_powers(degree):
    return [(a, b) for a in range(degree + 1) for b in range(degree // 2 + 1) if a + 2 * b <= degree]


def _points(theta_deg, phi_deg, y, incidence, n, region_deg, cone_deg, theta_edges, phi_edges,
            subsamples, base_degree, with_data=True):
    """The points of one incidence within the region (with finite data if
    `with_data`), and their geometry."""
    s = math.radians(incidence)
    T, P = np.meshgrid(np.radians(theta_deg), np.radians(phi_deg), indexing="ij")
    cos_psi = math.sin(s) * np.sin(T) * np.cos(P) + math.cos(s) * np.cos(T)
    psi = np.degrees(np.arccos(np.clip(cos_psi, -1, 1)))
    keep = (psi <= region_deg) & (np.asarray(theta_deg)[:, None] <= THETA_MAX_DEG)
    if with_data:
        keep &= np.isfinite(y) & (psi >= cone_deg)
    it, ip = np.nonzero(keep)
    th, ph = _directions(np.asarray(theta_deg), np.asarray(phi_deg), theta_edges, phi_edges, it, ip, subsamples)
    ox, oy, oz = np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)
    ix, iz = -math.sin(s), math.cos(s)
    hx, hy, hz = ix + ox, oy, iz + oz
    norm = np.sqrt(hx * hx + hy * hy + hz * hz)
    theta_h = np.arccos(np.clip(hz / norm, -1, 1))
    c = np.clip(0.5 * norm, 0, 1)  # i.h = |i + o| / 2
    F = _on_grid(lambda x: fresnel_r(x, 1.0, float(n)), c, _COS_GRID)
    X, Y = ox - math.sin(s), oy
    basis = np.stack([(X**a * Y ** (2 * b)).mean(axis=1) for a, b in _base_powers(base_degree)], axis=1)
    return _Points((it, ip), y[it, ip], theta_h, F, oz, math.cos(s), basis, psi[it, ip])


# jax functions are evaluated once on fixed grids and interpolated: eager jax
# compiles every operation anew for each array shape, and the point sets differ
# for every incidence and relief (linear interpolation on these grids is exact
# to ~1e-8 for Fresnel and G1, and to ~1e-5 relative for the narrowest D)
_COS_GRID = np.linspace(0.0, 1.0, 8193)
_THETA_GRID = np.radians(np.linspace(0.0, 90.0, 9001))


def _on_grid(fn, x, grid):
    return np.interp(x, grid, np.asarray(fn(jnp.asarray(grid, jnp.float64)), dtype=np.float64))


def _g1(relief, nu):
    return _on_grid(relief.G1, np.clip(nu, 1e-12, 1.0), _COS_GRID[1:])


def _table_g1(nodes, d):
    """G1 of the table (nodes in radians, d) exactly as `Tabulated` computes it,
    without its sampling tables (the iteration needs G1 only)."""
    t, dd = _check_table(np.degrees(nodes), d)
    lam = _tabulate(t, dd, sampling=False)["lambda_table"]
    return lambda nu: 1 / (1 + _smith_lambda_numpy(lam, np.clip(nu, 1e-12, 1.0)))


def _hat_matrix(theta_h, nodes, weight):
    """M[k, j] = mean over the sub-samples s of hat_j(theta_h[k, s]) weight[k, s]:
    the linear interpolation onto the nodes, spread back over the points."""
    step = nodes[1] - nodes[0]
    x = theta_h / step
    j = np.floor(x).astype(int)
    w = x - j
    weight = np.broadcast_to(weight, theta_h.shape) / theta_h.shape[1]
    M = np.zeros((theta_h.shape[0], len(nodes)))
    rows = np.broadcast_to(np.arange(M.shape[0])[:, None], j.shape)
    for jj, ww in ((j, 1 - w), (j + 1, w)):
        ok = jj < len(nodes)
        np.add.at(M, (rows[ok], jj[ok]), (ww * weight)[ok])
    return M


def _peak_kernel(pts: _Points, g1_i, g1_o):
    """F G1(i) G1(o) / (4 cos i cos o) at the sub-samples: the peak per unit D."""
    return pts.fresnel * g1_i * g1_o / (4 * pts.nu_i * pts.nu_o)


def _peak_values(pts: _Points, relief: AbstractRelief):
    """The single-scattering peak of `relief` at the points (bin-averaged)."""
    d = _on_grid(lambda t: relief.D(jnp.cos(t)), pts.theta_h, _THETA_GRID)
    g = _g1(relief, np.full(1, pts.nu_i))[0] * _g1(relief, pts.nu_o)
    return (d * pts.fresnel * g / (4 * pts.nu_i * pts.nu_o)).mean(axis=1)


def _fit_base(pts: _Points, peak, rounds=4):
    """Base coefficients under a fixed peak: least squares weighted by 1/model^2."""
    y = pts.y
    w = 1 / np.maximum(np.abs(y), 1e-3 * np.max(np.abs(y))) ** 2
    B = pts.basis
    for _ in range(rounds):
        sw = np.sqrt(w)
        coef = np.linalg.lstsq(B * sw[:, None], (y - peak) * sw, rcond=None)[0]
        model = B @ coef + peak
        w = 1 / np.maximum(np.abs(model), 1e-3 * np.max(np.abs(model))) ** 2
    return coef


def _relative_residual(pts: _Points, base, peak, within):
    """RMS misfit over RMS measured peak, over the points within `within` degrees."""
    near = pts.psi <= within
    measured = np.sum((pts.y - base)[near] ** 2)
    if not measured > 0:
        return math.nan  # no measured point there
    return float(np.sqrt(np.sum((base + peak - pts.y)[near] ** 2) / measured))


# scales c (in tan^2) tried for the shape family ln P22 = a - k ln(1 + tan^2 / c)
_SHAPE_SCALES = np.logspace(-7, 1, 97)


def _shape_fit(x, yv, k_min):
    """The member of ln P22 = a - k ln(1 + x / c) (x = tan^2; k >= k_min, c > 0)
    or of its limit c -> infinity, ln P22 = a - b x, nearest to (x, yv) in least
    squares; returns ln P22 - a as a function of x, or None.

    The family holds both common reliefs: GGX is k = 2, c = alpha^2, Beckmann
    the limit with b = 1 / alpha^2 (and its tails are powers of tan, exponent
    -2k, or Gaussian).  For each c the rest is linear; c is searched on a grid
    in log c and refined by a parabola through the best three (so the shape
    moves continuously with the data and the iteration can settle)."""

    def member(c):
        feat = np.log1p(x / c)
        slope, icpt = np.polyfit(feat, yv, 1)
        if -slope < k_min:
            return np.inf, slope
        return float(np.sum((slope * feat + icpt - yv) ** 2)), slope

    best, shape = np.inf, None
    b = np.polyfit(x, yv, 1)[0]
    if -b > 0:
        best = float(np.sum((np.polyval(np.polyfit(x, yv, 1), x) - yv) ** 2))
        shape = lambda t, b=b: b * t
    logc = np.log(_SHAPE_SCALES)
    r = np.array([member(c)[0] for c in _SHAPE_SCALES])
    i = int(np.argmin(r))
    if np.isfinite(r[i]):
        c_best = _SHAPE_SCALES[i]
        if 0 < i < len(r) - 1 and np.all(np.isfinite(r[i - 1:i + 2])):
            den = r[i - 1] - 2 * r[i] + r[i + 1]
            if den > 0:
                h = logc[1] - logc[0]
                c_best = math.exp(logc[i] + 0.5 * h * (r[i - 1] - r[i + 1]) / den)
        rc, slope = member(c_best)
        if not rc <= r[i]:
            c_best, (rc, slope) = _SHAPE_SCALES[i], member(_SHAPE_SCALES[i])
        if rc < best:
            shape = lambda t, s_=slope, c_=c_best: s_ * np.log1p(t / c_)
    return shape


def _ratios(nodes, d, anchor, targets, fit, k_min):
    """D(targets) / D(anchor) along the shape fitted to the nodes `fit`."""
    fit = fit[d[fit] > 0]
    if len(fit) < 3 or d[anchor] <= 0:
        return None
    x = np.tan(nodes) ** 2
    shape = _shape_fit(x[fit], np.log(d[fit] * np.cos(nodes[fit]) ** 4), k_min)
    if shape is None:
        return None
    lnd = lambda j: shape(x[j]) - 4 * np.log(np.cos(nodes[j]))
    return np.exp(lnd(targets) - lnd(anchor))


def _core_shape(nodes, d, first, span):
    """Ratios D(theta_j) / D(theta_first) for the core nodes j < first, along the
    shape (`_shape_fit`) fitted to the supported nodes within `span` radians of
    slope angle from `first` on; flat if none fits."""
    if first == 0:
        return np.ones(0)
    fit = np.nonzero((nodes >= nodes[first]) & (nodes <= nodes[first] + span + 1e-12))[0]
    r = _ratios(nodes, d, first, np.arange(first), fit, 0.0)
    return np.ones(first) if r is None else r


def _tail_shape(nodes, d, last, level):
    """Ratios D(theta_j) / D(theta_last) for the tail nodes j > last, along the
    shape fitted to the nodes outside the peak's maximum where D is between
    `level` and half of its peak, with k >= 1.5 (P22 falling at least as
    tan^-3: finite mass); none if none fits."""
    tail = np.arange(last + 1, len(nodes))
    if not tail.size:
        return np.ones(0)
    top = np.max(d)
    j_peak = int(np.argmax(d))
    j = np.arange(len(nodes))
    fit = np.nonzero((j >= j_peak) & (j <= last) & (d >= level * top) & (d <= 0.5 * top))[0]
    r = _ratios(nodes, d, last, tail, fit, 1.5)
    return np.zeros(tail.size) if r is None else r


def _reference(nodes, d, first, last, level):
    """The shape family (`_shape_fit`) fitted to the free nodes first..last with
    D >= level * its peak, on those nodes, scaled to D in least squares; where
    none fits, D itself floored at level * its peak."""
    j = np.arange(first, last + 1)
    floor = np.maximum(d[j], level * np.max(d))
    fit = j[d[j] >= level * np.max(d)]
    if len(fit) < 3:
        return floor
    x = np.tan(nodes) ** 2
    shape = _shape_fit(x[fit], np.log(d[fit] * np.cos(nodes[fit]) ** 4), 0.0)
    if shape is None:
        return floor
    ref = np.exp(shape(x[j]) - shape(x[fit]).max()) / np.cos(nodes[j]) ** 4
    ref *= np.dot(ref[fit - first], d[fit]) / np.dot(ref[fit - first], ref[fit - first])
    return np.maximum(ref, 1e-12 * np.max(d))


def _extent(d, first, last_max, level):
    """The last node beyond the peak (at most last_max, at least first + 2) where
    D, smoothed over 3 nodes, is still >= level * its peak: isolated noisy nodes
    at 0 inside the peak's extent do not cut it short."""
    part = d[first:last_max + 1]
    smooth = np.convolve(np.pad(part, 1, mode="edge"), np.ones(3) / 3, mode="valid")
    j_peak = int(np.argmax(smooth))
    above = np.nonzero(smooth[j_peak:] >= level * smooth.max())[0]
    return max(first + j_peak + int(above[-1]), first + 2)


def _check_inputs(theta_deg, phi_deg, brdf, incidence_deg, n, theta_edges, phi_edges):
    theta = np.asarray(theta_deg, dtype=np.float64)
    phi = np.asarray(phi_deg, dtype=np.float64)
    inc = np.atleast_1d(np.asarray(incidence_deg, dtype=np.float64))
    f = np.asarray(brdf, dtype=np.float64)
    if theta.ndim != 1 or phi.ndim != 1 or inc.ndim != 1:
        raise ValueError("theta_deg, phi_deg and incidence_deg must be 1-D")
    if f.shape != (len(inc), len(theta), len(phi)):
        raise ValueError(
            f"brdf: shape {f.shape} must be (n_incidence, n_theta, n_phi) = {(len(inc), len(theta), len(phi))}"
        )
    if np.any(~np.isfinite(theta)) or np.any((theta < 0) | (theta > 90)):
        raise ValueError("theta_deg must be finite, within [0, 90] degrees")
    if np.any(~np.isfinite(phi)) or np.any((phi < -180) | (phi > 360)):
        raise ValueError("phi_deg must be finite, within [-180, 360] degrees")
    if np.any(~np.isfinite(inc)) or np.any((inc < 0) | (inc >= 90)):
        raise ValueError("incidence_deg must be within [0, 90) degrees")
    if not (isinstance(n, (int, float, np.integer, np.floating)) and math.isfinite(n) and n >= 1):
        raise ValueError(f"n = {n!r} must be a number >= 1")
    if (theta_edges is None) != (phi_edges is None):
        raise ValueError("give both theta_edges and phi_edges, or neither")
    if theta_edges is not None:
        te, pe = np.asarray(theta_edges, dtype=np.float64), np.asarray(phi_edges, dtype=np.float64)
        if te.shape != (len(theta) + 1,) or pe.shape != (len(phi) + 1,):
            raise ValueError("theta_edges, phi_edges must have one more entry than theta_deg, phi_deg")
        if np.any(np.diff(te) <= 0) or np.any(np.diff(pe) <= 0):
            raise ValueError("theta_edges and phi_edges must increase strictly")
        theta_edges, phi_edges = te, pe
    return theta, phi, f, inc, float(n), theta_edges, phi_edges


def _incidence_index(inc, value, name):
    hit = np.nonzero(np.abs(inc - value) < 1e-6)[0]
    if not hit.size:
        raise ValueError(f"{name} = {value:g} is not among incidence_deg {list(inc)}")
    return int(hit[0])


def peak_model(relief: AbstractRelief, theta_deg, phi_deg, incidence_deg: float, n: float, *,
               theta_edges=None, phi_edges=None, subsamples: int = 5) -> np.ndarray:
    """The single-scattering peak D F G1 G1 / (4 cos cos) of `relief` on the grid
    (n_theta, n_phi), 1/sr, for incidence `incidence_deg` and host index `n`
    (bin averages with `theta_edges`/`phi_edges`)."""
    theta, phi = np.asarray(theta_deg, float), np.asarray(phi_deg, float)
    y = np.zeros((len(theta), len(phi)))
    theta, phi, _, _, n, theta_edges, phi_edges = _check_inputs(
        theta, phi, y[None], [incidence_deg], n, theta_edges, phi_edges)
    pts = _points(theta, phi, y, float(incidence_deg), n, 180.0, 0.0, theta_edges, phi_edges, subsamples, 0, False)
    out = np.full(y.shape, np.nan)
    out[pts.index] = _peak_values(pts, relief)
    return out


def check_relief(relief: AbstractRelief, theta_deg, phi_deg, brdf, incidence_deg, n: float, *,
                 check_incidence_deg: Sequence[float] | None = None, theta_edges=None, phi_edges=None,
                 cone_deg: float = 2.0, region_deg: float = 30.0, residual_region_deg: float = 15.0,
                 base_degree: int = 2, subsamples: int = 5) -> dict:
    """Relative RMS residual of `relief`'s peak against the data at each of
    `check_incidence_deg` (default: every incidence), the base refitted under
    it over the points within `region_deg` of the specular direction, the
    residual over those within `residual_region_deg` (see the module
    docstring); {incidence: residual}."""
    theta, phi, f, inc, n, te, pe = _check_inputs(theta_deg, phi_deg, brdf, incidence_deg, n, theta_edges, phi_edges)
    out = {}
    for a in inc if check_incidence_deg is None else check_incidence_deg:
        k = _incidence_index(inc, float(a), "check_incidence_deg")
        pts = _points(theta, phi, f[k], inc[k], n, region_deg, cone_deg, te, pe, subsamples, base_degree)
        if len(pts.y) < pts.basis.shape[1] + 1:
            raise ValueError(f"incidence {inc[k]:g}: too few measured points near the specular direction")
        peak = _peak_values(pts, relief)
        coef = _fit_base(pts, peak)
        out[float(inc[k])] = _relative_residual(pts, pts.basis @ coef, peak, residual_region_deg)
    return out


def recover_relief(
    theta_deg, phi_deg, brdf, incidence_deg, n: float, *,
    fit_incidence_deg: float = 10.0,
    check_incidence_deg: Sequence[float] = (20.0, 30.0),
    theta_edges=None,
    phi_edges=None,
    cone_deg: float = 2.0,
    region_deg: float = 30.0,
    residual_region_deg: float = 15.0,
    slope_max_deg: float | None = None,
    base_degree: int = 2,
    step_deg: float = 0.5,
    core_fit_deg: float = 1.5,
    tail: str = "shape",
    tail_level: float = 1e-2,
    table_max_deg: float = 80.0,
    smoothing: float = 0.1,
    subsamples: int = 5,
    max_iterations: int = 30,
    tol: float = 1e-3,
) -> PeakFit:
    """Recover the front face's facet-normal density from the specular peak.

    **Arguments** (angles in degrees; the module docstring has the model):

    - `theta_deg` (n_theta,), `phi_deg` (n_phi,), `brdf` (n_incidence, n_theta,
      n_phi) 1/sr with NaN where not measured, `incidence_deg` (n_incidence,),
      `n` the host index: the data.
    - `fit_incidence_deg`: where D is fitted (10); `check_incidence_deg`: where
      it is checked ((20, 30)); both must be among `incidence_deg`.
    - `theta_edges`, `phi_edges`: bin edges when the data are bin averages (the
      model is then averaged the same way, `subsamples` points per side).
    - `cone_deg`: the unmeasured cone around the specular direction (2);
      `region_deg`: points within this angle of it are used (30);
      `residual_region_deg`: the residuals are taken within this angle (15).
    - `slope_max_deg`: D is free at most up to this slope angle (region_deg / 3);
      `tail`, `tail_level`: "shape" continues D by the fitted shape where it has
      fallen below tail_level (1e-2) of its peak, "zero" sets it to 0 there;
      `table_max_deg`: the table's last angle (80); `step_deg`: node spacing
      (0.5); `core_fit_deg`: span of nodes that shapes the hidden core (1.5).
    - `base_degree`: degree of the base polynomial (2).
    - `smoothing`: weight of the penalty on departures from the fitted shape
      (0.1; about 1e-2 for noise-free data).
    - `max_iterations` (30), `tol` (1e-3): the iteration's limits.

    **Returns:** a `PeakFit`.  Raises ValueError for inconsistent inputs or too
    few measured points near the specular direction.
    """
    theta, phi, f, inc, n, te, pe = _check_inputs(theta_deg, phi_deg, brdf, incidence_deg, n, theta_edges, phi_edges)
    if not (step_deg > 0 and cone_deg >= 0 and region_deg > cone_deg):
        raise ValueError("need step_deg > 0, cone_deg >= 0 and region_deg > cone_deg")
    if base_degree < 0 or core_fit_deg < 0 or smoothing < 0 or max_iterations < 1 or not 0 < tail_level < 0.5:
        raise ValueError("need base_degree, core_fit_deg, smoothing >= 0, 0 < tail_level < 0.5, max_iterations >= 1")
    if tail not in ("shape", "zero"):
        raise ValueError(f"tail = {tail!r} must be 'shape' or 'zero'")
    top = region_deg / 3 if slope_max_deg is None else float(slope_max_deg)
    if not (0 < top < table_max_deg < 90):
        raise ValueError("need 0 < slope_max_deg < table_max_deg < 90")
    k_fit = _incidence_index(inc, float(fit_incidence_deg), "fit_incidence_deg")
    checks = tuple(float(inc[_incidence_index(inc, float(a), "check_incidence_deg")]) for a in check_incidence_deg)
    pts = _points(theta, phi, f[k_fit], inc[k_fit], n, region_deg, cone_deg, te, pe, subsamples, base_degree)
    n_base = pts.basis.shape[1]
    if len(pts.y) < n_base + 4:
        raise ValueError(f"incidence {inc[k_fit]:g}: too few measured points near the specular direction")

    # nodes: core (hidden by the cone, tied to `first`), free (first..last),
    # tail (tied to `last`); `last` is where D falls below tail_level of its
    # peak (fixed after _EXTENT_ITERATIONS, so that the iteration settles)
    step = math.radians(step_deg)
    nodes = step * np.arange(int(math.floor(table_max_deg / step_deg + 1e-9)) + 1)
    counts = _hat_matrix(pts.theta_h, nodes, 1.0).sum(axis=0)  # hat weight of each node, in points
    free = (counts >= _MIN_SUPPORT) & (nodes <= math.radians(top) + 1e-12)
    if np.count_nonzero(free) < 3:
        raise ValueError("fewer than 3 slope angles are constrained by the data")
    first = int(np.argmax(free))
    last_max = int(len(free) - 1 - np.argmax(free[::-1]))
    last = last_max

    y = pts.y
    scale_y = np.max(np.abs(y))
    w = 1 / np.maximum(np.abs(y), 1e-3 * scale_y) ** 2
    d = np.zeros(len(nodes))
    core, tail_r = np.ones(first), np.zeros(len(nodes) - last - 1)
    g1_i, g1_o = 1.0, np.ones_like(pts.nu_o)
    # the first step takes the base from the points beyond twice slope_max_deg
    # (the peak's free part cannot reach them) and fits D alone under it: a
    # joint first step, with no shape to hold D yet, may trade the base's
    # curvature for a broad plateau of D and never leave that valley
    outer = pts.psi >= 2 * top
    base0 = None
    if np.count_nonzero(outer) >= 3 * n_base:
        base0 = _fit_base(dataclasses.replace(pts, y=y[outer], basis=pts.basis[outer]), np.zeros(np.count_nonzero(outer)))
    converged = False
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        m = last + 1 - first  # interior gaps are bridged by the penalty
        # penalty on the second differences of D / reference, the reference the
        # shape family fitted to the previous D: departures from a Beckmann- or
        # GGX-like shape are smoothed, the shape itself (however curved) is
        # not; the first step has no reference yet and takes a flat one
        scale = np.ones(m) if iterations == 1 else _reference(nodes, d, first, last, tail_level)
        L = np.zeros((m - 2, n_base + m))
        for r in range(m - 2):
            L[r, n_base + r:n_base + r + 3] = np.array([1.0, -2.0, 1.0]) / scale[r:r + 3]
        K = _hat_matrix(pts.theta_h, nodes, _peak_kernel(pts, g1_i, g1_o))
        Kf = K[:, first:last + 1].copy()
        Kf[:, 0] += K[:, :first] @ core
        Kf[:, -1] += K[:, last + 1:] @ tail_r
        sw = np.sqrt(w)
        A = np.concatenate([pts.basis, Kf], axis=1) * sw[:, None]
        rhs = np.concatenate([y * sw, np.zeros(L.shape[0])])
        col = np.maximum(np.sqrt(np.sum(A * A, axis=0)), 1e-300)  # column scaling
        lam = smoothing * np.mean((col[n_base:] * scale) ** 2)
        M = np.concatenate([A, math.sqrt(lam) * L], axis=0) / col
        active = np.ones(n_base + m, bool)
        if iterations == 1 and base0 is not None:  # D alone under the outer base
            active[:n_base] = False
            rhs = rhs - np.concatenate([(pts.basis @ base0) * sw, np.zeros(L.shape[0])])
        # normal equations once (columns scaled to unit norm: well conditioned),
        # then the small systems of each active set
        G, b = M.T @ M, M.T @ rhs
        for _ in range(_NNLS_ROUNDS):
            x = np.zeros(n_base + m)
            x[active] = np.linalg.lstsq(G[np.ix_(active, active)], b[active], rcond=None)[0]
            x /= col
            neg = x[n_base:] < 0
            if not neg.any():
                break
            active[n_base:] &= ~neg
        coef, dfree = x[:n_base], np.maximum(x[n_base:], 0)
        if iterations == 1 and base0 is not None:
            coef = base0
        if not np.any(dfree > 0):
            raise ValueError("the fitted peak vanishes: no specular peak in the data?")
        d_new = np.zeros(len(nodes))
        d_new[first:last + 1] = dfree
        # what the next step uses: extent, core and tail shapes, G1 of this D,
        # the weights of this model
        if tail == "shape":
            if iterations <= _EXTENT_ITERATIONS:
                last = _extent(d_new, first, last_max, tail_level)
            tail_r = _tail_shape(nodes, d_new, last, tail_level)
        else:
            tail_r = np.zeros(len(nodes) - last - 1)
        core = _core_shape(nodes, d_new, first, math.radians(core_fit_deg))
        d_new[:first] = core * d_new[first]
        d_new[last + 1:] = tail_r * d_new[last]
        change = np.max(np.abs(d_new - d)) / np.max(d_new)
        d = d_new
        g1 = _table_g1(nodes, d)
        g1_i, g1_o = float(g1(pts.nu_i)), g1(pts.nu_o)
        model = pts.basis @ coef + _hat_matrix(pts.theta_h, nodes, _peak_kernel(pts, g1_i, g1_o)) @ d
        w = 1 / np.maximum(np.abs(model), 1e-3 * scale_y) ** 2
        if iterations > _EXTENT_ITERATIONS and change < tol:
            converged = True
            break

    # the result: normalised relief, residuals, base and model on the grid
    relief = Tabulated(np.degrees(nodes), d)
    density = np.asarray(relief.density)
    mass = float(np.max(d) / np.max(density))
    base, model_grid, coefs, residual = {}, {}, {}, {}
    for a in (float(inc[k_fit]),) + checks:
        k = _incidence_index(inc, a, "incidence")
        p = _points(theta, phi, f[k], inc[k], n, region_deg, cone_deg, te, pe, subsamples, base_degree)
        peak = _peak_values(p, relief)
        c = _fit_base(p, peak)
        residual[a] = _relative_residual(p, p.basis @ c, peak, residual_region_deg)
        coefs[a] = c
        every = _points(theta, phi, f[k], inc[k], n, region_deg, cone_deg, te, pe, subsamples, base_degree, False)
        b_grid = np.full(f[k].shape, np.nan)
        m_grid = np.full(f[k].shape, np.nan)
        b_grid[every.index] = every.basis @ c
        m_grid[every.index] = every.basis @ c + _peak_values(every, relief)
        base[a], model_grid[a] = b_grid, m_grid
    return PeakFit(
        theta_m_deg=np.degrees(nodes), density=density, mass=mass, alpha_rms=float(relief.alpha),
        fit_incidence_deg=float(inc[k_fit]), check_incidence_deg=checks, residual=residual, base=base,
        model=model_grid, base_coefficients=coefs, iterations=iterations, converged=converged,
        core_deg=float(np.degrees(nodes[first])),
        constrained_deg=(float(np.degrees(nodes[first])), float(np.degrees(nodes[last]))),
        theta_deg=theta, phi_deg=phi, brdf=f, incidence_deg=inc, n=n, region_deg=float(region_deg),
        cone_deg=float(cone_deg),
    )


def recover_relief_from_dataset(ds, plate=None, wavelength_nm=None, **kwargs) -> PeakFit:
    """`recover_relief` for one plate of a dataset (xarray).

    Uses coords `plate`, `wavelength_nm`, `incidence_deg`, `theta_deg`, `phi_deg`,
    the variable `BRDF` (plate, wavelength_nm, incidence_deg, theta_deg, phi_deg;
    NaN = not measured), `thickness_mm` (plate), and the host index from a
    variable `n` (wavelength_nm) or the attribute `n`.  `plate`: default the
    thinnest; `wavelength_nm`: one value or several; default all.  The BRDF is
    averaged over the wavelengths (the relief does not depend on wavelength, and
    averaging beats down noise; a point missing at any of them is left out, as
    the base differs between wavelengths), and so is n.  The check incidences default to
    those of 20 and 30 degrees that the data have; other keywords go to
    `recover_relief`.
    """
    for name in ("BRDF",):
        if name not in ds:
            raise ValueError(f"dataset: no variable {name!r}")
    if plate is None:
        if "thickness_mm" not in ds:
            raise ValueError("dataset: no variable 'thickness_mm' to choose the thinnest plate; pass plate=")
        plate = ds["plate"].values[int(np.argmin(np.asarray(ds["thickness_mm"].values, dtype=float)))]
    elif plate not in list(ds["plate"].values):
        raise ValueError(f"plate = {plate!r} is not in the dataset's plates {list(ds['plate'].values)}")
    f = ds["BRDF"].sel(plate=plate)
    if wavelength_nm is not None:
        wl = np.atleast_1d(np.asarray(wavelength_nm, dtype=float))
        have = np.asarray(ds["wavelength_nm"].values, dtype=float)
        missing = [w for w in wl if not np.any(np.abs(have - w) < 1e-6)]
        if missing:
            raise ValueError(f"wavelength_nm {missing} not in the dataset's {list(have)}")
        f = f.sel(wavelength_nm=wl)
    else:
        wl = np.asarray(ds["wavelength_nm"].values, dtype=float)
    values = np.asarray(f.transpose("wavelength_nm", "incidence_deg", "theta_deg", "phi_deg").values, dtype=float)
    # a point counts where every selected wavelength measured it: the base
    # differs between wavelengths, so a mean over some of them would put a
    # step into the averaged base
    mean = values.mean(axis=0)
    if "n" in ds:
        nv = ds["n"]
        if "wavelength_nm" in nv.dims:
            nv = nv.sel(wavelength_nm=wl)
        if "plate" in nv.dims:
            nv = nv.sel(plate=plate)
        n = float(np.nanmean(np.asarray(nv.values, dtype=float)))
    elif "n" in ds.attrs:
        n = float(ds.attrs["n"])
    else:
        raise ValueError("dataset: no host index (a variable 'n' over wavelength_nm, or an attribute 'n')")
    inc = np.asarray(ds["incidence_deg"].values, dtype=float)
    if "check_incidence_deg" not in kwargs:
        kwargs["check_incidence_deg"] = tuple(
            a for a in (20.0, 30.0)
            if np.any(np.abs(inc - a) < 1e-6) and np.any(np.isfinite(mean[np.argmin(np.abs(inc - a))]))
        )
    return recover_relief(
        np.asarray(ds["theta_deg"].values, float), np.asarray(ds["phi_deg"].values, float), mean, inc, n, **kwargs
    )


def plot_peaks(result: PeakFit):
    """Measured and modelled BRDF in the plane of incidence around the peak, one
    panel per incidence (fitted, then checks): signed exit angle (negative on
    the back side, phi = 180), log scale; the base dashed.  Returns a
    matplotlib Figure (no pyplot state)."""
    from matplotlib.figure import Figure

    angles = (result.fit_incidence_deg,) + tuple(result.check_incidence_deg)
    fig = Figure(figsize=(4.0 * len(angles), 3.4), layout="constrained")
    axes = fig.subplots(1, len(angles), squeeze=False)[0]
    phi = np.mod(result.phi_deg, 360.0)
    fwd = int(np.argmin(np.minimum(phi, 360.0 - phi)))
    bwd = int(np.argmin(np.abs(phi - 180.0)))
    for ax, a in zip(axes, angles):
        k = int(np.argmin(np.abs(result.incidence_deg - a)))
        for col, sign in ((fwd, 1.0), (bwd, -1.0)):
            x = sign * result.theta_deg
            order = np.argsort(x)
            data = result.brdf[k][:, col]
            label = sign > 0
            ax.plot(x[order], data[order], "o", ms=3, color="k", label="measured" if label else None)
            ax.plot(x[order], result.model[a][:, col][order], "-", color="C0", label="base + peak" if label else None)
            ax.plot(x[order], result.base[a][:, col][order], "--", color="C1", label="base" if label else None)
        lo, hi = a - result.region_deg, a + result.region_deg
        ax.set_xlim(lo, hi)
        ax.axvspan(a - result.cone_deg, a + result.cone_deg, color="0.9")
        ax.set_yscale("log")
        ax.set_xlabel("exit angle in the plane of incidence (deg)")
        ax.set_title(f"incidence {a:g} deg, residual {result.residual[a]:.3f}")
    axes[0].set_ylabel("BRDF (1/sr)")
    axes[0].legend(fontsize="small")
    return fig
