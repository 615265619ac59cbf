"""Each finished job's results kept in the report directory (``OUT/jobs/``), so that an
interrupted study resumes (``madg run --resume``) with the jobs it had not finished.

A job's file holds its :class:`~madg.evaluate.study.results.Results`, its wall seconds,
the study's fingerprint (the resolved settings that decide the numbers) and madg's
source fingerprint (a hash of the package's ``.py`` files). A file is reused only where
both fingerprints equal the running study's: a job computed with other settings or by
other code is run again, so a resumed report never mixes the numbers of two versions.
Files are written atomically (temporary file, then rename), so an interrupted write
leaves no file that looks complete."""

from __future__ import annotations

import hashlib
import json
import pickle
from dataclasses import asdict
from functools import lru_cache
from pathlib import Path
from typing import Any

from madg.data.io import atomic_path
from madg.evaluate.study.results import Results, RunKey

JOBS_DIR = "jobs"

#: Settings that decide where and how the jobs run, not their numbers.
NOT_FINGERPRINTED = ("out", "overwrite", "resume", "report_only", "workers", "scheduler")


def study_fingerprint(settings: Any) -> str:
    """A hash of the resolved study settings that decide the jobs' numbers."""
    d = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(settings).items()
         if k not in NOT_FINGERPRINTED}
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()


@lru_cache(maxsize=1)
def source_fingerprint() -> str:
    """A hash of madg's Python source (every ``.py`` file of the package, by path)."""
    import madg

    root = Path(madg.__file__).parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def job_file(out: Path, key: RunKey) -> Path:
    """OUT/jobs/<method>[-<variant>]-seed<i>[-data<j>][-k<k>].pkl"""
    parts = [key.method] + ([key.variant] if key.variant else []) + [f"seed{key.seed}"]
    if key.data:
        parts.append(f"data{key.data}")
    if key.observed is not None:
        parts.append(f"k{key.observed}")
    return Path(out) / JOBS_DIR / ("-".join(parts) + ".pkl")


def save_job(out: Path, key: RunKey, results: Results, seconds: float, study: str) -> Path:
    """Keep one finished job's results (atomically)."""
    path = job_file(out, key)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"key": key, "results": results, "seconds": seconds, "study": study,
              "source": source_fingerprint()}
    with atomic_path(path, True) as tmp:
        tmp.write_bytes(pickle.dumps(record))
    return path


def load_job(out: Path, key: RunKey, study: str) -> tuple[Results, float] | None:
    """A finished job's (results, seconds) if OUT/jobs holds it for this study and this
    source, else None (a missing, unreadable or stale file: the job runs again)."""
    path = job_file(out, key)
    if not path.is_file():
        return None
    try:
        # The study's own output (written by save_job), not a file from elsewhere.
        record = pickle.loads(path.read_bytes())  # noqa: S301
    except Exception:
        return None
    if (not isinstance(record, dict) or record.get("key") != key
            or record.get("study") != study or record.get("source") != source_fingerprint()
            or not isinstance(record.get("results"), Results)):
        return None
    return record["results"], float(record.get("seconds", 0.0))
