"""Compiled CPU kernels of the solver (numba), each beside its adaptor.

Each kernel is reached by one call that returns None where it does not serve (inputs
that are not float64 CPU tensors outside autograd, a model or feature the kernels do
not know, or ``MADG_NO_KERNEL=1``), and the caller then takes the torch path, which
serves every case (CUDA, gradients, float32, user-supplied costs and dynamics) and is
the reference the tests compare the kernels with:

* :func:`lq_pass` (:mod:`.lq_pass`): the LQ game's backward pass;
* :func:`linearize`, :func:`scan_dynamics` (:mod:`.dynamics`): the joint dynamics'
  Jacobians of built-in models, and the finiteness and sparsity scan of any A and B;
* :func:`expand_costs`, :func:`finite_stage` (:mod:`.features`): the expansion of the
  built-in feature costs, and the finiteness check of the stage entries written;
* :func:`rollout` (:mod:`.rollout`): closed-loop rollouts of built-in models;
* :class:`FusedPlan` (:mod:`.fused`): a line-search candidate of built-in models and
  features (rollout, expansion, LQ pass, residual) in one call, the solver's usual path.

:mod:`.runtime` holds what they share: the serial and parallel builds, the thread
count (:func:`threads`, scoped to a block; no module state changes per call) and the
lock. numba compiles each kernel on first use and caches it beside its source
(docs/solver.md).
"""

from madg.solve.kernels.dynamics import builtin_dynamics, linearize, scan_dynamics
from madg.solve.kernels.features import expand_costs, finite_stage
from madg.solve.kernels.fused import Candidates, FusedPlan
from madg.solve.kernels.lq_pass import LANES, lq_pass, serves_game
from madg.solve.kernels.rollout import rollout
from madg.solve.kernels.runtime import kernel_available, serves, thread_count, threads

__all__ = [
    "LANES",
    "Candidates",
    "FusedPlan",
    "builtin_dynamics",
    "expand_costs",
    "finite_stage",
    "kernel_available",
    "linearize",
    "lq_pass",
    "rollout",
    "scan_dynamics",
    "serves",
    "serves_game",
    "thread_count",
    "threads",
]
