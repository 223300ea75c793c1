"""A persistent cache of compiled walks, so each machine compiles a scene once.

Why: compiling the walks of a scene costs 5-15 s per variant on a CPU (rough
faces, angular tallies), often more than the walks of a quick run, and every
`vsjax` process would pay it again: a resumed fit, each command of a script.
Measured (bundled PMMA, rough faces, 1e3 photons): first evaluation 5.3 s
without the cache, 1.4 s from it, the results bitwise the same (the cached
program is the one XLA compiled).

Opt-in: set `VSJAX_CACHE_DIR` to a folder (a `JAX_COMPILATION_CACHE_DIR`
the user has set wins).  The crashes that once made it suspect (test workers
dying while compiling rough-face walks) came from the memory-map limit below,
not from the cache; it stays opt-in because a shared cache folder is a
machine-wide choice.
"""

import os

# Every program gets a file, the small ones too: a vsjax process compiles
# some 800 small programs (array operations outside the walks, the sampler's
# steps) beside its walks, and with only those over 0.5 s cached a resumed demo
# job still spent about 25 s compiling them (measured, the kill-and-resume
# job of tests/test_kill_resume.py on a slowed 2-core machine: 56-60 s warm
# with 0.5 s, 31-36 s with every program cached; 836 files, 4.2 MB).
MIN_COMPILE_S = 0.0
# NOTE: no size limit.  With one, JAX's cache lists and stats every entry at
# each write (jax/_src/lru_cache.py), quadratic in the entries: thousands of
# small ones would cost more than they save.  The folder grows by a few MB per
# new scene; deleting it is safe.
MAX_BYTES = -1


def default_cache_dir() -> str | None:
    path = os.environ.get("VSJAX_CACHE_DIR", "")
    return None if path.strip().lower() in ("", "off", "none", "0") else path


def enable_compile_cache(path: str | None = None) -> str | None:
    """Point JAX's persistent compilation cache at `path` (default
    `default_cache_dir()`); returns the folder in use, or None when off.
    A folder that cannot be created leaves the cache off (compiling still works)."""
    import jax

    if jax.config.values.get("jax_compilation_cache_dir"):
        _write_entries_whole(jax.config.values["jax_compilation_cache_dir"])
        return jax.config.values["jax_compilation_cache_dir"]
    path = default_cache_dir() if path is None else path
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    _write_entries_whole(path)
    return path


# NOTE: JAX writes a cache entry in place (`lru_cache.LRUCache.put`, jax
# 0.10), and writes none where a file of that name exists.  A process killed
# while writing leaves a truncated entry, and every later run then warns
# ("Error reading persistent compilation cache entry ... truncated stream")
# and compiles that program again, for good (measured: a truncated entry
# stays so over further runs).  vsjax's jobs are meant to be killed and
# resumed, so its cache writes each entry to a file of its own and renames it
# into place, and rewrites an entry that a compile found unreadable.
STRAY_S = 3600.0  # a temporary entry this old is a killed writer's, not a live one


def _write_entries_whole(path: str) -> None:
    """Caches made from now on write their entries whole (see the note above);
    removes the stray partial entries of killed writers.  JAX's cache class is
    internal: where it is not as expected, nothing is changed."""
    import threading
    import time

    from jax._src import compilation_cache, lru_cache

    base = getattr(compilation_cache, "LRUCache", None)
    suffix = getattr(lru_cache, "_CACHE_SUFFIX", None)
    if base is None or suffix is None:
        return
    if not getattr(base, "_vsjax_whole", False):

        class WholeEntries(base):
            _vsjax_whole = True

            def put(self, key: str, value: bytes) -> None:
                if getattr(self, "eviction_enabled", True) or not key:  # the size-limited cache keeps JAX's own
                    return super().put(key, value)
                # JAX puts after a compile, so an entry already there is
                # unreadable (or another process's copy of the same program)
                target = self.path / f"{key}{suffix}"
                partial = target.with_name(f"{target.name}.tmp{os.getpid()}-{threading.get_ident()}")
                partial.write_bytes(value)
                os.replace(partial, target)

        compilation_cache.LRUCache = WholeEntries
    now = time.time()
    try:
        for entry in os.scandir(path):
            if ".tmp" in entry.name and now - entry.stat().st_mtime > STRAY_S:
                os.remove(entry.path)
    except OSError:
        pass


# Each compiled program keeps its machine code in memory maps of its own (about
# a thousand for a rough-face walk on the CPU), and Linux refuses more than
# vm.max_map_count (65530 by default) per process: past it XLA's next compile
# dies with a segmentation fault or an abort, no message.  A long-lived process
# that compiles many scenes (a notebook, the test suite) gets there after ~60
# rough-face scenes; dropping JAX's caches frees the maps (measured: 1655 maps
# after one rough walk, 782 after clearing).
MAP_SHARE = 0.6  # of the limit, leaving room for the programs of one scene


def _map_count() -> tuple[int, int]:
    """(memory maps of this process, the kernel's limit); (0, 0) off Linux."""
    try:
        with open("/proc/self/maps", "rb") as f:
            count = f.read().count(b"\n")
        with open("/proc/sys/vm/max_map_count") as f:
            return count, int(f.read())
    except (OSError, ValueError):
        return 0, 0


def make_room_for_programs(share: float = MAP_SHARE, warn: bool = True) -> bool:
    """Drop JAX's compiled programs when this process's memory maps pass `share`
    of the kernel's limit (they recompile on their next call); True if it did.
    Called before a new scene compiles; cheap (one read of /proc/self/maps)."""
    count, limit = _map_count()
    if not limit or count < share * limit:
        return False
    import gc
    import warnings

    import jax

    jax.clear_caches()
    gc.collect()
    if warn:
        warnings.warn(
            f"this process held {count} memory maps of compiled programs (the kernel allows {limit}); "
            f"vsjax dropped JAX's compiled programs (now {_map_count()[0]} maps), so the next calls recompile",
            RuntimeWarning, stacklevel=3,
        )
    return True
