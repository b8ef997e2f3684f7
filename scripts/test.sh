#!/usr/bin/env bash
# Set up the environment if needed, lint, then run the whole test suite (doctests included).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
.venv/bin/ruff check oldpf_td tests examples benchmarks
.venv/bin/python -m pytest "$@"
