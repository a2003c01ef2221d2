#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the main job; the run folder defaults to runs/main.
#   1. the paper's model problem (section 4, Fig. 6)       -> $OUT/tethered_obstacles
#   2. the reference surfaces against their exact energies  -> $OUT/reference
#   3. the minimal scene (a sheet pressed onto one obstacle) -> $OUT/minimal
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT="${1:-runs/main}"
# --overwrite: running the main job again replaces its runs (a run folder holds one run)
.venv/bin/python experiments/tethered_obstacles.py --out "$OUT/tethered_obstacles" --overwrite
.venv/bin/python experiments/fit_reference_surfaces.py --out "$OUT/reference"
.venv/bin/torchmembrane run experiments/scenes/minimal.toml --out "$OUT/minimal" --overwrite
