#!/usr/bin/env bash
# Install DeMR with its test extra, check style (ruff lint + format) and run the test suite (the
# README's second set-up command).
# torch==2.13.0 is requested only when no torch is installed (it is a CPU wheel on this kind of
# machine; a plain `torch` requirement would pull a multi-GB CUDA build).
set -euo pipefail
cd "$(dirname "$0")/.."
TORCH=$(python -c "import torch" 2>/dev/null || echo "torch==2.13.0")
python -m pip install -q $TORCH -e ".[test]"
python -m ruff check --quiet .
python -m ruff format --check --quiet .
python -m pytest -q "$@"
