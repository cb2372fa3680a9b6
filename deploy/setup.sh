#!/usr/bin/env bash
# Create or refresh the project's virtual environment in .venv and install what the
# simulator needs on this host. Idempotent: re-running only installs what changed.
#
#   1. .venv with the project installed (editable) and its Python dependencies;
#      torch pinned to 2.13.0 first, so pip takes the CPU build on these machines' disk
#      instead of pulling a multi-GB CUDA build for the project's torch range.
#   2. A Vulkan device for SAPIEN (deploy/setup-vulkan.sh: Mesa lavapipe on GPU-less Debian 12).
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON="${PYTHON:-python3}"
say() { echo "[setup] $*"; }

if [ ! -x .venv/bin/python ]; then
  say "creating .venv with $($PYTHON --version)"
  "$PYTHON" -m venv .venv
fi
PIP=".venv/bin/python -m pip"
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  say "installing torch 2.13.0 (CPU build)"
  $PIP install -q --upgrade pip
  $PIP install -q "torch==2.13.0"
fi
say "installing the project, its dependencies and the tensorboard and robot (ur-rtde) extras into .venv"
$PIP install -q -e ".[tensorboard,robot]" 2>&1 | grep -vE "^(WARNING|DEPRECATION|  )" || true
.venv/bin/python -c "import cbl, cbl_core, actors" >/dev/null 2>&1 || { echo "[setup] project import failed" >&2; exit 1; }
.venv/bin/python -c "import rtde_control, rtde_receive, dashboard_client" >/dev/null 2>&1 \
  || { echo "[setup] ur-rtde (the robot extra) failed to import" >&2; exit 1; }
bash deploy/setup-vulkan.sh .venv/bin/python
say "ready: .venv/bin/cbl --help"
