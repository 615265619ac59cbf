"""Check that a regenerated data set equals a reference made with another version of madg.

Usage (the reference made with main, the candidate with this branch, same command):

    madg generate --scenario crossing --episodes 500 --seed 0 --out /tmp/ref/crossing500.h5
    madg generate --scenario crossing --episodes 500 --seed 0 --out /tmp/new/crossing500.h5
    python benchmarks/check_generate_reference.py /tmp/ref/crossing500.h5 /tmp/new/crossing500.h5

Compares every data set of the two HDF5 files (states, controls, private parameters,
episode indices, split) within ``--atol`` (default 1e-12); exits 1 on any difference.
"""

from __future__ import annotations

import argparse
import sys

import h5py
import numpy as np


def datasets(f: h5py.File) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}

    def visit(name: str, obj: object) -> None:
        if isinstance(obj, h5py.Dataset):
            out[name] = obj[()]

    f.visititems(visit)
    return out


def compare(ref_path: str, new_path: str, atol: float) -> list[str]:
    with h5py.File(ref_path, "r") as fr, h5py.File(new_path, "r") as fn:
        ref, new = datasets(fr), datasets(fn)
    problems = []
    if sorted(ref) != sorted(new):
        problems.append(f"different data sets: {sorted(ref)} vs {sorted(new)}")
    for name in sorted(set(ref) & set(new)):
        a, b = ref[name], new[name]
        if a.shape != b.shape:
            problems.append(f"{name}: shape {a.shape} vs {b.shape}")
            continue
        if np.issubdtype(a.dtype, np.floating):
            diff = float(np.max(np.abs(a - b))) if a.size else 0.0
            print(f"{name}: {a.shape}, max |difference| {diff:.3g}")
            if not diff <= atol:
                problems.append(f"{name}: max |difference| {diff:.3g} > {atol}")
        else:
            same = bool(np.array_equal(a, b))
            print(f"{name}: {a.shape}, {'equal' if same else 'DIFFERENT'}")
            if not same:
                problems.append(f"{name}: not equal")
    return problems


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("reference")
    p.add_argument("candidate")
    p.add_argument("--atol", type=float, default=1e-12)
    a = p.parse_args()
    problems = compare(a.reference, a.candidate, a.atol)
    for line in problems:
        print("MISMATCH:", line)
    print("OK: the data sets agree" if not problems else "FAILED")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
