"""Counter-based uniforms: common random numbers without stored arrays.

Every uniform of every walk is a pure function of (key, photon index, step index,
purpose).  Nothing is stored: a lane that starts photon ``i`` derives its photon
seed from ``(key, i)``, and each step of that photon hashes ``(step, purpose)``
against it.  The same key therefore gives the same walk for photon ``i`` whatever
the parameters, the lane it runs in, or the order in which photons finish.

NOTE: the mixing function is Wellons' "lowbias32" 32-bit integer hash (two
xorshift-multiply rounds, bias about 0.17 on his avalanche measure).  One round
applied to sequential counters is *not* enough: it biased a slab's R by tens of
standard errors in a probe.  Each draw here hashes twice (counter, then counter
hash xor photon seed), and the photon seed itself is hashed twice from the key,
so neighbouring photons and neighbouring steps share no low-order structure.
Within a step the purposes (free path, scattering cosine, azimuth, face choice)
take successive words of one hash chain.  ``tests/test_rng.py`` checks uniformity, independence of neighbouring streams,
and that a slab estimate agrees with one driven by JAX's threefry generator.
"""

import jax
import jax.numpy as jnp
from jax import Array

_M1 = 0x7FEB352D
_M2 = 0x846CA68B
_GOLDEN = 0x9E3779B9  # odd constant that spreads counters over all 32 bits


def hash32(x: Array) -> Array:
    """Mix a uint32 array (lowbias32); a bijection on 32-bit integers."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(_M1)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(_M2)
    return x ^ (x >> 16)


def key_word(key: Array) -> Array:
    """Fold a JAX PRNG key (new-style or raw uint32[2]) into one uint32 word."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    words = jnp.ravel(key).astype(jnp.uint32)
    return hash32(words[0] ^ hash32(words[-1] + jnp.uint32(_GOLDEN)))


def photon_seed(word: Array, photon: Array) -> Array:
    """Seed of photon ``photon`` (int array) under the key word ``word``."""
    return hash32(hash32(photon.astype(jnp.uint32) ^ word) + word)


def _to_unit(x: Array, dtype) -> Array:
    """uint32 -> uniform in (0, 1), centred in its cell so 0 and 1 never occur."""
    if jnp.dtype(dtype) == jnp.float32:
        return ((x >> 8).astype(jnp.float32) + 0.5) * jnp.float32(2.0**-24)
    return (x.astype(jnp.float64) + 0.5) * jnp.float64(2.0**-32)


def uniforms(seed: Array, step: Array, count: int, dtype) -> tuple[Array, ...]:
    """``count`` uniforms in (0, 1) for one step of the photons ``seed``.

    The first word hashes the step counter, then the photon seed (two rounds);
    each further word is one more round of the previous word, which is already
    well mixed, so neighbouring purposes stay independent at a third of the cost.
    float32 uses the top 24 bits, float64 all 32: the smallest value is 2**-25
    (float32) or 2**-33, so an exponential free path is capped at 17 (23) mean
    free paths, a truncation of probability 3e-8 (1e-10).
    """
    x = hash32(hash32(step.astype(jnp.uint32) * jnp.uint32(_GOLDEN)) ^ seed)
    out = [_to_unit(x, dtype)]
    for _ in range(count - 1):
        x = hash32(x + jnp.uint32(_GOLDEN))
        out.append(_to_unit(x, dtype))
    return tuple(out)


def threefry_uniforms(key: Array, photon: Array, step: Array, count: int, dtype) -> tuple[Array, ...]:
    """The same protocol from JAX's threefry generator (fold_in by photon, then
    step): slower, and independent of the hash above, so the two cross-check."""

    def one(p, s):
        k = jax.random.fold_in(jax.random.fold_in(key, p), s)
        return jax.random.uniform(k, (count,), dtype=dtype, minval=jnp.finfo(dtype).tiny)

    u = jax.vmap(one)(jnp.ravel(photon), jnp.ravel(step))
    return tuple(u[:, i].reshape(photon.shape) for i in range(count))
