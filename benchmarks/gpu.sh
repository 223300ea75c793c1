#!/usr/bin/env bash
# The forward and fit benchmarks on a GPU machine: installs JAX's CUDA build
# into a virtual environment of its own beside the checkout, checks that JAX
# sees the GPU, runs the benchmarks, and leaves their JSON in
# benchmarks/results/gpu/ (copy the figures into the README's tables).
#
#     bash benchmarks/gpu.sh            # forward (quick grid) and fit benchmarks
#     bash benchmarks/gpu.sh --full     # the forward benchmark's full grid
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${VSJAX_GPU_VENV:-.venv-gpu}
out=benchmarks/results/gpu
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install -q -e . "jax[cuda12]"
"$venv/bin/python" - <<'PY'
import jax
devices = jax.devices()
print("JAX devices:", devices)
if devices[0].platform != "gpu":
    raise SystemExit("no GPU visible to JAX: check the driver (nvidia-smi) and the CUDA build")
PY
mkdir -p "$out"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" || true
quick=--quick
[ "${1:-}" = "--full" ] && quick=
"$venv/bin/python" benchmarks/forward.py $quick --out "$out/forward.json" | tee "$out/forward.txt"
"$venv/bin/python" benchmarks/forward.py --variants --out "$out/scene_variants.json" | tee "$out/scene_variants.txt"
"$venv/bin/python" benchmarks/forward.py --devices --out "$out/devices.json" | tee "$out/devices.txt"
"$venv/bin/python" benchmarks/fit.py --out "$out/fit.json" | tee "$out/fit.txt"
echo "results in $out"
