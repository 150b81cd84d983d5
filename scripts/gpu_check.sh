#!/usr/bin/env bash
# The GPU check: the tiny presets, the full-size source path (tiny random SVD and SmolVLM
# directories), data-parallel training and `bench policy`, all on CUDA, in under five minutes.
#
#   bash scripts/gpu_check.sh [OUT]            # default OUT = runs/gpu_check; log: OUT/gpu_check.log
#   DEVICE=cpu bash scripts/gpu_check.sh OUT   # the same steps on the CPU (how the script is tested
#                                              # on machines without a GPU; slower, ~10 min on 2 cores)
#
# Needs the venv of scripts/setup.sh with a CUDA build of torch (docs/GPU.md, "Setup with your own torch").
# Send OUT/gpu_check.log with a report: it holds the GPU's name, torch's CUDA version and every
# number printed. Nothing is downloaded; no step needs real SVD or VLM weights.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DEVICE=${DEVICE:-cuda}
OUT=${1:-runs/gpu_check}
mkdir -p "$OUT"
exec > >(tee "$OUT/gpu_check.log") 2>&1
export MUJOCO_GL=${MUJOCO_GL:-egl} HF_HUB_OFFLINE=1 TRIVLA_PROGRESS=0
T="$PY -m trivla_min.cli"
t0=$SECONDS
step() { echo; echo "== [$((SECONDS - t0)) s] $*"; }

step "environment"
DEVICE=$DEVICE $PY - <<'EOF'
import os, platform, sys
import torch
dev = os.environ["DEVICE"]
print(f"python {platform.python_version()}, torch {torch.__version__}, CUDA build {torch.version.cuda}, "
      f"cuDNN {torch.backends.cudnn.version() if torch.cuda.is_available() else None}")
if dev.startswith("cuda"):
    if not torch.cuda.is_available():
        sys.exit("error: torch sees no CUDA GPU; install a CUDA build of torch (docs/GPU.md, 'Setup with your own torch')")
    for i in range(torch.cuda.device_count()):
        p = torch.cuda.get_device_properties(i)
        print(f"GPU {i}: {p.name}, {p.total_memory / 2**30:.1f} GiB, capability {p.major}.{p.minor}, "
              f"bf16 {torch.cuda.is_bf16_supported()}")
EOF
NGPU=$($PY -c "import torch; print(torch.cuda.device_count() if '$DEVICE'.startswith('cuda') else 0)")

step "device and data-parallel tests (the CUDA test runs when a GPU is present)"
$PY -m pytest -q -p no:cacheprovider tests/test_device.py tests/test_distributed.py -x

step "a tiny dataset: 2 tasks x 2 scripted episodes"
$T make-demos --tasks reach,button-press-topdown --episodes-per-task 2 --out "$OUT/data" --workers 2

step "tiny policy on $DEVICE: float32, then bfloat16 autocast"
$T train-policy --data "$OUT/data" --preset tiny --out "$OUT/policy_fp32" --device "$DEVICE"
$T train-policy --data "$OUT/data" --preset tiny --out "$OUT/policy_bf16" --device "$DEVICE" --dtype bfloat16

step "full-size source path: tiny random SVD (diffusers) and SmolVLM (transformers) directories"
$PY -c "
from trivla_min.system3.video_diffusers import save_tiny_random as svd
from trivla_min.system2.vlm_hf import save_tiny_random as vlm
svd('$OUT/hf/svd'); vlm('$OUT/hf/smolvlm')"
$T train-policy --data "$OUT/data" --preset tiny --variant s2s3 --out "$OUT/policy_hf" --steps 10 \
    --video "$OUT/hf/svd" --vlm "$OUT/hf/smolvlm" --source-option video.feature_size=4 \
    --source-option video.resolution=32 \
    --device "$DEVICE" --dtype bfloat16
$T eval --ckpt "$OUT/policy_hf" --tasks reach --episodes-per-task 2 --max-steps 50 --workers 1 \
    --device "$DEVICE" --dtype bfloat16 --out "$OUT/eval_hf"

if [ "$NGPU" -ge 2 ]; then
    step "data parallel: torchrun on 2 GPUs (NCCL) vs the same run on one"
    $PY -m torch.distributed.run --standalone --nproc_per_node 2 -m trivla_min.system1.train \
        --data "$OUT/data" --preset tiny --out "$OUT/policy_ddp2" --device cuda
    $PY - <<EOF
from trivla_min.system1.checkpoint import policy_from_checkpoint
a, b = (policy_from_checkpoint("$OUT/" + r).state_dict() for r in ("policy_fp32", "policy_ddp2"))
print("max |w_1gpu - w_2gpu| =", max(float((a[k] - b[k]).abs().max()) for k in a if a[k].is_floating_point()))
EOF
else
    step "data parallel on GPUs skipped: $NGPU GPU(s) (the gloo test above ran 2 CPU processes)"
fi

step "bench policy on $DEVICE (cpu preset, random weights), float32 then bfloat16"
$PY -m trivla_min.bench policy --device "$DEVICE" --threads 1 --n 30
$PY -m trivla_min.bench policy --device "$DEVICE" --dtype bfloat16 --threads 1 --n 30

step "the same benchmark on this machine's CPU, one thread, for comparison"
$PY -m trivla_min.bench policy --device cpu --threads 1 --n 10 --variants policy_only,s2s3

step "done in $((SECONDS - t0)) s; log in $OUT/gpu_check.log"
