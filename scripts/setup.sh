#!/usr/bin/env bash
# Create .venv (if missing) and install madg with its pinned torch build.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -r requirements.txt
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[dev]"
# Compile the solver's CPU kernels now (numba caches them), not inside the first command.
.venv/bin/madg warmup
