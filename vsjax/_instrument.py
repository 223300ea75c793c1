"""The instrument model: what a goniometer and an integrating sphere measure.

Protocol
--------
Model and data go through the same functions before anything is compared:

1. ``gon = Goniometer(...)`` describes the rig: the incidence angles, the exit
   bins (``theta_edges``, ``phi_edges``, degrees), the unmeasured cone around the
   specular direction, the grazing limit, and whether the BRDF can be measured at
   normal incidence.  ``gon.grid()`` is the ``AngularGrid`` to hand to
   ``vsjax.forward(..., grid=gon.grid())`` so that model bins are the data bins.
2. ``gon.mask(quantity, incidence_deg)``: boolean (n_theta, n_phi), True where the
   instrument measures.  Apply it to model and data alike.
3. ``gon.integrate(f, quantity, incidence_deg)``: integral of f cos(theta) d omega
   over the measured bins, i.e. sum of f times the bin's projected solid angle
   (``AngularGrid.projected_solid_angle``, the very weights the Monte Carlo
   estimate divides by).  R_E/T_E from data and R_T/T_T from the model both come
   from here, so masks and quadrature match.  ``integrate_with_stderr`` adds the
   standard error.
4. ``goniometer_integrals(estimate, incidence_deg)``: what the goniometer would
   report as R and T for a model ``Estimate``; ``sphere_values(estimate)``: what an
   integrating sphere reports (everything, specular reflection and direct beam
   included, no mask).

Shapes and conventions
----------------------
Angles in degrees at the API.  Exit direction: polar angle theta in [0, 90] from
the outward normal of the face the light leaves by; azimuth phi from the plane of
incidence, phi = 0 on the forward side (mirror reflection, undeviated
transmission), 180 on the back-scatter side.  Bins cover phi in [0, 180]: the two
sides of the plane of incidence are folded together, and a bin's projected solid
angle counts both sides.  f (BRDF/BTDF) in 1/sr per unit projected solid angle and
unit incident power, as bin averages, shape (..., n_theta, n_phi) with any leading
batch axes; at normal incidence f is azimuth-averaged (every phi bin holds the
same value).  The specular direction is theta = incidence, phi = 0; a smooth
face's direct beam leaves the back face at the same theta = incidence, phi = 0.

Choices
-------
- Grazing exit: a bin is unmeasured when its centre's theta exceeds
  ``theta_max_deg``.  The default grid still runs to 90 degrees (2.5-degree bins
  in theta, 15-degree bins in phi) so that the walk, which drops exits outside the
  grid, tallies the whole hemisphere; the bins beyond 85 degrees are masked.
- Specular cone (BRDF only): a bin is unmeasured if any part of it of positive
  area lies within ``specular_cone_deg`` of the specular direction (overlap, the
  conservative choice: a bin partly inside the cone is masked), because a model
  bin average includes what the instrument could not see there.  The test uses
  the exact smallest angle between the bin (a rectangle in theta, phi) and the
  specular direction.  ``cone_fraction`` gives instead the fraction of each bin's
  projected solid angle inside the cone, and ``integrate(..., exact_cone=True)``
  removes only that part (for a model that wants to drop exactly the unseen part).
- Normal incidence: the BRDF is entirely unmeasured unless
  ``brdf_at_normal_incidence``; the BTDF is masked only at grazing angles.
- Delta functions: the specular reflection and the direct beam of smooth faces
  (``R_specular``, ``T_direct``, not in ``Estimate.brdf``/``btdf``) count in a
  goniometer integral only if the bin that holds their direction (theta =
  incidence, phi = 0, binned as the walk bins exits) is measured and, with
  ``exact_cone``, the direction is outside the cone.  With a cone > 0 the
  specular reflection is therefore never measured; the direct beam is (the BTDF
  has no cone).
- Standard errors: bins are treated as independent tallies (errors add in
  quadrature).  Bins of one walk are in fact slightly anti-correlated (a photon
  leaves by one bin only), so this slightly overstates the error of a sum.
- Unmeasured bins of f are never read: NaN there does not propagate.

Everything here is numpy; ``integrate`` also accepts JAX arrays (traced or not)
and returns the same kind of array, so a model may differentiate through it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import numpy as np

from ._slab import check_range
from ._walk import AngularGrid

QUANTITIES = ("BRDF", "BTDF")

# Sub-samples in theta per bin for cone_fraction (the azimuth is done exactly).
_CONE_SUBSAMPLES = 4096
# Overlap of the cone with a bin counts only beyond this angle (degrees): a bin
# whose edge merely touches the cone (within rounding) is not masked.
_TOUCH_DEG = 1e-9


def _default_theta_edges() -> tuple[float, ...]:
    return tuple(2.5 * i for i in range(37))


def _default_phi_edges() -> tuple[float, ...]:
    return tuple(15.0 * i for i in range(13))


def _number(name: str, value: Any) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} = {value!r} must be a number")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} = {value!r} must be finite")
    return v


def _check_range(name: str, value: Any, low: float, high: float, low_open=False, high_open=False) -> float:
    v = _number(name, value)
    check_range(name, v, low, high, low_open=low_open, high_open=high_open)
    return v


def _edges(name: str, value: Any, top: float) -> tuple[float, ...]:
    try:
        seq = tuple(value)
    except TypeError:
        raise ValueError(f"{name} = {value!r} must be a sequence of bin edges in degrees") from None
    e = tuple(_number(name, x) for x in seq)
    if len(e) < 2 or any(b <= a for a, b in zip(e, e[1:])) or e[0] < 0 or e[-1] > top:
        raise ValueError(f"{name} = {value!r} must be at least 2 edges increasing strictly within [0, {top:g}] degrees")
    return e


def _check_incidence(value: Any, name: str = "incidence_deg") -> float:
    return _check_range(name, value, 0.0, 90.0, high_open=True)


def _check_quantity(quantity: Any) -> str:
    if quantity not in QUANTITIES:
        raise ValueError(f"quantity = {quantity!r} must be one of {list(QUANTITIES)}")
    return quantity


@dataclasses.dataclass(frozen=True)
class Goniometer:
    """What the goniometer measures.

    **Fields:**

    - `incidence_deg`: incidence angles of the beam, degrees, strictly increasing
      within [0, 90).
    - `theta_edges`, `phi_edges`: exit bins, degrees, strictly increasing within
      [0, 90] and [0, 180] (phi folded over both sides of the plane of incidence).
      Default: theta every 2.5 degrees over [0, 90], phi every 15 over [0, 180].
    - `specular_cone_deg`: half-angle of the unmeasured cone around the specular
      direction (BRDF only), in [0, 90); 0 means no cone.
    - `theta_max_deg`: bins whose centre lies beyond this exit angle are not
      measured, in (0, 90].
    - `brdf_at_normal_incidence`: whether the BRDF is measured at 0 degrees.

    Invalid fields raise ValueError naming the field and its allowed range.
    """

    incidence_deg: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0, 45.0, 60.0)
    theta_edges: tuple[float, ...] = dataclasses.field(default_factory=_default_theta_edges)
    phi_edges: tuple[float, ...] = dataclasses.field(default_factory=_default_phi_edges)
    specular_cone_deg: float = 2.0
    theta_max_deg: float = 85.0
    brdf_at_normal_incidence: bool = False

    def __post_init__(self):
        try:
            inc = tuple(self.incidence_deg)
        except TypeError:
            raise ValueError(
                f"incidence_deg = {self.incidence_deg!r} must be a sequence of angles in degrees"
            ) from None
        inc = tuple(_check_incidence(x) for x in inc)
        if not inc or any(b <= a for a, b in zip(inc, inc[1:])):
            raise ValueError(
                f"incidence_deg = {self.incidence_deg!r} must be non-empty and strictly increasing within [0, 90)"
            )
        set_ = lambda k, v: object.__setattr__(self, k, v)
        set_("incidence_deg", inc)
        set_("theta_edges", _edges("theta_edges", self.theta_edges, 90.0))
        set_("phi_edges", _edges("phi_edges", self.phi_edges, 180.0))
        set_("specular_cone_deg", _check_range("specular_cone_deg", self.specular_cone_deg, 0.0, 90.0, high_open=True))
        set_("theta_max_deg", _check_range("theta_max_deg", self.theta_max_deg, 0.0, 90.0, low_open=True))
        if not isinstance(self.brdf_at_normal_incidence, (bool, np.bool_)):
            raise ValueError(f"brdf_at_normal_incidence = {self.brdf_at_normal_incidence!r} must be True or False")
        set_("brdf_at_normal_incidence", bool(self.brdf_at_normal_incidence))

    @classmethod
    def from_grid(cls, grid: AngularGrid, **fields) -> Goniometer:
        """A goniometer on the bins of an existing `AngularGrid`."""
        return cls(theta_edges=tuple(grid.theta_edges), phi_edges=tuple(grid.phi_edges), **fields)

    @classmethod
    def from_points(cls, theta_deg, phi_deg, **fields) -> Goniometer:
        """A goniometer whose bins are centred on measured points: edges halfway
        between neighbouring angles, the outer edges at 0 and 90 (theta), 0 and
        180 (phi).  A measured value is then read as its bin's average."""
        edges = []
        for name, x, top in (("theta_deg", theta_deg, 90.0), ("phi_deg", phi_deg, 180.0)):
            x = np.asarray(x, dtype=float).ravel()
            if x.size < 1 or np.any(np.diff(x) <= 0) or x[0] < 0 or x[-1] > top:
                raise ValueError(f"{name}: the measured angles must increase strictly within [0, {top:g}]")
            mid = 0.5 * (x[1:] + x[:-1])
            edges.append(tuple([0.0, *mid.tolist(), top]))
        return cls(theta_edges=edges[0], phi_edges=edges[1], **fields)

    def delta_bin(self, incidence_deg: float) -> tuple[int, int]:
        """Index (theta, phi) of the bin that holds the specular direction and the
        undeviated beam (theta = incidence, phi = 0), binned as the walk bins exits."""
        t = np.asarray(self.theta_edges)
        inc = _check_incidence(incidence_deg)
        return min(max(int(np.searchsorted(t, inc, side="right")) - 1, 0), len(t) - 2), 0

    @property
    def shape(self) -> tuple[int, int]:
        """(n_theta, n_phi)."""
        return len(self.theta_edges) - 1, len(self.phi_edges) - 1

    def grid(self) -> AngularGrid:
        """The exit bins as the `AngularGrid` that `vsjax.forward` tallies on."""
        return AngularGrid(theta_edges=self.theta_edges, phi_edges=self.phi_edges)

    def bin_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres of the bins in theta (n_theta,) and phi (n_phi,), degrees."""
        t, p = np.asarray(self.theta_edges), np.asarray(self.phi_edges)
        return 0.5 * (t[:-1] + t[1:]), 0.5 * (p[:-1] + p[1:])

    def projected_solid_angle(self) -> np.ndarray:
        """Integral of cos(theta) d omega per bin, both sides together, (n_theta, n_phi), sr."""
        return np.asarray(self.grid().projected_solid_angle(), dtype=np.float64)

    def mask(self, quantity: str, incidence_deg: float) -> np.ndarray:
        """Boolean (n_theta, n_phi): True where the instrument measures `quantity`
        ("BRDF" or "BTDF") at incidence `incidence_deg` (degrees, [0, 90))."""
        return _mask(self, _check_quantity(quantity), _check_incidence(incidence_deg), False).copy()

    def cone_fraction(self, incidence_deg: float) -> np.ndarray:
        """Fraction of each bin's projected solid angle inside the specular cone,
        (n_theta, n_phi), accurate to better than 1e-5 (theta sub-sampled, phi exact)."""
        return _cone_fraction(self, _check_incidence(incidence_deg)).copy()

    def weights(
        self, quantity: str, incidence_deg: float, masked: bool = True, *, exact_cone: bool = False
    ) -> np.ndarray:
        """Quadrature weights (n_theta, n_phi), sr: the projected solid angle of
        each bin that counts (0 where unmeasured).  With `exact_cone`, the bins
        around the specular direction keep the part outside the cone instead of
        being dropped whole."""
        quantity, inc = _check_quantity(quantity), _check_incidence(incidence_deg)
        omega = self.projected_solid_angle()
        if not masked:
            return omega
        exact_cone = bool(exact_cone)
        keep = _keep(self, quantity, inc, exact_cone)
        return np.where(_mask(self, quantity, inc, exact_cone), omega * keep, 0.0)

    def integrate(
        self, f, quantity: str, incidence_deg: float, masked: bool = True, *, exact_cone: bool = False, where=None
    ):
        """Integral of f cos(theta) d omega over the measured bins (sum of f times
        the projected solid angle), over the last two axes of `f`
        (..., n_theta, n_phi).  `masked=False`: over every bin of the grid.
        `where`: an extra boolean mask (e.g. where the data have values), broadcast
        against `f`.  Returns an array of f's kind with f's leading shape."""
        return self._integrate(f, None, quantity, incidence_deg, masked, exact_cone, where)[0]

    def integrate_with_stderr(
        self, f, f_stderr, quantity: str, incidence_deg: float, masked: bool = True, *,
        exact_cone: bool = False, where=None,
    ):
        """(integral, standard error) as in `integrate`; the bins' standard errors
        `f_stderr` add in quadrature (bins taken as independent tallies)."""
        return self._integrate(f, f_stderr, quantity, incidence_deg, masked, exact_cone, where)

    def _integrate(self, f, f_stderr, quantity, incidence_deg, masked, exact_cone, where):
        w = self.weights(quantity, incidence_deg, masked, exact_cone=exact_cone)
        xp, f = _as_array(f)
        if tuple(f.shape[-2:]) != self.shape:
            raise ValueError(f"f: shape {tuple(f.shape)} must end in the grid's (n_theta, n_phi) = {self.shape}")
        lead = (1,) * (f.ndim - 2)
        keep = w > 0
        if where is not None:
            try:
                keep = np.broadcast_to(keep, f.shape) & np.broadcast_to(np.asarray(where, dtype=bool), f.shape)
            except ValueError:
                raise ValueError(f"where: shape {np.shape(where)} does not broadcast to f's {tuple(f.shape)}") from None
        else:
            keep = keep.reshape(lead + self.shape)
        w = w.reshape(lead + self.shape).astype(f.dtype)
        axes = (-2, -1)
        value = xp.sum(xp.where(keep, f, 0) * w, axis=axes)
        if f_stderr is None:
            return value, None
        xs, s = _as_array(f_stderr)
        if tuple(s.shape[-2:]) != self.shape:
            raise ValueError(f"f_stderr: shape {tuple(s.shape)} must end in the grid's (n_theta, n_phi) = {self.shape}")
        if xs is not xp:  # mixed numpy / JAX inputs: compute in the JAX namespace
            xp = xs if xp is np else xp
        sw = xp.where(keep, s, 0) * w.astype(s.dtype)
        return value, xp.sqrt(xp.sum(sw * sw, axis=axes))

    def integrals(self, estimate, incidence_deg: float, *, exact_cone: bool = False) -> dict:
        """What the goniometer reports as R and T for a model `estimate`
        (`vsjax.Estimate` computed on `self.grid()` at `incidence_deg`).

        **Returns:** dict with `R`, `R_stderr`, `T`, `T_stderr` (the BRDF/BTDF
        integrals over the measured bins, plus `R_specular`/`T_direct` where their
        bin is measured, see the module notes) and `R_solid_angle`,
        `T_solid_angle` (the projected solid angle measured, sr; pi is the whole
        hemisphere)."""
        inc = _check_incidence(incidence_deg)
        if getattr(estimate, "brdf", None) is None or getattr(estimate, "btdf", None) is None:
            raise ValueError("estimate: no angular tallies; run vsjax.forward with grid=goniometer.grid()")
        out = {}
        for key, quantity, f, s, delta in (
            ("R", "BRDF", estimate.brdf, estimate.brdf_stderr, estimate.R_specular),
            ("T", "BTDF", estimate.btdf, estimate.btdf_stderr, estimate.T_direct),
        ):
            if s is None:
                s = f * 0
            value, err = self.integrate_with_stderr(f, s, quantity, inc, exact_cone=exact_cone)
            if self.delta_measured(quantity, inc, exact_cone=exact_cone):
                value = value + delta
            out[key], out[f"{key}_stderr"] = value, err
            out[f"{key}_solid_angle"] = float(np.sum(self.weights(quantity, inc, exact_cone=exact_cone)))
        return out

    def delta_measured(self, quantity: str, incidence_deg: float, *, exact_cone: bool = False) -> bool:
        """Whether the delta function of a smooth face (the specular reflection
        for "BRDF", the direct beam for "BTDF"), at theta = incidence, phi = 0,
        falls in a measured bin (outside the cone, with `exact_cone`)."""
        quantity, inc = _check_quantity(quantity), _check_incidence(incidence_deg)
        t, p = np.asarray(self.theta_edges), np.asarray(self.phi_edges)
        if not (t[0] <= inc <= t[-1] and p[0] == 0.0):
            return False
        if not _mask(self, quantity, inc, bool(exact_cone))[self.delta_bin(inc)]:
            return False
        return not (quantity == "BRDF" and self.specular_cone_deg > 0)


@dataclasses.dataclass(frozen=True)
class IntegratingSphere:
    """An integrating sphere: integral R and T over whole hemispheres, no mask,
    the specular reflection and the direct beam included.

    - `specular_included`: False for a sphere with a specular trap (SCE mode),
      which then reports R without the mirror reflection `R_specular`.
    """

    specular_included: bool = True

    def __post_init__(self):
        if not isinstance(self.specular_included, (bool, np.bool_)):
            raise ValueError(f"specular_included = {self.specular_included!r} must be True or False")
        object.__setattr__(self, "specular_included", bool(self.specular_included))

    def values(self, estimate) -> dict:
        """dict with `R`, `R_stderr`, `T`, `T_stderr` of a model `estimate`."""
        R = estimate.R if self.specular_included else estimate.R - estimate.R_specular
        return {"R": R, "R_stderr": estimate.R_stderr, "T": estimate.T, "T_stderr": estimate.T_stderr}


def sphere_values(estimate, sphere: IntegratingSphere | None = None) -> dict:
    """What an integrating sphere reports for `estimate`: total R and T (with
    standard errors), specular reflection and direct beam included."""
    return (IntegratingSphere() if sphere is None else sphere).values(estimate)


def goniometer_integrals(
    estimate, incidence_deg: float, goniometer: Goniometer | None = None, *, exact_cone: bool = False
) -> dict:
    """`Goniometer.integrals` (default goniometer): R and T the goniometer
    reports for `estimate`, the measured part only."""
    gon = Goniometer() if goniometer is None else goniometer
    return gon.integrals(estimate, incidence_deg, exact_cone=exact_cone)


# ----------------------------------------------------------------------------
# Internals (cached: a fit calls these with the same few arguments many times)


def _as_array(f):
    ns = getattr(f, "__array_namespace__", None)
    if ns is None or isinstance(f, np.ndarray):
        xp, f = np, np.asarray(f)
    else:
        xp = ns()
        f = xp.asarray(f)
    if np.dtype(f.dtype).kind not in "fc":
        f = f.astype(np.float64)
    return xp, f


def _min_angle_deg(gon: Goniometer, inc: float) -> np.ndarray:
    """Smallest angle (degrees) between any direction of each bin and the
    specular direction (theta = inc, phi = 0), (n_theta, n_phi).

    For fixed theta the angle grows with |phi|, so the nearest point has the
    bin's lowest phi; along that phi, cos(angle) = rho cos(theta - beta), beta =
    atan2(sin(inc) cos(phi), cos(inc)), is largest at theta = beta clipped to
    the bin."""
    t = np.radians(np.asarray(gon.theta_edges))
    p0 = np.radians(np.asarray(gon.phi_edges[:-1]))
    s = math.radians(inc)
    cosp = np.cos(p0)[None, :]
    beta = np.arctan2(math.sin(s) * cosp, math.cos(s))
    th = np.clip(beta, t[:-1, None], t[1:, None])
    cosd = np.cos(th) * math.cos(s) + np.sin(th) * math.sin(s) * cosp
    return np.degrees(np.arccos(np.clip(cosd, -1.0, 1.0)))


@functools.lru_cache(maxsize=256)
def _mask(gon: Goniometer, quantity: str, inc: float, exact_cone: bool) -> np.ndarray:
    theta_c, _ = gon.bin_centres()
    m = np.broadcast_to((theta_c <= gon.theta_max_deg)[:, None], gon.shape).copy()
    if quantity == "BRDF":
        if inc == 0.0 and not gon.brdf_at_normal_incidence:
            m[:] = False
        elif gon.specular_cone_deg > 0 and not exact_cone:
            m &= _min_angle_deg(gon, inc) >= gon.specular_cone_deg - _TOUCH_DEG
    m.flags.writeable = False
    return m


def _keep(gon: Goniometer, quantity: str, inc: float, exact_cone: bool):
    """Fraction of each bin's projected solid angle that counts, within the mask."""
    if quantity == "BRDF" and exact_cone:
        return 1.0 - _cone_fraction(gon, inc)
    return 1.0


@functools.lru_cache(maxsize=256)
def _cone_fraction(gon: Goniometer, inc: float) -> np.ndarray:
    """Fraction of each bin's projected solid angle within the cone.

    With u = sin^2(theta), cos(theta) d omega = du dphi / 2, uniform in (u, phi).
    At a given theta the cone holds the azimuths |phi| <= phi_c(theta), cos phi_c =
    (cos c - cos theta cos s) / (sin theta sin s), so the azimuthal extent inside
    each bin is exact; u is sub-sampled by the midpoint rule over the part of the
    bin that the cone's theta range [s - c, s + c] covers (error ~ n^-1.5 from the
    square-root ends of phi_c)."""
    c = math.radians(gon.specular_cone_deg)
    out = np.zeros(gon.shape)
    if c == 0.0:
        out.flags.writeable = False
        return out
    s = math.radians(inc)
    t = np.radians(np.asarray(gon.theta_edges))
    p = np.radians(np.asarray(gon.phi_edges))
    lo, hi = max(0.0, s - c), min(0.5 * math.pi, s + c)
    a, b = np.maximum(t[:-1], lo), np.minimum(t[1:], hi)  # cone's theta range in each row
    rows = np.nonzero(b > a)[0]
    if rows.size:
        ua, ub = np.sin(a[rows]) ** 2, np.sin(b[rows]) ** 2
        n = _CONE_SUBSAMPLES
        x = (np.arange(n) + 0.5) / n
        u = ua[:, None] + (ub - ua)[:, None] * x[None, :]  # (rows, n)
        sin_t, cos_t = np.sqrt(u), np.sqrt(1.0 - u)
        den = sin_t * math.sin(s)
        num = math.cos(c) - cos_t * math.cos(s)
        safe = den > 1e-300
        k = np.where(safe, num / np.where(safe, den, 1.0), np.where(num <= 0, -np.inf, np.inf))
        phi_c = np.arccos(np.clip(k, -1.0, 1.0))  # 0 where none inside, pi where all
        inside = np.clip(phi_c[:, :, None], p[None, None, :-1], p[None, None, 1:]) - p[None, None, :-1]
        area = inside.sum(axis=1) * ((ub - ua) / n)[:, None]  # integral of extent du
        full = (np.sin(t[1:]) ** 2 - np.sin(t[:-1]) ** 2)[rows, None] * np.diff(p)[None, :]
        out[rows] = np.clip(area / full, 0.0, 1.0)
    out.flags.writeable = False
    return out
