#!/usr/bin/env bash
# Set up the environment if needed, lint, build the docs site (warnings fail it), then run the
# whole test suite (doctests and the docs pages' code blocks included).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
.venv/bin/ruff check oldpf_td tests examples benchmarks studies docs/griffe_markdown.py
site=$(mktemp -d)
trap 'rm -rf "$site"' EXIT
NO_MKDOCS_2_WARNING=1 .venv/bin/mkdocs build --strict --site-dir "$site"
.venv/bin/python -m pytest "$@"
