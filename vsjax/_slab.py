"""The scene: the plate (`Slab`) and what fills it (`Medium`), numbers only.

Fitted numbers are arrays (so new values never recompile); the face types and the
phase-function type are static and decide what the walk compiles.  Units (design
conventions): lengths in mm, angles in degrees at the API, cosines inside.

`check_*` functions refuse bad values with a ValueError that names the field and
its allowed range.  They run at the API boundary on concrete values; inside a
traced computation they are skipped (the caller has already checked).
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._interface import AbstractFace, Smooth
from ._phase import AbstractPhase, GeneralizedHG, HenyeyGreenstein


def _concrete(x) -> np.ndarray | None:
    if isinstance(x, jax.core.Tracer):
        return None
    return np.asarray(x, dtype=float)


def check_range(name: str, x, low=-math.inf, high=math.inf, low_open=False, high_open=False):
    """Raise ValueError unless every value of ``x`` is finite and within the range."""
    v = _concrete(x)
    if v is None:
        return
    lo_ok = v > low if low_open else v >= low
    hi_ok = v < high if high_open else v <= high
    if not np.all(np.isfinite(v) & lo_ok & hi_ok):
        bad = v[~(np.isfinite(v) & lo_ok & hi_ok)].ravel()[0]
        lo = f"{'(' if low_open or low == -math.inf else '['}{low:g}"
        hi = f"{high:g}{')' if high_open or high == math.inf else ']'}"
        raise ValueError(f"{name} = {bad:g} is outside the allowed range {lo}, {hi}")


def check_count(name: str, x: int, low: int = 1):
    if not isinstance(x, (int, np.integer)) or isinstance(x, bool) or x < low:
        raise ValueError(f"{name} = {x!r} must be an integer >= {low}")


class Slab(eqx.Module):
    """A flat plate 0 <= z <= h of host index n between two faces, in air."""

    h: Array = eqx.field(converter=jnp.asarray)
    n: Array = eqx.field(converter=jnp.asarray)
    front: AbstractFace = Smooth()
    back: AbstractFace = Smooth()

    def __check_init__(self):
        check_range("thickness", self.h, 0, low_open=True)
        check_range("n", self.n, 1)
        for name, face in (("front", self.front), ("back", self.back)):
            if not isinstance(face, AbstractFace):
                raise ValueError(f"{name} must be a face (e.g. Smooth()), got {face!r}")


Slab.__init__.__doc__ = """**Arguments:**

- `h`: thickness, mm, > 0.
- `n`: host refractive index, >= 1 (the outside is air, n = 1).
- `front`, `back`: the faces at z = 0 (lit) and z = h; `Smooth()` by default.
"""


class Medium(eqx.Module):
    """The volume: mean free path, absorption probability, phase function."""

    mu: Array = eqx.field(converter=jnp.asarray)
    kappa: Array = eqx.field(converter=jnp.asarray)
    phase: AbstractPhase

    def __check_init__(self):
        check_range("mu", self.mu, 0, low_open=True)
        check_range("kappa", self.kappa, 0, 1)
        if not isinstance(self.phase, AbstractPhase):
            raise ValueError(f"phase must be a phase function, got {self.phase!r}")
        if isinstance(self.phase, (HenyeyGreenstein, GeneralizedHG)):
            check_range("g", self.phase.g, -1, 1, low_open=True, high_open=True)
        if isinstance(self.phase, GeneralizedHG):
            check_range("gamma", self.phase.gamma, 0, low_open=True)

    @property
    def mu_s(self) -> Array:
        """Scattering coefficient, 1/mm."""
        return (1 - self.kappa) / self.mu

    @property
    def mu_a(self) -> Array:
        """Absorption coefficient, 1/mm."""
        return self.kappa / self.mu

    @property
    def albedo(self) -> Array:
        return 1 - self.kappa


Medium.__init__.__doc__ = """**Arguments:**

- `mu`: mean free path between interactions, mm, > 0 (extinction 1/mu).
- `kappa`: probability that an interaction absorbs, in [0, 1] (1 - albedo).
- `phase`: the phase function (`Isotropic`, `HenyeyGreenstein`, `GeneralizedHG`).
"""
