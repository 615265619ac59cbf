"""Benchmark of data generation (issue 3's speed targets, on the 2-core CPU):

* ``crossing``: 500 episodes of 60 steps from one full-horizon solve each (target 5 s);
* ``maxent``: 500 ``maxent-madg`` episodes with the receding horizon, 60 re-solves of a
  10-step game batched over the episodes and warm started (target 30 s).

Each case runs ``runs`` times after no warm-up (generation is deterministic, so every run
does the same work); prints each wall and CPU time, the medians, and one JSON line per
case. On a shared machine the CPU time of a one-thread run is the better figure: the
wall time also counts the time other processes held the cores (the load average is
printed with it).

    python benchmarks/bench_generate.py                 # both cases, 3 runs each
    python benchmarks/bench_generate.py --case crossing --runs 5 --threads 2
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from dataclasses import dataclass
from typing import Literal

import torch
import tyro

from madg.data import GenerateSettings, generate

CASES = {
    "crossing": (GenerateSettings(scenario="crossing", episodes=500, seed=0), 5.0),
    "maxent": (GenerateSettings(scenario="maxent-madg", episodes=500, seed=0), 30.0),
}


@dataclass(frozen=True)
class BenchSettings:
    """Time ``madg generate`` on the benchmark cases."""

    case: Literal["both", "crossing", "maxent"] = "both"
    """Which case to time."""
    runs: int = 3
    """Timed runs per case; the median is reported."""
    episodes: int = 500
    """Episodes per run (the targets are for 500)."""
    threads: int = 1
    """Torch CPU threads (1 is fastest on a busy 2-core machine; 0: torch's default)."""
    tolerance: float = 1e-3
    """Solver tolerance (generation's default 1e-3)."""


def _load() -> float | None:
    """The 1-minute load average (other work on the machine inflates wall times)."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def main(s: BenchSettings) -> None:
    if s.threads > 0:
        torch.set_num_threads(s.threads)
    names = list(CASES) if s.case == "both" else [s.case]
    for name in names:
        base, target = CASES[name]
        settings = GenerateSettings(**{**base.__dict__, "episodes": s.episodes,
                                       "tolerance": s.tolerance, "threads": s.threads})
        times, cpu, ds = [], [], None
        for r in range(s.runs):
            t0, c0 = time.perf_counter(), time.process_time()
            ds = generate(settings)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            print(f"{name} run {r + 1}/{s.runs}: {times[-1]:.2f} s wall, {cpu[-1]:.2f} s CPU")
        assert ds is not None
        gen = ds.stats["generation"]
        med, med_cpu = statistics.median(times), statistics.median(cpu)
        print(f"{name}: median {med:.2f} s wall ({med_cpu:.2f} s CPU) over {s.runs} runs for "
              f"{s.episodes} episodes (target {target:g} s for 500), {gen['generated']} kept, "
              f"{gen['dropped']} dropped, "
              f"{gen['solver_iterations'] / s.episodes:.1f} LQ solves per episode")
        print(json.dumps({
            "benchmark": "generate", "case": name, "scenario": settings.scenario,
            "episodes": s.episodes, "horizon": ds.horizon, "mode": ds.settings["generate"]["mode"],
            "median_s": round(med, 3), "runs_s": [round(t, 3) for t in times],
            "median_cpu_s": round(med_cpu, 3), "load_average_1min": _load(),
            "target_s": target, "tolerance": s.tolerance,
            "generated": gen["generated"], "dropped": gen["dropped"],
            "retried": gen["retried"],
            "lq_solves_per_episode": gen["solver_iterations"] / s.episodes,
            "threads": torch.get_num_threads(), "cpus": os.cpu_count(),
            "machine": platform.processor() or platform.machine(), "torch": torch.__version__,
        }))


if __name__ == "__main__":
    main(tyro.cli(BenchSettings))
