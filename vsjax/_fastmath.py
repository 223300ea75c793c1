"""Vectorisable replacements for functions that XLA's CPU backend evaluates slowly.

NOTE: jnp.cos and jnp.sin are not vectorised on the CPU (about 5 times slower
than jnp.log there, as much as the rest of a walk step); reduced to |x| <= pi/2,
a Taylor polynomial is exact to rounding and several times faster.
"""

import math

import jax.numpy as jnp


def _sin_half_pi(x):
    """sin(x) for |x| <= pi/2: Taylor polynomial in Horner form, truncation error
    below 7e-10 (float32, to x^13) and 1.3e-16 (float64, to x^19)."""
    x2 = x * x
    p = jnp.ones_like(x)
    for k in range(6 if x.dtype == jnp.float32 else 9, 0, -1):
        p = 1 - x2 / ((2 * k) * (2 * k + 1)) * p
    return x * p


def cos_2pi(u):
    """cos(2 pi u) for u in [0, 1], as -sin(2 pi (1/4 - |u - 1/2|))."""
    return -_sin_half_pi((2 * math.pi) * (0.25 - jnp.abs(u - 0.5)))


def sin_2pi(u):
    """sin(2 pi u) for u in [0, 1], as cos(2 pi (u - 1/4)) wrapped into [0, 1]."""
    v = u - 0.25
    return cos_2pi(jnp.where(v < 0, v + 1, v))
