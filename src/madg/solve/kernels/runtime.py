"""What every compiled kernel shares: numba's builds, the thread count, the lock.

A kernel is compiled twice (each build on first use, cached beside its source): with
its ``prange`` loops on numba's thread pool, used when more than one thread is asked
for, and as plain loops. Both give the same numbers (no loop reduces across
iterations). The thread count is an argument of every kernel call; the adaptors take it
from :func:`threads` (a context manager a solve enters once) or, outside one, from
``torch.get_num_threads()``. No module state changes per call.
"""

from __future__ import annotations

import os
import sys
import threading
import time
import types
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Any

import numba
import torch

# numba's own thread pool: its OpenMP layer would share (and fight over) the OpenMP
# runtime torch has loaded.
if numba.config.THREADING_LAYER == "default":  # type: ignore[attr-defined]
    numba.config.THREADING_LAYER = "workqueue"  # type: ignore[attr-defined]

LOCK = threading.Lock()
"""numba's workqueue pool must not be entered from two threads at once."""

_SCOPED_THREADS: ContextVar[int | None] = ContextVar("madg_kernel_threads", default=None)
"""The thread count of the enclosing :func:`threads` block (None outside one)."""


def clamp_threads(count: int) -> int:
    """``count`` limited to 1 .. the size of numba's pool."""
    return max(1, min(count, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]


@contextmanager
def threads(count: int) -> Iterator[None]:
    """Run the kernels called inside the block on ``count`` threads (1: serial builds).
    Scoped to the block and to the calling thread (a context variable)."""
    token = _SCOPED_THREADS.set(clamp_threads(count))
    try:
        yield
    finally:
        _SCOPED_THREADS.reset(token)


def thread_count() -> int:
    """Threads for a kernel call: the enclosing :func:`threads` block's, else torch's."""
    scoped = _SCOPED_THREADS.get()
    return clamp_threads(torch.get_num_threads()) if scoped is None else scoped


def function_copy(fn: Callable[..., Any], suffix: str, **constants: Any) -> Callable[..., Any]:
    """A copy of the Python function ``fn`` named ``fn.__name__ + suffix`` (numba's cache
    index keys a build on its function's qualified name and source file, so a copy
    compiled differently needs a name of its own), reading the module globals named in
    ``constants`` as those values instead (numba takes globals as compile-time
    constants). Make copies after the module has defined everything ``fn`` reads."""
    glb = {**fn.__globals__, **constants} if constants else fn.__globals__
    copy = types.FunctionType(fn.__code__, glb, fn.__name__ + suffix, fn.__defaults__,
                              fn.__closure__)
    copy.__qualname__ = fn.__qualname__ + suffix
    copy.__doc__ = fn.__doc__
    return copy


def parallel_kernel(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` compiled twice (each on first use, cached beside its source): with its
    ``prange`` loops run on numba's thread pool, else as plain loops (the parallel build
    takes ~4x longer to compile: 19 s against ~5 s for the LQ pass). The returned
    function takes the kernel's arguments and ``threads=`` (keyword); calls take turns
    under :data:`LOCK`."""
    # A copy under another name for the serial build: numba's cache index does not key
    # on the parallel flag, so the two builds of one function would share cache entries.
    serial = numba.njit(cache=True, nogil=True)(function_copy(fn, "_serial"))
    parallel = numba.njit(cache=True, parallel=True, nogil=True)(fn)

    used: set[bool] = set()  # the builds called in this process (reading a dispatcher's
    # ``signatures`` costs ~80 us, as much as a small game's whole kernel call)

    def call(*args: Any, threads: int) -> Any:
        with LOCK:
            par = threads > 1
            if par:
                if numba.get_num_threads() != threads:
                    numba.set_num_threads(threads)
                build = parallel
            else:
                build = serial
            if par in used or build.signatures:  # loaded or compiled in this process
                used.add(par)
                return build(*args)
            out = _first_call(build, par, args)
            used.add(par)
            return out

    call.__doc__ = fn.__doc__
    return call


_NOTICED: set[bool] = set()
"""The builds (parallel or not) whose compilation this process has announced."""


def _will_compile(build: Any) -> bool:
    """Whether a build's first call compiles (no valid entry in numba's cache index for
    its source file as it is now); reads numba's cache internals, so any surprise there
    counts as a compilation."""
    try:
        return not build._cache._cache_file._load_index()
    except Exception:  # numba internals moved: announce rather than stay silent
        return True


def _first_call(build: Any, parallel: bool, args: tuple[Any, ...]) -> Any:
    """A build's first call in this process: one line on stderr, per build, when it is
    about to compile (numba's first use takes ~10 s serial, ~27 s parallel; ``madg
    warmup`` does it ahead), and how long it took."""
    if parallel in _NOTICED or not _will_compile(build):
        return build(*args)
    _NOTICED.add(parallel)
    kind = "parallel" if parallel else "serial"
    print(f"madg: compiling the solver's {kind} CPU kernels (numba, once per install; "
          f"`madg warmup` does it ahead) ...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    out = build(*args)
    print(f"madg: first kernel compiled in {time.perf_counter() - t0:.1f} s "
          "(the others follow as they are first used)", file=sys.stderr, flush=True)
    return out


def kernel_available() -> bool:
    """Whether the compiled kernels are used (they are unless ``MADG_NO_KERNEL=1``)."""
    return os.environ.get("MADG_NO_KERNEL", "") not in ("1", "true", "yes")


def serves(*tensors: Any) -> bool:
    """Whether the kernels serve these tensors (None entries skipped): all float64 on the
    CPU, none needing gradients, and the kernels not turned off."""
    ts = [t for t in tensors if t is not None]
    return (
        kernel_available()
        and all(t.device.type == "cpu" and t.dtype == torch.float64 for t in ts)
        and not (torch.is_grad_enabled() and any(t.requires_grad for t in ts))
    )
