#!/usr/bin/env bash
# One command for the day a GPU is at hand: the CUDA tests, then every benchmark on cuda, then a summary.
#
#   bash benchmarks/gpu_check.sh [OUT_DIR]        # default OUT_DIR: gpu-check-<date>
#
# Needs an installed warpshape (pip install -e ".[dev]") with a CUDA build of torch. Each step's output
# goes to OUT_DIR/<step>.log; the summary at the end lists what passed, what failed and the key lines of
# each benchmark. A failing step does not stop the others. About 5-10 minutes on one H100.
set -uo pipefail
cd "$(dirname "$0")/.."
out="${1:-gpu-check-$(date +%Y%m%d-%H%M%S)}"
mkdir -p "$out"
declare -A status

step() {  # step NAME COMMAND...
    local name="$1"; shift
    echo "== $name: $*"
    local t0=$SECONDS
    if "$@" >"$out/$name.log" 2>&1; then status[$name]="ok ($((SECONDS - t0)) s)"; else status[$name]="FAILED rc=$? ($((SECONDS - t0)) s)"; fi
    echo "   ${status[$name]}"
}

python - >"$out/device.log" 2>&1 <<'PY'
import torch, warp as wp
wp.init()
print("torch", torch.__version__, "cuda", torch.version.cuda, "device", torch.cuda.get_device_name(0) if torch.cuda.is_available() else None)
print("warp", wp.__version__, [str(d) for d in wp.get_cuda_devices()])
PY
cat "$out/device.log"
if ! python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    echo "no CUDA device visible to torch: nothing to check"; exit 1
fi

step tests_cuda     python -m pytest -q -m cuda tests -rs
step tests_kernels  python -m pytest -q tests/test_kernels.py tests/test_arap.py tests/test_ops.py
step bench_arap     python benchmarks/bench_arap.py --device cuda --skip-slow
step bench_spiral   python benchmarks/bench_spiral.py --device cuda
step bench_scaling  python benchmarks/bench_scaling.py --device cuda
step bench_train    python benchmarks/bench_train_step.py --device cuda --json "$out/train_step.json"
step bench_train_small python benchmarks/bench_train_step.py --device cuda --batch 8 --vertices 2500
step profile        warpshape-profile --device cuda --batch-size 32 --train-step --json "$out/profile.json"

echo
echo "== summary ($out)"
for name in "${!status[@]}"; do printf '  %-18s %s\n' "$name" "${status[$name]}"; done | sort
echo
for name in tests_cuda tests_kernels; do echo "-- $name"; tail -n 3 "$out/$name.log"; done
echo "-- bench_arap (ms/mesh)"; grep -E "^(warpshape|numpy)" "$out/bench_arap.log" | head -8
echo "-- bench_spiral"; grep -E "x|ms" "$out/bench_spiral.log" | tail -n 20
echo "-- bench_train_step"; tail -n 8 "$out/bench_train.log"; tail -n 8 "$out/bench_train_small.log"
