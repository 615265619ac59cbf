"""Print which torch was installed, and write Python's bytecode caches of the modules
madg's commands import (scripts/setup.sh).

pip compiles every installed module's bytecode at install; uv does not (its
``--compile-bytecode`` compiles all ~10,000 files of the environment: 3 s -> 29 s of
install here). Where PYTHONDONTWRITEBYTECODE is set, Python writes none either, so every
process of a command compiled torch, numba, dask and madg from source as it imported
them (`import torch, madg`: 5.3 s against 2.5 s from bytecode on the 2-core host; a
`madg run` over cached jobs: 33 s against 19 s; the set-up and a report-only study: 58.0
against 53.9 s, medians of 3 pairs). This script imports what the commands
import, with the bytecode cache on: the compilation the first import does anyway, kept.
The caches live in the environment (.venv) and beside madg's source (ignored by git).
"""

from __future__ import annotations

import importlib
import pkgutil
import sys

sys.dont_write_bytecode = False

# Imported by madg's commands and the study's workers only when they run (inside
# functions), and slow to compile.
LAZY = (
    "distributed", "distributed.deploy.local", "distributed.nanny", "distributed.worker",
    "matplotlib.pyplot", "matplotlib.backends.backend_agg", "h5py", "tyro", "rich.progress",
    "torch._dynamo", "scipy.linalg", "scipy.optimize", "pytest",
)


def main() -> int:
    import madg

    names = [m.name for m in pkgutil.walk_packages(madg.__path__, "madg.")]
    for name in (*names, *LAZY):
        try:
            importlib.import_module(name)
        except ImportError as e:  # an optional dependency: its caches are not needed
            print(f"setup: bytecode of {name} not written ({e})", file=sys.stderr)
    import torch

    print(f"setup: torch {torch.__version__}, madg installed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
