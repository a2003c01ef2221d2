#!/usr/bin/env bash
# Create .venv at the repository root (if missing) and install torchmembrane with its test tools.
# torch is pinned to >=2.4,<2.14 in pyproject.toml, which takes the CPU wheel where one is on disk.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e ".[dev]"
