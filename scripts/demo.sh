#!/usr/bin/env bash
# Install DeMR and run the main job, scripts/fit.py, on the bundled examples (README's first
# command). Results: demo_out/index.html, summary.json, meshes and overlays in demo_out/instances.
set -euo pipefail
cd "$(dirname "$0")/.."
TORCH=$(python -c "import torch" 2>/dev/null || echo "torch==2.13.0")
python -m pip install -q $TORCH -e .
python scripts/fit.py examples/annotations.json --out demo_out "$@"
