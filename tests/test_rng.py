"""Quality of the counter-hash random streams (vsjax._rng)."""

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from vsjax import _rng

N = 200_000
ALPHA = 1e-4  # per-test false-alarm probability (before Bonferroni)


def _draws(dtype=jnp.float64, count=4, photons=N, step=3, key=0):
    word = _rng.key_word(jax.random.key(key))
    seed = _rng.photon_seed(word, jnp.arange(photons, dtype=jnp.int32))
    return np.stack([np.asarray(u) for u in _rng.uniforms(seed, jnp.full(photons, step), count, dtype)])


def test_hash_is_a_bijection_on_a_sample():
    """Distinct inputs give distinct outputs (lowbias32 is invertible)."""
    x = np.asarray(_rng.hash32(jnp.arange(1_000_000, dtype=jnp.uint32)))
    assert np.unique(x).size == x.size


def test_uniforms_inside_open_interval():
    for dtype in (jnp.float32, jnp.float64):
        u = _draws(dtype)
        assert u.dtype == dtype and u.min() > 0 and u.max() < 1


def test_uniform_distribution_chi_square():
    """Each purpose's uniforms (across photons) pass a 100-bin chi-square test."""
    u = _draws()
    tests = len(u)
    for row in u:
        counts = np.histogram(row, bins=100, range=(0, 1))[0]
        assert stats.chisquare(counts).pvalue > ALPHA / tests


def test_neighbouring_streams_uncorrelated():
    """Neighbouring photons, steps and purposes are uncorrelated: |r| within 5/sqrt(N)."""
    u = _draws()
    v = _draws(step=4)
    limit = 5 / np.sqrt(N)
    pairs = [(u[0][:-1], u[0][1:]), (u[0], v[0]), (u[0], u[1]), (u[1], u[2]), (u[2], u[3])]
    for a, b in pairs:
        assert abs(np.corrcoef(a, b)[0, 1]) < limit


def test_pairs_uniform_in_the_square():
    """Successive purposes fill the unit square evenly (2-D chi-square, 20 x 20)."""
    u = _draws()
    counts = np.histogram2d(u[0], u[1], bins=20, range=[[0, 1], [0, 1]])[0].ravel()
    assert stats.chisquare(counts).pvalue > ALPHA


def test_keys_give_different_streams():
    words = np.asarray([int(_rng.key_word(jax.random.key(k))) for k in range(200)])
    assert np.unique(words).size == words.size
    a, b = _draws(key=1), _draws(key=2)
    assert abs(np.corrcoef(a[0], b[0])[0, 1]) < 5 / np.sqrt(N)


def test_same_key_same_numbers():
    np.testing.assert_array_equal(_draws(key=7), _draws(key=7))


def test_threefry_stream_is_uniform():
    """The cross-check generator follows the same protocol and is uniform."""
    key = jax.random.key(0)
    photons = jnp.arange(20_000, dtype=jnp.int32)
    u = _rng.threefry_uniforms(key, photons, jnp.ones_like(photons), 2, jnp.float64)
    assert stats.kstest(np.asarray(u[0]), "uniform").pvalue > ALPHA
