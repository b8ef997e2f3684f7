#!/usr/bin/env bash
# Set up the environment if needed, then run the main job (examples/online_tracking.py on its defaults).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
export WANDB_MODE=${WANDB_MODE:-offline}
.venv/bin/python examples/online_tracking.py "$@"
