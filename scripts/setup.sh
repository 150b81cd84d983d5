#!/usr/bin/env bash
# Set up trivla-min in ./.venv on a fresh machine (Python 3.11, no GPU needed).
#
#   bash scripts/setup.sh
#
# - Installs the system libraries for headless MuJoCo rendering (EGL through Mesa) when they
#   are missing and this runs as root with apt-get; otherwise says what to install.
# - Installs the CPU build of torch FIRST, so that no several-GB CUDA wheels are pulled. A GPU
#   user installs their own torch into .venv before running this script (or sets
#   TRIVLA_KEEP_TORCH=1 with a venv that has it): an importable torch is never replaced.
# - Then installs the package (editable) with all extras: viewers, Hugging Face adapters, dev.
# Running it again is cheap: it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

PY="${PYTHON:-python3.11}"
TORCH_VERSION="${TORCH_VERSION:-2.13.0}"

if ! ldconfig -p 2>/dev/null | grep -q "libEGL_mesa.so"; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "[setup] installing EGL/Mesa libraries for headless rendering"
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libgl1 libegl-mesa0 >/dev/null
  else
    echo "[setup] error: headless MuJoCo rendering needs libEGL (Debian/Ubuntu: sudo apt-get install libegl1 libgl1 libegl-mesa0)" >&2
    exit 1
  fi
fi

if ! command -v "$PY" >/dev/null; then
  echo "[setup] error: $PY not found; set PYTHON=/path/to/python3.11" >&2
  exit 1
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip 2>&1 | grep -v "^WARNING: Location" || true

if .venv/bin/python -c "import torch" 2>/dev/null; then
  echo "[setup] keeping the installed torch $(.venv/bin/python -c 'import torch; print(torch.__version__)')"
elif ls /opt/wheels/torch-"${TORCH_VERSION}"+cpu-*.whl >/dev/null 2>&1; then
  echo "[setup] installing torch ${TORCH_VERSION} (CPU build, from this machine's wheel cache)"
  .venv/bin/pip install -q "torch==${TORCH_VERSION}" 2>&1 | grep -v "^WARNING: Location" || true
else
  echo "[setup] installing torch ${TORCH_VERSION} (CPU build, from the PyTorch CPU index)"
  .venv/bin/pip install -q "torch==${TORCH_VERSION}" --index-url https://download.pytorch.org/whl/cpu
fi

echo "[setup] installing trivla-min and its extras"
.venv/bin/pip install -q -e ".[all]" 2>&1 | grep -v -E "^WARNING: Location|^\s*$" || true
# The standalone LeRobot v3 reader the LeRobot tests check our export with (docs/LEROBOT.md). It pins
# huggingface-hub < 0.36, which transformers no longer accepts: installed without its dependencies
# (what it reads with, datasets + pandas + pyarrow, comes with the extras above).
if ! .venv/bin/python -c "import ledataset" 2>/dev/null; then
  .venv/bin/pip install -q --no-deps "lerobot-dataset==0.4.4" 2>&1 | grep -v "^WARNING: Location" || true
fi
.venv/bin/python -c "import torch, mujoco, metaworld, trivla_min; print('[setup] ok: torch', torch.__version__, '| mujoco', mujoco.__version__, '| cuda', torch.cuda.is_available())"
