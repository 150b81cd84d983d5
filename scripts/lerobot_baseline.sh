#!/usr/bin/env bash
# LeRobot baseline: LeRobot in an environment of its own, reading our export, training ACT on it.
#
#   bash scripts/lerobot_baseline.sh setup            # create the env (Python 3.12, lerobot 0.6.1)
#   bash scripts/lerobot_baseline.sh check DATA_LR [DATA]  # LeRobot reads an export [vs its source]
#   bash scripts/lerobot_baseline.sh train DATA_LR [OUT]   # ACT on the export (resumes when rerun)
#   bash scripts/lerobot_baseline.sh eval [MODEL] [NAME]   # our evaluator, held-out scenes, a record
#   bash scripts/lerobot_baseline.sh bench [MODEL]         # chunk latency p50/p90, one thread
#
# Why a separate env: lerobot 0.6.1 needs Python >= 3.12 and torch < 2.12 (with torchvision);
# this project's venv is Python 3.11 with torch 2.13 (CPU). PyPI's torch 2.11 for Linux is the
# CUDA 13 build, so the env pulls the CUDA libraries (nvidia-*) even on a CPU-only machine; no
# CPU build of torch for Python 3.12 is reachable here. docs/LEROBOT.md records what it took.
#
# Environment variables: LEROBOT_ENV (default ~/.cache/trivla-min/lerobot-env), PYTHON312
# (default: pyenv's 3.12, else python3.12 on PATH).
set -euo pipefail

ENV_DIR=${LEROBOT_ENV:-$HOME/.cache/trivla-min/lerobot-env}
LEROBOT_VERSION=0.6.1

find_python312() {
    if [[ -n ${PYTHON312:-} ]]; then echo "$PYTHON312"; return; fi
    if command -v pyenv >/dev/null 2>&1; then
        local v
        v=$(pyenv versions --bare 2>/dev/null | grep -E '^3\.12(\.|$)' | tail -1 || true)
        if [[ -n $v ]]; then echo "$(pyenv root)/versions/$v/bin/python"; return; fi
    fi
    for p in "$HOME"/.pyenv/versions/3.12*/bin/python; do
        if [[ -x $p ]]; then echo "$p"; return; fi
    done
    command -v python3.12 || { echo "error: no Python 3.12 found (set PYTHON312 or: pyenv install 3.12)" >&2; exit 2; }
}

setup() {
    local py start
    py=$(find_python312)
    start=$(date +%s)
    echo "creating $ENV_DIR with $py ($("$py" --version))"
    "$py" -m venv "$ENV_DIR"
    "$ENV_DIR/bin/pip" install --quiet --upgrade pip
    "$ENV_DIR/bin/pip" install "lerobot[dataset,training]==$LEROBOT_VERSION"
    "$ENV_DIR/bin/python" -c "import lerobot, torch; print('lerobot', lerobot.__version__, 'torch', torch.__version__)"
    echo "setup took $(( $(date +%s) - start )) s; env size $(du -sh "$ENV_DIR" | cut -f1)"
}

check() {
    local data=${1:?usage: lerobot_baseline.sh check DATA_LR [DATA] (an export of data_tools.export_lerobot [and its source])}
    [[ -x $ENV_DIR/bin/python ]] || { echo "error: no env at $ENV_DIR; run: bash $0 setup" >&2; exit 2; }
    HF_HUB_OFFLINE=1 "$ENV_DIR/bin/python" - "$data" "${2:-}" <<'EOF'
"""LeRobot's own LeRobotDataset (default video backend) reads the export; with the source
dataset given, every frame, action, state and task string is compared with it."""
import json, sys, time
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

t0 = time.perf_counter()
ds = LeRobotDataset("local/trivla-export", root=sys.argv[1])
print(f"lerobot read {ds.num_episodes} episodes, {ds.num_frames} frames, fps {ds.fps}, "
      f"video backend {getattr(ds, 'video_backend', None) or getattr(ds, '_video_backend', '?')}")
if sys.argv[2]:
    src = Path(sys.argv[2])
    episodes = json.loads((src / "index.json").read_text())["episodes"]
    i = bad = worst = 0
    for e, rec in enumerate(episodes):
        arr = {k: np.load(src / rec["path"] / f"{k}.npy", mmap_mode="r") for k in ("static", "wrist", "state", "action")}
        for t in range(rec["length"]):
            item = ds[i]
            ok = item["task"] == rec["instruction"] and int(item["episode_index"]) == e
            ok &= np.array_equal(item["action"].numpy(), arr["action"][t])
            ok &= np.array_equal(item["observation.state"].numpy(), arr["state"][t])
            for view in ("static", "wrist"):
                frame = np.rint(item[f"observation.images.{view}"].numpy() * 255).astype(np.int16).transpose(1, 2, 0)
                err = int(np.abs(frame - arr[view][t]).max())
                worst = max(worst, err)
                ok &= err == 0
            bad += not ok
            i += 1
    print(f"compared {i} frames with {src}: {bad} differ (largest pixel difference {worst})")
    sys.exit(1 if bad else 0)
print(f"{time.perf_counter() - t0:.1f} s")
EOF
}

# ACT as LeRobot ships it, sized to a 2-core CPU (docs/LEROBOT.md, "LeRobot as a baseline" says why each
# setting): ResNet-18 from scratch (no hub weights), chunk 10 like ours, transformer width 256 / FF 1024,
# batch 32, constant lr 1e-4 (the 1e-5 default assumes an ImageNet backbone and 100k steps).
train() {
    local data=${1:?usage: lerobot_baseline.sh train DATA_LR [OUT] (an export of data_tools.export_lerobot)}
    local out=${2:-runs/lerobot/act_mt10_30n} steps=${STEPS:-1200} threads=${THREADS:-1}
    [[ -x $ENV_DIR/bin/lerobot-train ]] || { echo "error: no env at $ENV_DIR; run: bash $0 setup" >&2; exit 2; }
    [[ -f $data/meta/info.json ]] || { echo "error: $data is not a LeRobot dataset (no meta/info.json)" >&2; exit 2; }
    local last=$out/checkpoints/last/pretrained_model/train_config.json start
    start=$(date +%s)
    export OMP_NUM_THREADS=$threads MKL_NUM_THREADS=$threads HF_HUB_OFFLINE=1 WANDB_MODE=disabled
    if [[ -f $last ]]; then  # a rerun of the same command continues from the last checkpoint
        echo "resuming $out from $(readlink -f "$out/checkpoints/last")"
        "$ENV_DIR/bin/lerobot-train" --config_path="$last" --resume=true
    else
        [[ ! -e $out ]] || { echo "error: $out exists but has no checkpoint to resume; remove it" >&2; exit 2; }
        "$ENV_DIR/bin/lerobot-train" --dataset.repo_id=local/trivla-export --dataset.root="$data" \
            --policy.type=act --policy.pretrained_backbone_weights=null --policy.device=cpu \
            --policy.push_to_hub=false --policy.chunk_size=10 --policy.n_action_steps=10 \
            --policy.dim_model=256 --policy.dim_feedforward=1024 \
            --policy.optimizer_lr=1e-4 --policy.optimizer_lr_backbone=1e-4 \
            --batch_size=32 --steps="$steps" --save_freq=200 --log_freq=50 --num_workers=0 --seed=0 \
            --wandb.enable=false --output_dir="$out"
    fi
    echo "train took $(( $(date +%s) - start )) s on $threads thread(s); model: $out/checkpoints/last/pretrained_model"
}

# Our closed-loop evaluator on the held-out scene protocol (25 distinct scenes per MT10 task, seed 0,
# re-planning every 5 actions), through trivla_min.experiments.lerobot_policy; run in this project's
# venv (trivla-min on PATH). Resumable per task like every evaluation.
evaluate() {
    local model=${1:-runs/lerobot/act_mt10_30n/checkpoints/last/pretrained_model} name=${2:-lerobot_act_mt10}
    command -v trivla-min >/dev/null || { echo "error: trivla-min not on PATH: source .venv/bin/activate" >&2; exit 2; }
    LEROBOT_ENV=$ENV_DIR trivla-min eval --ckpt "$model" --suite mt10 --episodes-per-task 25 --seed 0 \
        --n-action-steps 5 --workers "${WORKERS:-1}" --out "runs/eval25/$name" --record "results/eval25_$name.json"
}

# Chunk latency on one torch thread, the machine otherwise quiet: 10 warm-up + 100 timed calls.
bench() {
    local model=${1:-runs/lerobot/act_mt10_30n/checkpoints/last/pretrained_model}
    command -v trivla-min >/dev/null || { echo "error: trivla-min not on PATH: source .venv/bin/activate" >&2; exit 2; }
    echo "$(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores, load $(cut -d' ' -f1 /proc/loadavg)"
    LEROBOT_ENV=$ENV_DIR python -m trivla_min.experiments.lerobot_policy "$model" 100
}

case ${1:-} in
    setup) setup ;;
    check) shift; check "$@" ;;
    train) shift; train "$@" ;;
    eval) shift; evaluate "$@" ;;
    bench) shift; bench "$@" ;;
    *) echo "usage: bash $0 setup | check DATA_LR [DATA] | train DATA_LR [OUT] | eval [MODEL] [NAME] | bench [MODEL]" >&2; exit 2 ;;
esac
