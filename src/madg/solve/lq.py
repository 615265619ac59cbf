"""Batched, time-varying feedback LQ game with entropic cost equilibrium (ECE) policies.

The kernel every other solver builds on. Joint state x in R^n, joint control
u = (u^1, ..., u^N) in R^M. Dynamics and agent i's stage cost (1/2 convention):

    x_{t+1} = A_t x_t + B_t u_t,
    c^i_t   = 1/2 x'Q^i_t x + l^i_t'x + 1/2 u'R^i_t u + u'H^i_t x + r^i_t'u,
    c^i_T   = 1/2 x'Q^i_T x + l^i_T'x,

where R^i, H^i, r^i span the *joint* control (agent i may pay for others' controls) and
B_t = [B^1_t ... B^N_t]. With value functions V^i_t(x) = 1/2 x'Z^i_t x + zeta^i_t'x,
Z^i_T = Q^i_T, zeta^i_T = l^i_T, the feedback-Nash step (Basar & Olsder, *Dynamic
Noncooperative Game Theory*, 2nd ed., Cor. 6.1; MaxEnt-MADG, Mehr et al. 2023, Sec. IV)
stacks each agent's first-order condition in its own control rows:

    S [P; a] = [Y, y],
    S^{i.}  = R^i_{i.} + B^i' Z^i_{t+1} B,        (rows of agent i)
    Y^{i.}  = H^i_{i.} + B^i' Z^i_{t+1} A,
    y^{i}   = r^i_{i}  + B^i' zeta^i_{t+1},

giving the strategy u_t = -P_t x_t - a_t. With F = A - B P and beta = -B a:

    Z^i_t    = Q^i + P'R^i P - P'H^i - H^i'P + F'Z^i_{t+1} F,
    zeta^i_t = l^i + P'R^i a - H^i'a - P'r^i + F'(Z^i_{t+1} beta + zeta^i_{t+1}).

Without cross and linear control terms these are exactly the recursion in the
MaxEnt-MADG notes. The ECE policy of agent i is Gaussian around the Nash mean,
u^i_t ~ N(-P^i_t x_t - a^i_t, Sigma^i_t), Sigma^i_t = tau (S^{ii}_t)^{-1}
= tau (R^{ii} + B^i' Z^i_{t+1} B^i)^{-1}; the entropy only shifts the values by
constants, so the gains are the Nash gains and tau = 0 is the deterministic Nash game.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np
import torch
from torch import Tensor

from madg.errors import InvalidValueError, NonFiniteError, ShapeError, SolverError
from madg.solve import kernels


@dataclass(frozen=True)
class LQGame:
    """A batched, time-varying LQ game in matrix form (shapes in the module docstring).

    Attributes:
        A: (B, T, n, n) state matrices.
        B: (B, T, n, M) joint input matrices.
        Q: (B, T, N, n, n) state Hessians of the stage costs.
        l: (B, T, N, n) state gradients of the stage costs.
        R: (B, T, N, M, M) joint-control Hessians of each agent's cost.
        Q_T: (B, N, n, n) terminal state Hessians.
        l_T: (B, N, n) terminal state gradients.
        control_dims: (m_1, ..., m_N), summing to M.
        H: (B, T, N, M, n) control-state cross terms, or None (zero).
        r: (B, T, N, M) control gradients, or None (zero).
        stage: optional storage of the stage costs as homogeneous matrices C~
            (B, T, N, D, D), D = n + 1 + M (:func:`homogeneous_stage`), of which Q, l,
            R, H and r are views; the expansion builds its LQ game this way
            (:meth:`from_stage`), and the LQ pass then reads it in place.
        pattern: optional (N, D, D) bool: the entries of ``stage`` that can be nonzero
            (the compiled pass reads only those); only with ``stage``.
        dyn_patterns: optional (n, n) and (n, M) bool: the entries of A and B that can
            be nonzero in some game and step (the compiled pass skips the others).
    """

    A: Tensor
    B: Tensor
    Q: Tensor
    l: Tensor
    R: Tensor
    Q_T: Tensor
    l_T: Tensor
    control_dims: tuple[int, ...]
    H: Tensor | None = None
    r: Tensor | None = None
    stage: Tensor | None = field(default=None, repr=False, compare=False)
    pattern: np.ndarray | None = field(default=None, repr=False, compare=False)
    dyn_patterns: tuple[np.ndarray, np.ndarray] | None = field(
        default=None, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        if self.A.ndim != 4 or self.A.shape[-1] != self.A.shape[-2]:
            raise ShapeError(f"A must be (B, T, n, n), got {tuple(self.A.shape)}")
        b, t, n, _ = self.A.shape
        N, M = len(self.control_dims), sum(self.control_dims)
        expected = {
            "B": (b, t, n, M),
            "Q": (b, t, N, n, n),
            "l": (b, t, N, n),
            "Q_T": (b, N, n, n),
            "l_T": (b, N, n),
            "R": (b, t, N, M, M),
            "H": (b, t, N, M, n),
            "r": (b, t, N, M),
        }
        for name, shape in expected.items():
            v = getattr(self, name)
            if v is None:
                continue
            if tuple(v.shape) != shape:
                raise ShapeError(
                    f"LQGame.{name} must be {shape} (B, T, N={N}, n={n}, M={M}), "
                    f"got {tuple(v.shape)}"
                )
            if not torch.isfinite(v).all():
                raise NonFiniteError(f"LQGame.{name} contains NaN or inf")
        if self.stage is not None:
            D = n + 1 + M
            if tuple(self.stage.shape) != (b, t, N, D, D):
                raise ShapeError(f"LQGame.stage must be {(b, t, N, D, D)}, got "
                                 f"{tuple(self.stage.shape)}")
            views = {"Q": self.stage[..., :n, :n], "l": self.stage[..., :n, n],
                     "R": self.stage[..., n + 1 :, n + 1 :], "H": self.stage[..., n + 1 :, :n],
                     "r": self.stage[..., n + 1 :, n]}
            for name, view in views.items():
                v = getattr(self, name)
                if v is None or v.data_ptr() != view.data_ptr() or v.stride() != view.stride():
                    raise InvalidValueError(
                        f"LQGame.{name} is not a view of LQGame.stage; a game with other "
                        "matrices needs stage=None (and pattern=None)"
                    )

    @classmethod
    def trusted(cls, **fields: object) -> LQGame:
        """Build without the shape and finiteness checks (for solver internals whose
        inputs are already checked; the checks cost a pass over every tensor)."""
        obj = object.__new__(cls)
        for k in ("H", "r", "stage", "pattern", "dyn_patterns"):
            fields.setdefault(k, None)
        for k, v in fields.items():
            object.__setattr__(obj, k, v)
        return obj

    @classmethod
    def from_stage(
        cls,
        A: Tensor,
        Bm: Tensor,
        C: Tensor,
        Q_T: Tensor,
        l_T: Tensor,
        control_dims: tuple[int, ...],
        pattern: np.ndarray | None = None,
        dyn_patterns: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> LQGame:
        """The LQ game (unchecked, :meth:`trusted`) whose stage costs are the homogeneous
        matrices C (B, T, N, D, D), zero outside ``pattern`` (N, D, D) when one is given."""
        n = A.shape[-1]
        return cls.trusted(
            A=A,
            B=Bm,
            Q=C[..., :n, :n],
            l=C[..., :n, n],
            R=C[..., n + 1 :, n + 1 :],
            H=C[..., n + 1 :, :n],
            r=C[..., n + 1 :, n],
            Q_T=Q_T,
            l_T=l_T,
            control_dims=control_dims,
            stage=C,
            pattern=pattern,
            dyn_patterns=dyn_patterns,
        )

    def select(self, index: Tensor) -> LQGame:
        """The sub-batch ``index`` of games."""
        kw: dict[str, object] = {"control_dims": self.control_dims}
        for k in ("A", "B", "Q", "l", "R", "Q_T", "l_T", "H", "r"):
            v = getattr(self, k)
            kw[k] = None if v is None else v.index_select(0, index)
        if self.stage is not None:
            kw["stage"] = self.stage.index_select(0, index)
            kw["pattern"] = self.pattern
            kw["dyn_patterns"] = self.dyn_patterns
        return LQGame.trusted(**kw)

    @property
    def horizon(self) -> int:
        return int(self.A.shape[1])

    @property
    def num_agents(self) -> int:
        return len(self.control_dims)


@dataclass(frozen=True)
class LQSolution:
    """Feedback-Nash / ECE solution of an :class:`LQGame`: u_t ~ N(-P_t x_t - a_t, Sigma_t).

    Attributes:
        P: (B, T, M, n) feedback gains.
        a: (B, T, M) feedforward offsets.
        Z: (B, T+1, N, n, n) value matrices (time axis of length 1, step 0 only, when
            solved with ``keep_values=False``).
        zeta: (B, T+1, N, n) value vectors (likewise).
        covariance: (B, T, M, M) block-diagonal ECE covariance, blocks tau (S^{ii})^{-1};
            None when solved with ``covariance=False`` (:func:`ece_covariance` of
            ``own_hessian`` gives it later).
        ok: (B,) False where a coupled system was singular or an agent's own-control
            Hessian S^{ii} was not positive definite (its minimisation is ill-posed).
        control_gradient: (B, T, M) y: each agent's Q-function gradient in its own
            control at u = 0 (S a = y); zero exactly at an equilibrium of the game.
        own_hessian: (B, T, M, M) the block-diagonal part of S, blocks S^{ii} (each
            agent's Q-function Hessian in its own control).
    """

    P: Tensor
    a: Tensor
    Z: Tensor
    zeta: Tensor
    covariance: Tensor | None
    ok: Tensor
    control_gradient: Tensor
    own_hessian: Tensor

    def replace_games(self, index: Tensor, other: LQSolution) -> LQSolution:
        """A new solution: this one with games ``index`` (K,) replaced by the K games of
        ``other`` (this one is left as it is)."""
        kw: dict[str, Tensor | None] = {}
        for f in fields(self):
            v, w = getattr(self, f.name), getattr(other, f.name)
            if (v is None) != (w is None):
                raise InvalidValueError(f"LQSolution.{f.name} is None in only one solution")
            kw[f.name] = None if v is None else v.index_put((index,), w)
        return LQSolution(**kw)  # type: ignore[arg-type]


def ece_covariance(own_hessian: Tensor, temperature: float) -> Tensor:
    """ECE covariances tau (S^{ii})^{-1} (..., M, M) from block-diagonal own-control
    Hessians (..., M, M); blocks that are not positive definite give tau I."""
    if temperature < 0:
        raise InvalidValueError(f"temperature must be >= 0, got {temperature}")
    if temperature == 0:
        return torch.zeros_like(own_hessian)
    L, info = torch.linalg.cholesky_ex(own_hessian)
    eye = torch.eye(own_hessian.shape[-1], dtype=own_hessian.dtype, device=own_hessian.device)
    L = torch.where((info == 0)[..., None, None], L, eye)
    return temperature * torch.cholesky_inverse(L)


def _block_mask(control_dims: Sequence[int], device: torch.device) -> tuple[Tensor, Tensor]:
    owner = torch.repeat_interleave(
        torch.arange(len(control_dims), device=device), torch.tensor(control_dims, device=device)
    )
    return owner, owner.unsqueeze(0) == owner.unsqueeze(1)


def _contiguous(v: Tensor) -> Tensor:
    return v if v.is_contiguous() else v.contiguous()


def homogeneous_stage(game: LQGame) -> Tensor:
    """Each agent's stage cost as one symmetric matrix (B, T, N, D, D) over the
    homogeneous z~ = (x, 1, u), D = n + 1 + M, so that c^i = 1/2 z~'C~ z~:
    C~ = [[Q, l, H'], [l', 0, r'], [H, r, R]]."""
    if game.stage is not None:
        return game.stage
    Q, l, R = game.Q, game.l, game.R
    n = Q.shape[-1]
    H = game.H if game.H is not None else R.new_zeros(*R.shape[:-1], n)
    r = game.r if game.r is not None else R.new_zeros(R.shape[:-1])
    zero = Q.new_zeros(*Q.shape[:-2], 1, 1)
    top = torch.cat([Q, l.unsqueeze(-1), H.transpose(-1, -2)], -1)
    mid = torch.cat([l.unsqueeze(-2), zero, r.unsqueeze(-2)], -1)
    bot = torch.cat([H, r.unsqueeze(-1), R], -1)
    return torch.cat([top, mid, bot], -2)


def solve_lq_game(
    game: LQGame,
    temperature: float = 1.0,
    *,
    check: bool = True,
    keep_values: bool = True,
    covariance: bool = True,
) -> LQSolution:
    """Solve the batched LQ game backward in time (recursion in the module docstring).

    Implemented in homogeneous coordinates x~ = (x, 1), z~ = (x, 1, u): each agent's stage
    cost is one matrix C~ (:func:`homogeneous_stage`), its value V~ = [[Z, zeta], [zeta',
    v0]], the dynamics x~' = W~ z~ with W~ = [[A, 0, B], [0, 1, 0]] and the strategy
    z~ = K~ x~ with K~ = [[I, 0], [0, 1], [-P, -a]]. Then Qf~ = C~ + W~'V~W~, its own-
    control rows are [Y | y | S], and V~_t = K~'Qf~K~, which expands to the recursion
    above. The agents' products share W~ and K~, so each is one batched matrix product
    over all agents, and no step needs a concatenation of value blocks. For float64 CPU
    tensors outside autograd the same recursion runs in a compiled kernel
    (:func:`madg.solve.kernels.lq_pass`; ``MADG_NO_KERNEL=1`` turns it off).

    Args:
        game: the LQ game.
        temperature: tau >= 0 scaling the ECE covariance (0: deterministic Nash).
        check: raise :class:`SolverError` if any game is ill-posed; with False the
            per-game ``ok`` flag reports it instead (the iterative solver uses this).
        keep_values: store the value functions of every step (else only step 0's, and
            ``Z``/``zeta`` have a time axis of length 1).
        covariance: compute the ECE covariances (the iterative solver defers them to its
            final iterate).
    """
    if temperature < 0:
        raise InvalidValueError(f"temperature must be >= 0, got {temperature}")
    A, Bm = game.A, game.B
    b, T, n, _ = A.shape
    N = game.num_agents
    n1 = n + 1
    C = homogeneous_stage(game)  # (b, T, N, D, D)
    At, Bt = A.transpose(0, 1), Bm.transpose(0, 1)  # (T, b, ...)
    # V~^i = [[Z, zeta], [zeta', v0]] for all agents side by side: (b, n+1, N, n+1).
    VT = A.new_zeros(b, N, n1, n1)
    VT[..., :n, :n], VT[..., :n, n], VT[..., n, :n] = game.Q_T, game.l_T, game.l_T
    V = _contiguous(VT.transpose(1, 2))
    out = kernels.lq_pass(game, C, At, Bt, V, keep_values)
    if out is None:
        out = _torch_backward(C, At, Bt, V, game.control_dims, keep_values)
    sol_all, y_all, own_t, ok, V_all = out
    P_all, a_all = sol_all[..., :n], sol_all[..., n]
    own = own_t.transpose(0, 1)
    cov = ece_covariance(own, temperature) if covariance else None
    # Batch-first views of the time-major results.
    V_bf = V_all.permute(1, 0, 3, 2, 4)  # (b, Tv, N, n+1, n+1)
    Z_all, zeta_all = V_bf[..., :n, :n], V_bf[..., :n, n]
    P_all, a_all, y_all = P_all.transpose(0, 1), a_all.transpose(0, 1), y_all.transpose(0, 1)
    if check and not bool(ok.all()):
        bad = torch.nonzero(~ok).flatten().tolist()
        raise SolverError(
            f"LQ game ill-posed in games {bad[:10]}{'...' if len(bad) > 10 else ''}: "
            "a coupled system S is singular or an agent's own-control Hessian "
            "R^ii + B^i'Z^iB^i is not positive definite"
        )
    return LQSolution(
        P=P_all,
        a=a_all,
        Z=Z_all,
        zeta=zeta_all,
        covariance=cov,
        ok=ok,
        control_gradient=y_all,
        own_hessian=own,
    )


def _torch_backward(
    C: Tensor,
    At: Tensor,
    Bt: Tensor,
    V: Tensor,
    control_dims: Sequence[int],
    keep_values: bool,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The backward pass in torch from the stage matrices C (b, T, N, D, D), At
    (T, b, n, n), Bt (T, b, n, M) and the terminal values V (b, n+1, N, n+1).

    Returns [P | a] (T, b, M, n+1), y (T, b, M), the symmetric own-control blocks S^ii
    (T, b, M, M) (block-diagonal), ok (b,) and the values (Tv, b, n+1, N, n+1) (every
    step's, or step 0's)."""
    T, b, n, _ = At.shape
    M = Bt.shape[-1]
    N = V.shape[2]
    n1, D = n + 1, n + 1 + M
    dev, dt = At.device, At.dtype
    owner, block = _block_mask(control_dims, dev)
    urows = n1 + torch.arange(M, device=dev)
    sol_all = At.new_empty(T, b, M, n1)  # [P | a]
    rows_all = At.new_empty(T, b, M, D)  # [Y | y | S]
    info_all = torch.zeros(T, b, dtype=torch.int32, device=dev)
    V_all = At.new_empty(T + 1 if keep_values else 1, b, n1, N, n1)
    # Step t's stage matrices as (b, D_row, N, D_col): read in place from the solver's
    # own storage (T, N, D, D, b), else from a time-major copy.
    Cs = C.permute(1, 2, 3, 4, 0)
    Ct = Cs.permute(0, 4, 2, 1, 3) if Cs.is_contiguous() else _contiguous(
        C.permute(1, 0, 3, 2, 4))
    # Homogeneous dynamics x~' = W~ z~, W~ = [[A, 0, B], [0, 1, 0]]: (T, b, n+1, D).
    Wt = At.new_zeros(T, b, n1, D)
    Wt[..., :n, :n], Wt[..., :n, n1:], Wt[..., n, n] = At, Bt, 1.0
    # [I; -P, -a] below the identity rows of x~: z~ = K~ x~.
    eye1 = torch.eye(n1, dtype=dt, device=dev).expand(b, n1, n1)
    if keep_values:
        V_all[T] = V
    # Agent i's own control rows of its Qf~ (b, D, N, D), as flat indices of one gather.
    cols = torch.arange(D, device=dev)
    gather = ((urows * N + owner) * D).unsqueeze(1) + cols  # (M, D)
    gather = gather.flatten()
    for t in range(T - 1, -1, -1):
        W = Wt[t]
        # Qf~^i = C~^i + W~' V~^i W~ for all agents in two products (torch.bmm: no
        # broadcasting bookkeeping, which costs more than the product on tiny matrices).
        G = torch.bmm(W.mT, V.view(b, n1, N * n1)).view(b, D * N, n1)
        Qf = torch.bmm(G, W).view(b, D, N, D) + Ct[t]
        # Agent i's first-order condition sits in its own control rows: S [P | a] = [Y | y].
        rows = Qf.view(b, D * N * D).index_select(1, gather).view(b, M, D)
        sol, info = torch.linalg.solve_ex(rows[..., n1:], rows[..., :n1])
        K = torch.cat([eye1, -sol], dim=-2)  # (b, D, n+1)
        QK = torch.bmm(Qf.view(b, D * N, D), K).view(b, D, N * n1)
        V = torch.bmm(K.mT, QK).view(b, n1, N, n1)
        if t % 8 == 0:  # re-symmetrize against rounding drift
            V = 0.5 * (V + V.permute(0, 3, 2, 1))
        sol_all[t], rows_all[t], info_all[t] = sol, rows, info
        if keep_values:
            V_all[t] = V
    if not keep_values:
        V_all[0] = V
    P_all, a_all = sol_all[..., :n], sol_all[..., n]
    S_all, y_all = rows_all[..., n1:], rows_all[..., n]
    # Each agent's own-control Hessian S^{ii} must be positive definite (its Q-function
    # has a minimum in its own control); the ECE covariance is tau (S^{ii})^{-1}.
    Sd = torch.where(block, S_all, torch.zeros((), dtype=dt, device=dev))
    Sd = 0.5 * (Sd + Sd.transpose(-1, -2))  # (T, b, M, M)
    _, cinfo = torch.linalg.cholesky_ex(Sd)
    ok = (info_all == 0).all(0) & (cinfo == 0).all(0)
    ok &= torch.isfinite(P_all).all(-1).all(-1).all(0) & torch.isfinite(a_all).all(-1).all(0)
    return sol_all, y_all, Sd, ok, V_all
