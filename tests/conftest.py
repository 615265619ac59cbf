"""Shared fixtures: seeded randomness and small builders of LQ games from numpy arrays.

Numerics tests use float64 throughout; builders here take and return float64.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import pytest
import torch

from madg.solve.lq import LQGame

# The tests solve many tiny problems; intra-op threads only add synchronisation (on a
# busy 2-core machine two threads made a small solve ~10x slower than one).
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed_torch() -> None:
    """Every test starts from the same torch seed (reproducible random data)."""
    torch.manual_seed(0)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240501)


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float64)


def lq_game_from_numpy(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    Q_T: np.ndarray,
    control_dims: Sequence[int],
    horizon: int | None = None,
    l: np.ndarray | None = None,
    l_T: np.ndarray | None = None,
    H: np.ndarray | None = None,
    r: np.ndarray | None = None,
) -> LQGame:
    """One LQ game (batch 1). Arrays without a time axis are tiled over the horizon:
    A (n, n) or (T, n, n), B (n, M) or (T, n, M), Q (N, n, n) or (T, N, n, n),
    R (N, M, M) or (T, N, M, M), H (N, M, n) or (T, ...), l (N, n), r (N, M),
    Q_T (N, n, n), l_T (N, n)."""
    n = A.shape[-1]
    N, M = len(control_dims), int(sum(control_dims))
    if horizon is None:
        horizon = A.shape[0] if A.ndim == 3 else 1

    def tv(a: np.ndarray | None, static_ndim: int, shape: tuple[int, ...]) -> torch.Tensor | None:
        if a is None:
            return None
        a = np.asarray(a, dtype=np.float64)
        if a.ndim == static_ndim:
            a = np.broadcast_to(a, (horizon, *a.shape))
        assert a.shape == (horizon, *shape), (a.shape, shape)
        return _t(np.ascontiguousarray(a)).unsqueeze(0)

    l = np.zeros((N, n)) if l is None else l
    l_T = np.zeros((N, n)) if l_T is None else l_T
    return LQGame(
        A=tv(A, 2, (n, n)),
        B=tv(B, 2, (n, M)),
        Q=tv(Q, 3, (N, n, n)),
        l=tv(l, 2, (N, n)),
        R=tv(R, 3, (N, M, M)),
        Q_T=_t(Q_T).unsqueeze(0),
        l_T=_t(l_T).unsqueeze(0),
        control_dims=tuple(int(m) for m in control_dims),
        H=tv(H, 3, (N, M, n)),
        r=tv(r, 2, (N, M)),
    )


def random_psd(
    rng: np.random.Generator, k: int, floor: float = 0.0, scale: float = 1.0
) -> np.ndarray:
    """A random symmetric PSD matrix (k, k) with eigenvalues >= floor."""
    X = rng.standard_normal((k, k))
    return scale * (X @ X.T) / k + floor * np.eye(k)


def random_lq_problem(
    rng: np.random.Generator,
    n: int,
    control_dims: Sequence[int],
    coupling: float = 0.1,
    spectral_radius: float = 1.02,
) -> dict[str, np.ndarray]:
    """A random time-invariant LQ game x+ = A x + sum_j B_j u_j with costs
    1/2 x'Q_i x + 1/2 sum_j u_j'R_ij u_j (R_ij = coupling * PSD for j != i, so an agent
    pays a little for the others' controls). Returns A, B (n, M), Q (N, n, n),
    R (N, M, M) block-diagonal per agent, and the per-agent blocks in ``Rij``."""
    N, M = len(control_dims), int(sum(control_dims))
    A = rng.standard_normal((n, n))
    A *= spectral_radius / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, M))
    Q = np.stack([random_psd(rng, n, floor=0.1) for _ in range(N)])
    starts = np.cumsum([0, *control_dims])
    R = np.zeros((N, M, M))
    for i in range(N):
        for j in range(N):
            sj = slice(starts[j], starts[j + 1])
            m = control_dims[j]
            block = random_psd(rng, m, floor=0.5) if i == j else coupling * random_psd(rng, m)
            R[i, sj, sj] = block
    return {"A": A, "B": B, "Q": Q, "R": R, "starts": starts}


@pytest.fixture
def make_lq() -> Callable[..., LQGame]:
    return lq_game_from_numpy


@pytest.fixture
def random_lq() -> Callable[..., dict[str, np.ndarray]]:
    return random_lq_problem
