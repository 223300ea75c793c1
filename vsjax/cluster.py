"""Several processes (hosts) as one set of JAX devices, through `jax.distributed`.

Every process runs the same `vsjax` command; with `--devices N` (N = all
devices of all processes) each walk's photons are shared out across them
(`_devices.py`) and the counts added, so every process holds the same result.
Process 0 prints it; the others write their files under names of their own
until the move into place (`_files.replace_atomically`), so on a shared file
system the result appears once, complete, and a rerun resumes from it.

A process joins when `VSJAX_COORDINATOR` (host:port of process 0) is set, with
`VSJAX_PROCESSES` (how many) and `VSJAX_PROCESS_ID` (0 .. N-1); on a CPU the
collectives go through gloo.  On a SLURM cluster, one task per host:

    srun --ntasks=$HOSTS bash -c 'VSJAX_COORDINATOR=$(scontrol show hostnames | head -1):47610 \\
        VSJAX_PROCESSES=$SLURM_NTASKS VSJAX_PROCESS_ID=$SLURM_PROCID vsjax forward ... --devices $DEVICES'

On one machine (and in the tests), `python -m vsjax.cluster --processes 2 --
forward ... --devices 2 --json` starts the processes, prints process 0's output
and exits with the first non-zero status.
"""

import argparse
import os
import socket
import subprocess
import sys

ENV = ("VSJAX_COORDINATOR", "VSJAX_PROCESSES", "VSJAX_PROCESS_ID")


def process_id() -> int:
    """This process's index in the cluster (0 when alone)."""
    return int(os.environ.get("VSJAX_PROCESS_ID", "0") or 0)


def join_from_environment() -> int:
    """Join the cluster the environment describes (see the module docstring),
    before JAX starts its backend; returns this process's index."""
    address = os.environ.get("VSJAX_COORDINATOR", "").strip()
    if not address:
        return 0
    try:
        count, rank = int(os.environ["VSJAX_PROCESSES"]), int(os.environ["VSJAX_PROCESS_ID"])
    except (KeyError, ValueError):
        raise ValueError(f"VSJAX_COORDINATOR = {address!r} needs VSJAX_PROCESSES (>= 1) and VSJAX_PROCESS_ID "
                         f"(0 .. VSJAX_PROCESSES - 1) as integers") from None
    if not (count >= 1 and 0 <= rank < count):
        raise ValueError(f"VSJAX_PROCESS_ID = {rank} must be within [0, VSJAX_PROCESSES - 1 = {count - 1}]")
    import jax

    # the collectives' library reports its connections on file descriptor 1:
    # send that to stderr, so stdout keeps only vsjax's output (`--json`)
    sys.stdout.flush()
    sys.stdout = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU devices of other processes
    jax.distributed.initialize(coordinator_address=address, num_processes=count, process_id=rank)
    return rank


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def launch(argv: list[str], processes: int, timeout: float | None = None) -> subprocess.CompletedProcess:
    """`vsjax ARGV` in `processes` local processes joined as one cluster;
    returns process 0's completed process (its stdout, its stderr) with the
    first non-zero exit status of all, if any."""
    port = _free_port()
    procs = []
    for rank in range(processes):
        env = {**os.environ, "VSJAX_COORDINATOR": f"localhost:{port}", "VSJAX_PROCESSES": str(processes),
               "VSJAX_PROCESS_ID": str(rank)}
        out = subprocess.PIPE if rank == 0 else subprocess.DEVNULL
        procs.append(subprocess.Popen([sys.executable, "-m", "vsjax.cli", *argv], env=env, stdout=out,
                                      stderr=subprocess.PIPE if rank == 0 else None, text=True))
    stdout, stderr = procs[0].communicate(timeout=timeout)
    codes = [procs[0].returncode] + [p.wait(timeout=timeout) for p in procs[1:]]
    status = next((c for c in codes if c != 0), 0)
    return subprocess.CompletedProcess(procs[0].args, status, stdout, stderr)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m vsjax.cluster",
                                description="run one vsjax command in several local processes joined by jax.distributed")
    p.add_argument("--processes", type=int, default=2, help="processes to start (>= 1)")
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- then the vsjax command and its options")
    args = p.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if args.processes < 1 or not command:
        p.error("give --processes >= 1 and a vsjax command after --")
    done = launch(command, args.processes)
    sys.stdout.write(done.stdout or "")
    sys.stderr.write(done.stderr or "")
    return done.returncode


if __name__ == "__main__":
    sys.exit(main())
