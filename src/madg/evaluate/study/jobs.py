"""Where the study's jobs run: in this process, on an embedded Dask cluster (one worker
process per core, one thread each) or on an existing Dask cluster, with one progress line
per job.

A job is a plain function and its arguments (:class:`Job`); a runner takes jobs as they
come and hands back each one's value as it finishes (:meth:`Runner.completed`), so a
finished job may add new ones (an ablation's data set, then its trainings). Results are
merged in the study's fixed order, never in the order jobs finish, so the report does
not depend on where or when a job ran. A failing job stops the study: the remaining jobs
are cancelled and its error is raised as a one-line :class:`JobError`.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import logging
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import torch

from madg.errors import MadgError
from madg.evaluate.study.results import DataKey, RunKey


class JobError(MadgError):
    """A job of the study failed; the message names the job and its error."""


@dataclass(frozen=True, eq=False)
class Job:
    """``fn(*args)``, computing what ``key`` names."""

    key: RunKey | DataKey
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()

    @property
    def priority(self) -> int:
        """The cluster runs the longest jobs first (longest-processing-time order), so
        the last job to finish is a short one: see :data:`JOB_SECONDS`."""
        k = self.key
        if isinstance(k, DataKey):
            return JOB_SECONDS["data"]
        if k.method == "madg" and k.variant:
            return JOB_SECONDS["ablation"]
        return JOB_SECONDS.get(k.method, 1)

    @property
    def label(self) -> str:
        k = self.key
        if isinstance(k, DataKey):
            return f"data set of {k.variant}"
        return k.job_name


#: Seconds of each kind of job (the default study on the 2-core CPU, the twenty-first
#: session's last run; the ablations took 20 to 41 s): the jobs' priorities, longest
#: first. A data set comes first, as its trainings wait for it. The order changes when
#: jobs run, never their results (merged in the study's fixed order).
JOB_SECONDS = {"data": 1000, "learned_game": 183, "learned_game_goals": 183, "madg": 89,
               "prototype": 40, "recurrent_bc": 54, "recurrent_bc_tf": 54, "forecaster": 35,
               "forecaster_k5": 35, "ablation": 30, "inverse_game": 9,
               "behaviour_cloning": 5, "mairl": 4}


#: glibc's malloc thresholds of the embedded cluster's workers: freed memory up to 1 GiB
#: at the top of the heap is kept, blocks under 256 MiB come from the heap (and are
#: reused) rather than from fresh mappings (BENCHMARKS.md, twelfth session).
WORKER_MALLOC = {"MALLOC_TRIM_THRESHOLD_": str(1 << 30), "MALLOC_MMAP_THRESHOLD_": str(1 << 28)}


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """os.environ with ``values`` set for the duration, restored after."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def timed(fn: Callable[..., Any], *args: Any) -> tuple[Any, float]:
    """``fn(*args)`` and its seconds."""
    t = time.perf_counter()
    value = fn(*args)
    return value, time.perf_counter() - t


def run_job(fn: Callable[..., Any], *args: Any) -> tuple[Any, float]:
    """A job on a cluster's worker: one torch thread, as jobs run side by side, one
    per core (set in the worker thread that runs the job, whatever the cluster's
    workers were started with); returns its value and its seconds."""
    torch.set_num_threads(1)
    return timed(fn, *args)


def _failure(job: Job, e: BaseException) -> JobError:
    lines = str(e).strip().splitlines() or [type(e).__name__]
    what = lines[0] if isinstance(e, MadgError) else f"{type(e).__name__}: {lines[0]}"
    return JobError(f"job {job.label} failed: {what}")


class Runner(Protocol):
    """Runs jobs; see the module docstring."""

    description: str

    def submit(self, *jobs: Job) -> None:
        """Queue ``jobs`` (a runner may order waiting jobs by :attr:`Job.priority`;
        the results never depend on the order)."""
        ...

    def completed(self) -> Iterator[tuple[Job, Any, float]]:
        """(job, value, seconds) of each job as it finishes, until none is left (jobs
        submitted meanwhile included); raises :class:`JobError` for a failed one."""
        ...

    def close(self, abort: bool = False) -> None: ...


class InProcess:
    """Every job in this process, one after the other, in the order submitted."""

    description = "in this process"

    def __init__(self) -> None:
        self._queue: deque[Job] = deque()

    def submit(self, *jobs: Job) -> None:
        self._queue.extend(jobs)

    def completed(self) -> Iterator[tuple[Job, Any, float]]:
        while self._queue:
            job = self._queue.popleft()
            try:
                value, seconds = timed(job.fn, *job.args)
            except Exception as e:
                raise _failure(job, e) from e
            yield job, value, seconds

    def close(self, abort: bool = False) -> None:
        self._queue.clear()


class DaskRunner:
    """Jobs on a Dask cluster: an embedded ``LocalCluster`` of ``workers`` processes with
    one thread each (no dashboard, quiet logs), or the cluster at ``address``.

    The jobs are dispatched from here: no more are on the cluster than it has worker
    threads, and a freed thread gets the waiting job of the highest
    :attr:`Job.priority` (the earliest submitted among equals). That is greedy
    longest-processing-time list scheduling. Handed to the scheduler all at once, each
    job was placed on a worker as it arrived (the scheduler has no durations for jobs
    that all run ``run_job``) and the worker kept it: the default study's two workers
    idled 20-24 s at its end against 8 s now, and the study took 1.08x and 1.20x as long
    in two pairs (BENCHMARKS.md, twenty-second session)."""

    def __init__(self, workers: int = 1, address: str | None = None) -> None:
        import dask
        from distributed import Client, LocalCluster, as_completed

        quiet = logging.ERROR
        for name in ("distributed", "dask", "tornado", "bokeh"):
            logging.getLogger(name).setLevel(quiet)
        self.cluster: Any = None
        try:
            if address is None:
                # No dashboard; the scheduler's small HTTP server (health checks) on a
                # free local port rather than 8787, which another cluster may hold.
                # No scheduler-side queue (its order was not the priorities' when
                # measured): this runner holds the jobs back itself (see the class).
                # Dask's workers set MALLOC_TRIM_THRESHOLD_=65536 before they start, so
                # glibc hands freed memory back to the OS at once; every job then
                # page-faults its large tensors in again (a learned-game training: 3.1M
                # minor faults against 0.15M, 17.5 s against 10.7 s). Ours keep freed
                # blocks for reuse. Dask lets this process's environment override its
                # config (and its nannies write their values into it), so both are set
                # while the workers start, and the environment is restored after.
                environ = {**dask.config.get("distributed.nanny.pre-spawn-environ"),
                           **WORKER_MALLOC}
                with dask.config.set({"distributed.scheduler.worker-saturation": "inf",
                                      "distributed.nanny.pre-spawn-environ": environ}), \
                        _environment(WORKER_MALLOC):
                    self.cluster = LocalCluster(n_workers=workers, processes=True,
                                                threads_per_worker=1, dashboard_address=None,
                                                silence_logs=quiet, memory_limit=0,
                                                scheduler_kwargs={"dashboard_address":
                                                                  "127.0.0.1:0"})
                self.client = Client(self.cluster)
                # Fail, rather than wait forever for results, if the workers never start.
                self.client.wait_for_workers(workers, timeout=180)
                self.description = f"{workers} worker{'s' if workers > 1 else ''}"
            else:
                self.client = Client(address)  # waits distributed.comm.timeouts.connect
                n = len(self.client.scheduler_info().get("workers", {}))
                self.description = f"{n} worker{'s' if n != 1 else ''} at {address}"
        except (OSError, TimeoutError) as e:
            self._shutdown()
            raise MadgError(f"cannot start or reach the Dask cluster: {e}") from None
        self._futures: dict[Any, Job] = {}
        self._waiting: list[tuple[int, int, Job]] = []  # a heap of (-priority, order, job)
        self._submitted = itertools.count()
        self._scattered: dict[int, tuple[Any, Any]] = {}
        self._queue = as_completed()

    def _remote(self, arg: Any) -> Any:
        from madg.data.dataset import Dataset

        if not isinstance(arg, Dataset):
            return arg
        # A data set goes to the cluster once, however many jobs use it.
        if id(arg) not in self._scattered:
            self._scattered[id(arg)] = (arg, self.client.scatter(arg, hash=False))
        return self._scattered[id(arg)][1]

    def submit(self, *jobs: Job) -> None:
        """Queue ``jobs`` together: they are handed out highest priority first, since
        none is handed out before all are queued."""
        for job in jobs:
            heapq.heappush(self._waiting, (-job.priority, next(self._submitted), job))
        self._dispatch()

    def _threads(self) -> int:
        """The cluster's worker threads now (workers may come and go)."""
        return max(1, sum(self.client.nthreads().values()))

    def _dispatch(self) -> None:
        """Hand waiting jobs, highest priority first, to the cluster's free threads."""
        free = self._threads() - len(self._futures) if self._waiting else 0
        for _ in range(min(free, len(self._waiting))):
            job = heapq.heappop(self._waiting)[2]
            args = tuple(self._remote(a) for a in job.args)
            fut = self.client.submit(run_job, job.fn, *args, pure=False,
                                     priority=job.priority)
            self._futures[fut] = job
            self._queue.add(fut)

    def completed(self) -> Iterator[tuple[Job, Any, float]]:
        self._dispatch()
        for fut in self._queue:
            job = self._futures.pop(fut)
            self._dispatch()  # the freed thread's next job, before this one's result
            try:
                value, seconds = fut.result()
            except Exception as e:
                raise _failure(job, e) from e
            yield job, value, seconds

    def close(self, abort: bool = False) -> None:
        self._waiting.clear()
        if abort and self._futures:
            self.client.cancel(list(self._futures), force=True)
        self._futures.clear()
        self._scattered.clear()
        self._shutdown()

    def _shutdown(self) -> None:
        client = getattr(self, "client", None)
        if client is not None:
            client.close()
        if self.cluster is not None:
            self.cluster.close()


def make_runner(workers: int, address: str | None = None) -> Runner:
    """The runner of a study: the cluster at ``address``, else an embedded cluster of
    ``workers`` processes, or this process for one worker."""
    if address is not None:
        return DaskRunner(address=address)
    if workers > 1:
        return DaskRunner(workers)
    return InProcess()


class JobProgress:
    """Progress of the study's jobs: a live bar on a terminal, otherwise one plain line
    per stage and per finished job (so a log shows where the study is)."""

    def __init__(self, prefix: str = "madg run", tty: bool | None = None) -> None:
        self.prefix = prefix
        self.tty = sys.stdout.isatty() if tty is None else tty
        self.total = 0
        self.done = 0
        self._bar: Any = None
        self._task: Any = None

    def __enter__(self) -> JobProgress:
        if self.tty:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(TextColumn("{task.description}"), BarColumn(),
                                 TextColumn("{task.completed}/{task.total}"),
                                 TimeElapsedColumn(), transient=False)
            self._bar.__enter__()
            self._task = self._bar.add_task(f"{self.prefix}: starting", total=1)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)

    def stage(self, text: str) -> None:
        if self._bar is not None:
            self._bar.update(self._task, description=f"{self.prefix}: {text}")
        else:
            print(f"{self.prefix}: {text}", flush=True)

    def added(self, n: int = 1) -> None:
        self.total += n
        if self._bar is not None:
            self._bar.update(self._task, total=self.total)

    def finished(self, job: Job, seconds: float) -> None:
        self.done += 1
        if self._bar is not None:
            self._bar.advance(self._task)
        else:
            print(f"{self.prefix}: [{self.done}/{self.total}] {job.label} done in "
                  f"{seconds:.1f} s", flush=True)
