"""benchmarks/gpu_check.py, the prepared device check, run on the CPU with tiny sizes, so
the script a GPU session runs in its few minutes of device time does not rot."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


def test_gpu_check_runs_on_the_cpu_and_prints_its_measurements() -> None:
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--device", "cpu", "--games", "20", "--runs", "1",
         "--episodes", "40", "--epochs", "2"],
        capture_output=True, text=True, check=True, timeout=600,
    )
    rows = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    assert [r["measure"] for r in rows] == ["device", "solve", "solve", "train_epoch"]
    f64, f32 = rows[1], rows[2]
    assert (f64["dtype"], f32["dtype"]) == ("float64", "float32")
    assert f64["converged"] == 1.0 and f64["max_state_difference_vs_cpu_float64"] == 0.0
    assert 0.0 < f32["max_state_difference_vs_cpu_float64"] < 1e-3
    assert len(rows[3]["seconds_per_epoch"]) == 2


def test_gpu_check_refuses_a_missing_device_in_one_line() -> None:
    out = subprocess.run([sys.executable, str(SCRIPT), "--device", "bogus"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0
    assert "unknown device 'bogus'" in out.stderr and "Traceback" not in out.stderr
