"""Compiled programs and the kernel's memory-map limit (vsjax._cache)."""

import os

import jax
import jax.numpy as jnp
import pytest

from vsjax import _cache

linux = pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="needs /proc (Linux)")


@linux
def test_dropping_compiled_programs_frees_their_memory_maps():
    before, limit = _cache._map_count()
    assert limit > 0
    for k in range(20):  # distinct programs, each with maps of its own
        jax.jit(lambda x, k=k: jnp.cumsum(jnp.sin(x * k)) + jnp.sort(x))(jnp.ones(50 + k)).block_until_ready()
    grown, _ = _cache._map_count()
    assert grown > before + 20
    with pytest.warns(RuntimeWarning, match="memory maps"):
        assert _cache.make_room_for_programs(share=0.0)
    after, _ = _cache._map_count()
    assert after < grown - 20


def test_programs_are_kept_below_the_share(monkeypatch):
    monkeypatch.setattr(_cache, "_map_count", lambda: (1000, 65530))
    assert not _cache.make_room_for_programs()
    cleared = []
    monkeypatch.setattr(jax, "clear_caches", lambda: cleared.append(1))
    monkeypatch.setattr(_cache, "_map_count", lambda: (50_000, 65530))
    with pytest.warns(RuntimeWarning, match="50000 memory maps"):
        assert _cache.make_room_for_programs()
    assert cleared == [1]
    monkeypatch.setattr(_cache, "_map_count", lambda: (0, 0))  # no /proc: nothing to do
    assert not _cache.make_room_for_programs(share=0.0)
