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


def test_a_truncated_cache_entry_is_written_whole_again():
    """A process killed while JAX writes a compiled program leaves a truncated
    entry; JAX alone would warn and recompile it in every later run.  With the
    cache vsjax turns on, the next compile writes it whole (renamed into place)."""
    import glob
    import uuid
    import warnings

    folder = jax.config.values.get("jax_compilation_cache_dir")
    if not folder:
        pytest.skip("the compilation cache is off in this run (VSJAX_CACHE_DIR)")
    scale = 1 + uuid.uuid4().int % 10**6 / 10**7  # a program of its own in this cache

    def whole_entry_probe(x):
        return jnp.cumsum(jnp.sin(x * scale))

    def run():
        return jax.jit(whole_entry_probe)(jnp.ones(7)).block_until_ready()

    first = run()
    (entry,) = glob.glob(os.path.join(folder, "jit_whole_entry_probe-*-cache"))
    size = os.path.getsize(entry)
    with open(entry, "r+b") as f:
        f.truncate(size // 3)
    jax.clear_caches()
    with pytest.warns(UserWarning, match="persistent compilation cache"):
        again = run()  # read fails: compiled anew, and now written whole
    assert os.path.getsize(entry) > size // 3
    jax.clear_caches()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        third = run()  # read back from the repaired entry
    assert float(first[-1]) == float(again[-1]) == float(third[-1])
    assert not glob.glob(entry + ".tmp*")


def test_stray_partial_entries_of_killed_writers_are_removed(tmp_path):
    old, fresh, entry = (tmp_path / n for n in ("a-cache.tmp11-1", "b-cache.tmp12-1", "c-cache"))
    for p in (old, fresh, entry):
        p.write_bytes(b"x")
    hours_ago = os.path.getmtime(old) - 2 * _cache.STRAY_S
    os.utime(old, (hours_ago, hours_ago))
    os.utime(entry, (hours_ago, hours_ago))
    _cache._write_entries_whole(str(tmp_path))
    assert not old.exists() and fresh.exists() and entry.exists()  # a live writer's file and the entries stay
