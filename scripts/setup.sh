#!/usr/bin/env bash
# Create .venv (if missing) and install madg with its pinned torch build.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
pip_install() { .venv/bin/python -m pip install -q --disable-pip-version-check "$@"; }
# uv installs the same pins as pip in ~13 s instead of ~60 s on a fresh machine (it
# fetches and unpacks in parallel). It does not read pip's configuration, so pip's
# find-links (where this machine keeps its CPU build of torch) and index are passed on. pip is
# the fallback wherever uv cannot be had or fails; MADG_SETUP_PIP=1 forces it.
UV=uv==0.13.15
if [ "${MADG_SETUP_PIP:-0}" != 1 ] && pip_install "$UV" 2>/dev/null; then
  sources=()  # pip's find-links: a list separated by white space
  for l in ${PIP_FIND_LINKS:-$(.venv/bin/python -m pip config get global.find-links 2>/dev/null || true)}; do
    # (pip skips a location that is not there; uv would fail on it)
    if [ -e "$l" ] || [[ "$l" == *://* ]]; then sources+=(--find-links "$l"); fi
  done
  # and pip's index, where one is set (a mirror or proxy instead of PyPI)
  index=${PIP_INDEX_URL:-$(.venv/bin/python -m pip config get global.index-url 2>/dev/null || true)}
  if [ -n "$index" ]; then sources+=(--index-url "$index"); fi
  if ! .venv/bin/uv pip install -q --python .venv/bin/python ${sources[@]+"${sources[@]}"} \
      -r requirements.txt -e ".[dev]"; then
    echo "setup: uv failed; installing with pip" >&2
    pip_install -r requirements.txt
    pip_install -e ".[dev]"
  fi
else
  pip_install -r requirements.txt
  pip_install -e ".[dev]"
fi
# Which torch build was installed (a CUDA wheel of several GB, where the machine's CPU
# build was not found, shows here). The modules madg's commands import are imported once
# with Python's bytecode cache on (scripts/bytecode.py: uv writes none at install, and
# where PYTHONDONTWRITEBYTECODE is set every process would compile them from source),
# beside the kernels' warm-up (80.9 -> 74.8 s for the whole set-up, caches cold, medians
# of 3 pairs, against one after the other).
.venv/bin/python scripts/bytecode.py &  # (it turns the cache on itself)
bytecode=$!
# Compile the solver's CPU kernels now (numba caches them), not inside the first command.
env -u PYTHONDONTWRITEBYTECODE .venv/bin/madg warmup
wait "$bytecode"
