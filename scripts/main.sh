#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the main job; the run folder defaults to runs/main.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT="${1:-runs/main}"
.venv/bin/python experiments/fit_reference_surfaces.py --out "$OUT/reference"
.venv/bin/torchmembrane run experiments/scenes/minimal.toml --out "$OUT/minimal"
