#!/usr/bin/env bash
# LeRobot baseline, step 1 of 2: LeRobot in an environment of its own, reading our export.
#
#   bash scripts/lerobot_baseline.sh setup            # create the env (Python 3.12, lerobot 0.6.1)
#   bash scripts/lerobot_baseline.sh check DATA_LR [DATA]  # LeRobot reads an export [vs its source]
#   bash scripts/lerobot_baseline.sh train DATA_LR    # NOT DONE: prints what is missing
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
    "$ENV_DIR/bin/pip" install "lerobot[dataset]==$LEROBOT_VERSION"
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

train() {
    cat >&2 <<'EOF'
not done: training LeRobot's ACT or Diffusion Policy on the export and evaluating it with our
closed-loop evaluator through an adapter is step 2 of issue 14 and is not written yet. The
command it would start from (ACT, ResNet-18 backbone from scratch, no hub weights):

  $LEROBOT_ENV/bin/lerobot-train --dataset.repo_id=local/trivla-export --dataset.root=DATA_LR \
      --policy.type=act --policy.pretrained_backbone_weights=null --policy.device=cpu \
      --policy.push_to_hub=false --output_dir=runs/lerobot_act

See docs/LEROBOT.md, "LeRobot as a baseline".
EOF
    exit 3
}

case ${1:-} in
    setup) setup ;;
    check) shift; check "$@" ;;
    train) train ;;
    *) echo "usage: bash $0 setup | check DATA_LR [DATA] | train DATA_LR" >&2; exit 2 ;;
esac
