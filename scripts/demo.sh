#!/usr/bin/env bash
# Install DeMR and run the main job on the embedded default models (the README's first command).
set -euo pipefail
cd "$(dirname "$0")/.."
TORCH=$(python -c "import torch" 2>/dev/null || echo "torch==2.13.0")
python -m pip install -q $TORCH -e .
python scripts/model_demo.py --out demo_out "$@"
