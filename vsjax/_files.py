"""Result files that are never left half-written, and output folders checked
before any work.

Every result file is written beside its final name and moved there with
`os.replace` (atomic on one file system): a run killed at any moment leaves
either the previous complete file or the new complete one, never a truncated
one; at worst a stray `*.tmp*` file, which the next run overwrites.  The
processes of a cluster (`vsjax.cluster`) write the same files under temporary
names of their own, so on a shared file system they never write into one file.
"""

import os
import shutil


def replace_atomically(path: str, write, suffix: str = ".tmp") -> None:
    """`write(tmp)` writes the file to a temporary name; then it becomes `path`.
    `suffix` keeps an extension that a writer insists on (np.savez adds .npz)."""
    rank = os.environ.get("VSJAX_PROCESS_ID", "0").strip() or "0"
    tmp = f"{path}{suffix}" if rank == "0" else f"{path}.rank{rank}{suffix}"
    write(tmp)
    os.replace(tmp, path)


def save_figure(fig, path: str, dpi: int = 110) -> None:
    fmt = os.path.splitext(path)[1].lstrip(".") or "png"  # the temporary name hides the extension
    replace_atomically(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt))


def up_to_date(paths, sources) -> bool:
    """Whether every file of `paths` exists and was written after every
    existing file of `sources`: a resumed job does not draw again what it drew
    from the same results."""
    try:
        made = min(os.stat(p).st_mtime_ns for p in paths)
    except FileNotFoundError:
        return False
    return all(made > os.stat(s).st_mtime_ns for s in sources if os.path.exists(s))


def write_text(path: str, text: str) -> None:
    def write(tmp):
        with open(tmp, "w") as f:
            f.write(text)

    replace_atomically(path, write)


def check_output(path: str, field: str, need_mib: float, folder: bool = True) -> None:
    """Raise ValueError naming `field` unless `path` (a folder, or a file when
    `folder` is False) can be created and written, with `need_mib` MiB free."""
    where = path if folder else (os.path.dirname(os.path.abspath(path)) or ".")
    try:
        os.makedirs(where, exist_ok=True)
    except OSError as err:
        raise ValueError(f"{field} = {path}: cannot create the folder {where} ({err.strerror})") from None
    probe = os.path.join(where, f".vsjax-write-test-{os.getpid()}")
    try:
        with open(probe, "wb") as f:
            f.write(b"\0" * 4096)
            f.flush()
            os.fsync(f.fileno())
    except OSError as err:
        raise ValueError(f"{field} = {path}: cannot write there ({err.strerror})") from None
    finally:
        if os.path.exists(probe):
            os.remove(probe)
    free = shutil.disk_usage(where).free / 2**20
    if free < need_mib:
        raise ValueError(f"{field} = {path}: {free:.0f} MiB free there, the results need about {need_mib:.0f} MiB")
