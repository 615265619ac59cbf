"""A learned N-agent stage cost of the game, shared by all agents (issue 12, part 1).

Agent i's stage cost, with its private embedding e_i (d) and the others j != i:

    c_i(x, u_i; e_i) = phi_self(s_i [, g_i - p_i]; e_i)
                       + sum_{j != i} phi_pair(w_ij, q_ij; e_i)
                       + 1/2 u_i' R(e_i) u_i,                                       (1)

s_i the normalised state of agent i, w_ij = (x_j - x_i) / sigma_rel the normalised
relative state, q_ij = (1 + |w_ij,pos|^2)^(-1/2) a bounded proximity feature, u_i in
normalised control units, and g_i the goal (only in the goal-conditioned mode, where the
goal is an input, as a robot's announced destination would be). One network of each
kind is shared by all agents; the sum over the others makes c_i invariant to their order
and defined for any N (Reference note Sec. 4). An optional terminal cost
phi_term(s_i [, g_i - p_i]; e_i) counts at the final state.

Well-posedness: R(e) = L L' + eps I with L lower triangular (softplus diagonal) is
positive definite by construction, and it is the whole control Hessian (the cost is
quadratic in u and u does not meet x), so every agent's own-control problem has a
unique minimiser whatever the state; the state Hessians may be indefinite (the solver
and the likelihood regularise them). All hidden layers are smooth (SiLU, softplus or
tanh), so the state Hessians are not identically zero.

The state derivatives of phi_self and phi_pair are propagated in forward mode through
the networks alongside the values (:class:`HessianMLP`): gradient and Hessian in the
network's few differentiable inputs, exact, with a first-order autograd graph, so the
equilibrium likelihood (:mod:`madg.learn.game_likelihood`) needs no double backward.

:class:`GameCost` makes agent i's cost a madg ``Cost`` (embedding as its private
parameter ``params["embedding"]``, goal as ``params["goal"]`` in the goal-conditioned
mode) so that :func:`madg.solve.ilq.solve_game` solves the learned game.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from madg.errors import InvalidValueError, ShapeError
from madg.game.costs import Params
from madg.learn.networks import activation_with_derivatives


@dataclass(frozen=True)
class GameCostSpec:
    """Architecture of :class:`GameCostNet`."""

    state_dim: int = 4
    """n: state size per agent."""
    control_dim: int = 2
    """m: control size per agent."""
    embedding_dim: int = 8
    """d: size of each agent's private embedding."""
    hidden: int = 32
    """Width of the hidden layers of the self and pair networks."""
    layers: int = 2
    """Hidden layers of the self and pair networks."""
    activation: str = "silu"
    """Smooth activation: silu, softplus or tanh (ReLU would zero the Hessians)."""
    goal_conditioned: bool = False
    """The goal offset g_i - p_i (normalised) is an input of the self term (and the game
    needs ``params["goal"]``)."""
    terminal: bool = False
    """Add a learned terminal cost phi_term at the final state."""
    anchored: bool = False
    """The agent's state relative to its state at the episode's first observed step,
    x_i - x_i0 (normalised), is an input of the self and terminal terms (and the game
    needs ``params["anchor"]`` = x_i0): a cost that can say "keep to the line I started
    on" or "stop 5 m ahead of where I started", which an absolute state cannot say the
    same way for every start."""
    position: tuple[int, int] = (0, 1)
    """Indices of the planar position in an agent's state."""
    control_floor: float = 1e-2
    """eps of R = L L' + eps I (normalised control units)."""

    def __post_init__(self) -> None:
        if self.activation not in ("silu", "softplus", "tanh"):
            raise InvalidValueError(f"activation must be smooth (silu, softplus, tanh), got "
                             f"{self.activation!r}")
        if min(self.state_dim, self.control_dim, self.embedding_dim, self.hidden,
               self.layers) < 1:
            raise InvalidValueError("sizes must be >= 1")

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass(frozen=True)
class Expansion:
    """Each agent's stage cost and its derivatives at (x, u), per sample S.

    Attributes:
        value: (S, N) c_i.
        state_gradient: (S, N, N n) dc_i / dx (joint state, physical units).
        state_hessian: (S, N, N n, N n) d^2 c_i / dx^2.
        control_gradient: (S, N, m) dc_i / du_i.
        control_hessian: (S, N, m, m) d^2 c_i / du_i^2 (positive definite; no cross
            term: d^2 c_i / du_i dx = 0 by construction).
    """

    value: Tensor
    state_gradient: Tensor
    state_hessian: Tensor
    control_gradient: Tensor | None
    control_hessian: Tensor


class HessianMLP(nn.Module):
    """A smooth scalar MLP f(v, c) with its gradient and Hessian in the inputs v
    propagated in forward mode (c, e.g. an embedding, is a context without derivatives).

    The inputs come with their Jacobian Jv (S, k, p) and
    (optionally) Hessian Kv (S, k, k, p) in k underlying coordinates; the gradient and
    Hessian in those coordinates are exact (see :meth:`derivatives`)."""

    def __init__(self, in_dim: int, ctx_dim: int, hidden: int, layers: int,
                 activation: str) -> None:
        super().__init__()
        self.activation = activation
        self.v_in = nn.Linear(in_dim, hidden)
        self.c_in = nn.Linear(ctx_dim, hidden, bias=False)
        self.hidden = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(layers - 1))
        self.out = nn.Linear(hidden, 1)
        with torch.no_grad():  # start near a constant cost
            self.out.weight.mul_(0.1)

    def forward(self, v: Tensor, c: Tensor) -> Tensor:
        z = self.v_in(v) + self.c_in(c)
        for layer in self.hidden:
            z = layer(activation_with_derivatives(self.activation, z)[0])
        return self.out(activation_with_derivatives(self.activation, z)[0]).squeeze(-1)

    def derivatives(self, v: Tensor, c: Tensor, Jv: Tensor,
                    Kv: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Value (S,), gradient (S, k) and Hessian (S, k, k) in the k coordinates.

        Linear layers have no curvature, so the Hessian is a sum over the hidden layers
        l of J_l' diag(s''(z_l) g_l) J_l, with J_l = dz_l/dv (forward) and
        g_l = df/da_l (backward), plus sum_p (df/dv_p) Kv_p for curved inputs."""
        layers = [self.v_in, *self.hidden]
        z = self.v_in(v) + self.c_in(c)
        J = Jv @ self.v_in.weight.t()  # (S, k, h)
        Js, d1s, d2s = [], [], []
        for li in range(len(layers)):
            a, d1, d2 = activation_with_derivatives(self.activation, z)
            Js.append(J)
            d1s.append(d1)
            d2s.append(d2)
            nxt: nn.Linear = self.hidden[li] if li < len(self.hidden) else self.out  # type: ignore[assignment]
            z = nxt(a)
            J = (J * d1.unsqueeze(-2)) @ nxt.weight.t()
        value, grad = z.squeeze(-1), J.squeeze(-1)
        g = self.out.weight.squeeze(0)  # df/da of the last hidden layer, (h,)
        hess = None
        for li in range(len(layers) - 1, -1, -1):
            w = d2s[li] * g  # (S, h)
            term = (Js[li] * w.unsqueeze(-2)) @ Js[li].transpose(-1, -2)
            hess = term if hess is None else hess + term
            if li > 0:
                prev: nn.Linear = self.hidden[li - 1]  # type: ignore[assignment]
                g = (d1s[li] * g) @ prev.weight  # df/da_{l-1}
        assert hess is not None
        if Kv is not None:  # curved inputs: + sum_p df/dv_p d2v_p/dx2
            dv = (d1s[0] * g) @ self.v_in.weight  # (S, p)
            hess = hess + (Kv * dv[..., None, None, :]).sum(-1)
        return value, grad, hess


def _others(N: int, device: torch.device) -> Tensor:
    """(N, N-1) indices of each agent's others, in order."""
    idx = torch.arange(N, device=device)
    if N == 1:
        return idx.new_zeros(1, 0)
    return torch.stack([torch.cat([idx[:i], idx[i + 1:]]) for i in range(N)])


def anchors_of(spec: GameCostSpec, states: Tensor) -> Tensor | None:
    """The agents' first states (E, N, n) of episodes or prefixes (E, T+1, N, n) where
    the cost is anchored (:attr:`GameCostSpec.anchored`), else None."""
    return states[:, 0] if spec.anchored else None


class GameCostNet(nn.Module):
    """The shared networks of cost (1) and their normalisation (buffers, physical
    units outside). Any number of agents N >= 1."""

    state_mean: Tensor
    state_std: Tensor
    rel_std: Tensor
    control_std: Tensor
    goal_std: Tensor
    anchor_std: Tensor

    def __init__(self, spec: GameCostSpec) -> None:
        super().__init__()
        self.spec = spec
        n, m, d, h = spec.state_dim, spec.control_dim, spec.embedding_dim, spec.hidden
        self_in = n + (2 if spec.goal_conditioned else 0) + (n if spec.anchored else 0)
        self.self_net = HessianMLP(self_in, d, h, spec.layers, spec.activation)
        self.pair_net = HessianMLP(n + 1, d, h, spec.layers, spec.activation)
        self.terminal_net = (HessianMLP(self_in, d, h, spec.layers, spec.activation)
                             if spec.terminal else None)
        # R(e) = L L' + eps I: the lower triangle of L from the embedding.
        self.tril = torch.tril_indices(m, m)
        self.control_head = nn.Linear(d, self.tril.shape[1])
        with torch.no_grad():
            self.control_head.weight.mul_(0.1)
            diag = self.tril[0] == self.tril[1]
            bias = torch.zeros(self.tril.shape[1])
            bias[diag] = math.log(math.e - 1.0)  # softplus^-1(1): R starts near I
            self.control_head.bias.copy_(bias)
        self.register_buffer("state_mean", torch.zeros(n))
        self.register_buffer("state_std", torch.ones(n))
        self.register_buffer("rel_std", torch.ones(n))
        self.register_buffer("control_std", torch.ones(m))
        self.register_buffer("goal_std", torch.ones(2))
        if spec.anchored:
            self.register_buffer("anchor_std", torch.ones(n))

    # ---- normalisation -----------------------------------------------------------
    @torch.no_grad()
    def fit_normalisation(self, states: Tensor, controls: Tensor,
                          goals: Tensor | None = None) -> None:
        """Set the statistics from states (..., N, n), controls (..., N, m) and goals
        (..., N, 2) of the training data."""
        n = self.spec.state_dim
        s = states.reshape(-1, n).to(self.state_mean)
        self.state_mean.copy_(s.mean(0))
        self.state_std.copy_(s.std(0).clamp(min=1e-3))
        if states.shape[-2] > 1:
            N = states.shape[-2]
            rel = states.unsqueeze(-2) - states.unsqueeze(-3)
            mask = ~torch.eye(N, dtype=torch.bool, device=states.device)
            r = rel[..., mask, :].reshape(-1, n).to(self.rel_std)
            self.rel_std.copy_(r.std(0).clamp(min=1e-3))
        self.control_std.copy_(controls.reshape(-1, self.spec.control_dim).to(
            self.control_std).std(0).clamp(min=1e-3))
        if goals is not None:
            p = states[..., list(self.spec.position)]
            off = (goals.unsqueeze(-3) - p).reshape(-1, 2).to(self.goal_std)
            self.goal_std.copy_(off.std(0).clamp(min=1e-3))
        if self.spec.anchored:  # states (E, T+1, N, n): offsets from each episode's start
            off = (states - states[:, :1]).reshape(-1, n).to(self.anchor_std)
            self.anchor_std.copy_(off.std(0).clamp(min=1e-3))

    # ---- the pieces of (1) -------------------------------------------------------
    def control_matrix(self, e: Tensor) -> Tensor:
        """R(e) (..., m, m) in normalised control units, positive definite."""
        m = self.spec.control_dim
        raw = self.control_head(e)
        diag = self.tril[0] == self.tril[1]
        raw = torch.where(diag.to(raw.device), nn.functional.softplus(raw), raw)
        L = raw.new_zeros(*raw.shape[:-1], m, m)
        L[..., self.tril[0], self.tril[1]] = raw
        eye = torch.eye(m, dtype=raw.dtype, device=raw.device)
        return L @ L.transpose(-1, -2) + self.spec.control_floor * eye

    def _self_inputs(self, x: Tensor, goal: Tensor | None,
                     anchor: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Self-term inputs v (..., p) and their constant Jacobian (p, n) in x_i."""
        n = self.spec.state_dim
        J = torch.diag(1.0 / self.state_std)
        v = (x - self.state_mean) / self.state_std
        if self.spec.goal_conditioned:
            if goal is None:
                raise ShapeError("the goal-conditioned cost needs the agents' goals")
            pos = list(self.spec.position)
            v = torch.cat([v, (goal - x[..., pos]) / self.goal_std], dim=-1)
            Jg = x.new_zeros(2, n)
            Jg[0, pos[0]] = -1.0 / self.goal_std[0]
            Jg[1, pos[1]] = -1.0 / self.goal_std[1]
            J = torch.cat([J, Jg], dim=0)
        if self.spec.anchored:
            if anchor is None:
                raise ShapeError("the anchored cost needs the agents' first states (anchors)")
            v = torch.cat([v, (x - anchor) / self.anchor_std], dim=-1)
            J = torch.cat([J, torch.diag(1.0 / self.anchor_std)], dim=0)
        return v, J

    def _pair_inputs(self, delta: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Pair inputs (w, q) (..., n+1) of relative states delta (..., n), their
        Jacobian (..., n, n+1) and Hessian (..., n, n, n+1) in delta."""
        n = self.spec.state_dim
        pos = list(self.spec.position)
        w = delta / self.rel_std
        wp = w[..., pos]
        s = 1.0 + (wp * wp).sum(-1)
        q = s.rsqrt()
        # dq/dw_p = -s^-3/2 w_p, d2q/dw_p2 = -s^-3/2 I + 3 s^-5/2 w_p w_p'
        inv = 1.0 / self.rel_std
        J = torch.diag(inv).expand(*delta.shape[:-1], n, n)
        dq = delta.new_zeros(*delta.shape)
        dq[..., pos] = -(s ** -1.5).unsqueeze(-1) * wp * inv[pos]
        J = torch.cat([J, dq.unsqueeze(-1)], dim=-1)
        K = delta.new_zeros(*delta.shape[:-1], n, n, n + 1)
        s15, s25 = (s ** -1.5)[..., None, None], (s ** -2.5)[..., None, None]
        eye2 = torch.eye(2, dtype=delta.dtype, device=delta.device)
        kp = -s15 * eye2 + 3.0 * s25 * (wp.unsqueeze(-1) * wp.unsqueeze(-2))
        kp = kp * (inv[pos].unsqueeze(-1) * inv[pos].unsqueeze(-2))
        Kq = delta.new_zeros(*delta.shape[:-1], n, n)
        for a in range(2):
            for b in range(2):
                Kq[..., pos[a], pos[b]] = kp[..., a, b]
        K = torch.cat([K[..., :n], Kq.unsqueeze(-1)], dim=-1)
        return torch.cat([w, q.unsqueeze(-1)], dim=-1), J, K

    # ---- values and expansions ---------------------------------------------------
    def value(self, x: Tensor, u: Tensor | None, e: Tensor,
              goal: Tensor | None = None, anchor: Tensor | None = None) -> Tensor:
        """Every agent's cost (S, N) at joint states x (S, N, n), controls u (S, N, m)
        (None: the terminal step) with embeddings e (S, N, d), goals (S, N, 2) and
        anchors (S, N, n)."""
        S, N, n = x.shape
        v, _ = self._self_inputs(x, goal, anchor)
        if u is None:
            if self.terminal_net is not None:
                return self.terminal_net(v, e)
            return 0.0 * x.sum(-1)  # zero, but a function of x (the solver differentiates it)
        c = self.self_net(v, e)
        if N > 1:
            o = _others(N, x.device)
            delta = x[:, o] - x.unsqueeze(-2)  # (S, N, N-1, n)
            w, _, _ = self._pair_inputs(delta)
            c = c + self.pair_net(w, e.unsqueeze(-2).expand(S, N, N - 1, -1)).sum(-1)
        un = u / self.control_std
        R = self.control_matrix(e)
        return c + 0.5 * torch.einsum("sni,snij,snj->sn", un, R, un)

    def expansion(self, x: Tensor, u: Tensor | None, e: Tensor,
                  goal: Tensor | None = None, anchor: Tensor | None = None) -> Expansion:
        """Values and derivatives (:class:`Expansion`) of every agent's stage cost (u
        given) or terminal cost (u None) at x (S, N, n), e (S, N, d), goals (S, N, 2),
        anchors (S, N, n)."""
        S, N, n = x.shape
        m = self.spec.control_dim
        v, Jv = self._self_inputs(x, goal, anchor)
        Jv = Jv.t()  # (n, p), the same for every sample
        terminal = u is None
        net = self.terminal_net if terminal else self.self_net
        g = x.new_zeros(S, N, N, n)
        # Hessian blocks (S, agent i, block row a, block col b, n, n): the agent axes are
        # adjacent so that advanced indexing keeps them in place.
        H = x.new_zeros(S, N, N, N, n, n)
        ar = torch.arange(N, device=x.device)
        if net is None:  # no terminal cost
            val = x.new_zeros(S, N)
        else:
            val, gs, hs = net.derivatives(v.reshape(S * N, -1), e.reshape(S * N, -1), Jv)
            val = val.reshape(S, N)
            g[:, ar, ar] = gs.reshape(S, N, n)
            H[:, ar, ar, ar] = hs.reshape(S, N, n, n)
        if not terminal and N > 1:
            o = _others(N, x.device)
            delta = x[:, o] - x.unsqueeze(-2)  # (S, N, N-1, n): x_j - x_i
            w, Jw, Kw = self._pair_inputs(delta)
            J = N - 1
            ep = e.unsqueeze(-2).expand(S, N, J, -1)
            pv, pg, ph = self.pair_net.derivatives(
                w.reshape(-1, n + 1), ep.reshape(-1, ep.shape[-1]),
                Jw.reshape(-1, n, n + 1), Kw.reshape(-1, n, n, n + 1))
            pv, pg, ph = pv.reshape(S, N, J), pg.reshape(S, N, J, n), ph.reshape(S, N, J, n, n)
            val = val + pv.sum(-1)
            # delta = x_j - x_i: d/dx_j = +, d/dx_i = -; Hessian +ph on ii and jj, -ph on ij, ji.
            ii = ar.unsqueeze(1).expand(N, J)
            g[:, ar, ar] = g[:, ar, ar] - pg.sum(2)
            g[:, ii, o] = g[:, ii, o] + pg
            H[:, ar, ar, ar] = H[:, ar, ar, ar] + ph.sum(2)
            H[:, ii, o, o] = H[:, ii, o, o] + ph
            H[:, ii, ii, o] = H[:, ii, ii, o] - ph
            H[:, ii, o, ii] = H[:, ii, o, ii] - ph
        H = H.permute(0, 1, 2, 4, 3, 5)
        R = self.control_matrix(e)  # (S, N, m, m), normalised
        scale = 1.0 / self.control_std
        Rp = R * (scale.unsqueeze(-1) * scale.unsqueeze(-2))  # physical units
        r = None
        if not terminal:
            assert u is not None
            r = (Rp @ u.unsqueeze(-1)).squeeze(-1)
            val = val + 0.5 * (u * r).sum(-1)
        if m == 0:  # pragma: no cover
            raise ShapeError("controls must have at least one entry")
        return Expansion(
            value=val,
            state_gradient=g.reshape(S, N, N * n),
            state_hessian=H.reshape(S, N, N * n, N * n),
            control_gradient=r,
            control_hessian=Rp,
        )


class GameCost:
    """Agent ``agent``'s learned stage cost, a madg ``Cost``:
    (x (S, N n) joint, u (S, N m) joint or None, t (S,), params) -> (S,), with the
    agent's embedding ``params["embedding"]`` (S, d) (and ``params["goal"]`` (S, 2) in
    the goal-conditioned mode, ``params["anchor"]`` (S, n), its first state, in the
    anchored mode). The other agents' embeddings do not enter agent i's
    cost. Runs in the network's dtype and returns the solver's."""

    def __init__(self, net: GameCostNet, agent: int, num_agents: int) -> None:
        if not 0 <= agent < num_agents:
            raise InvalidValueError(f"agent {agent} out of range for {num_agents} agents")
        self.net, self.agent, self.num_agents = net, agent, num_agents

    def __call__(self, x: Tensor, u: Tensor | None, t: Tensor, params: Params) -> Tensor:
        net, i, N = self.net, self.agent, self.num_agents
        dtype = net.state_mean.dtype
        S = x.shape[0]
        xs = x.to(dtype).reshape(S, N, -1)
        e = params["embedding"].to(dtype).unsqueeze(1).expand(S, N, -1)
        gs, an = self._context(params, S, N, dtype)
        us = None if u is None else u.to(dtype).reshape(S, N, -1)
        # Only agent i's row is used: every agent's row is computed with e_i, cheap at N <= 4.
        return net.value(xs, us, e, gs, an)[:, i].to(x.dtype)

    @staticmethod
    def _context(params: Params, S: int, N: int,
                 dtype: torch.dtype) -> tuple[Tensor | None, Tensor | None]:
        """This agent's goal (S, N, 2) and anchor (S, N, n), each for every row, or None."""
        out = []
        for key in ("goal", "anchor"):
            v = params.get(key)
            out.append(None if v is None else v.to(dtype).unsqueeze(1).expand(S, N, -1))
        return out[0], out[1]

    @torch.no_grad()
    def quadratize(self, x: Tensor, u: Tensor | None, t: Tensor,
                   params: Params) -> tuple[Tensor, Tensor]:
        """Gradient (S, D) and Hessian (S, D, D) of this cost over z = (x, u) joint (D =
        N n + N m; over x alone at the terminal step), from the networks' exact
        forward-mode expansion; the solver uses it in place of autodiff."""
        net, i, N = self.net, self.agent, self.num_agents
        dtype = net.state_mean.dtype
        S = x.shape[0]
        xs = x.to(dtype).reshape(S, N, -1)
        n = xs.shape[-1]
        e = params["embedding"].to(dtype).unsqueeze(1).expand(S, N, -1)
        gs, an = self._context(params, S, N, dtype)
        us = None if u is None else u.to(dtype).reshape(S, N, -1)
        ex = net.expansion(xs, us, e, gs, an)
        gx, hx = ex.state_gradient[:, i], ex.state_hessian[:, i]
        if us is None:
            return gx.to(x.dtype), hx.to(x.dtype)
        assert ex.control_gradient is not None
        m = us.shape[-1]
        D = N * n + N * m
        g = gx.new_zeros(S, D)
        h = gx.new_zeros(S, D, D)
        g[:, : N * n] = gx
        h[:, : N * n, : N * n] = hx
        c = slice(N * n + i * m, N * n + (i + 1) * m)
        g[:, c] = ex.control_gradient[:, i]
        h[:, c, c] = ex.control_hessian[:, i]
        return g.to(x.dtype), h.to(x.dtype)
