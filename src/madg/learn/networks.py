"""The networks of the learned model (paper Sec. III, Fig. 1), batch-first.

All networks see normalised inputs (see :class:`madg.learn.model.MADGModel`, which owns
the normalisation statistics). Shapes: S samples, N agents, n state and m control size
per agent, d embedding size.

* :class:`JointPolicy`: joint state and every embedding -> every control (Fig. 1).
* :class:`EgoPolicy`: one network shared by all agents: ego state, ego embedding and the
  others (relative state, embedding) encoded and pooled -> ego control; any N.
* :class:`CostNet`: (ego state, joint state or pooled others, ego control, ego
  embedding) -> scalar, shared by all agents. Its hidden layers are smooth and its
  control derivatives (gradient, Hessian diagonal or full Hessian) are propagated in
  forward mode alongside the value, so the ECE loss needs no double backward.
* :class:`DynamicsNet`: (ego state, ego control) -> next ego state, shared by agents.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

from madg.errors import InvalidValueError
from madg.learn.config import Activation


def activation_module(name: Activation) -> nn.Module:
    return {"silu": nn.SiLU, "softplus": nn.Softplus, "tanh": nn.Tanh, "relu": nn.ReLU}[name]()


def activation_with_derivatives(name: str, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """sigma(z), sigma'(z), sigma''(z) elementwise."""
    if name == "silu":
        s = torch.sigmoid(z)
        a = z * s
        d1 = s * (1 + z * (1 - s))
        d2 = s * (1 - s) * (2 + z * (1 - 2 * s))
    elif name == "softplus":
        s = torch.sigmoid(z)
        a = nn.functional.softplus(z)
        d1 = s
        d2 = s * (1 - s)
    elif name == "tanh":
        a = torch.tanh(z)
        d1 = 1 - a * a
        d2 = -2 * a * d1
    elif name == "relu":
        a = torch.relu(z)
        d1 = (z > 0).to(z.dtype)
        d2 = torch.zeros_like(z)
    else:
        raise InvalidValueError(f"unknown activation {name!r}")
    return a, d1, d2


class MLP(nn.Module):
    """``layers`` hidden layers of width ``hidden`` then a linear output layer.

    ``out_scale`` scales the initial output weights (0 gives a network that starts at a
    constant output, e.g. the mean control)."""

    def __init__(
        self,
        in_dim: int,
        hidden: int,
        layers: int,
        out_dim: int,
        activation: Activation = "silu",
        layer_norm: bool = False,
        out_scale: float = 1.0,
    ) -> None:
        super().__init__()
        mods: list[nn.Module] = []
        width = in_dim
        for _ in range(layers):
            mods.append(nn.Linear(width, hidden))
            if layer_norm:
                mods.append(nn.LayerNorm(hidden))
            mods.append(activation_module(activation))
            width = hidden
        self.body = nn.Sequential(*mods)
        self.out = nn.Linear(width, out_dim)
        with torch.no_grad():
            self.out.weight.mul_(out_scale)
            if out_scale == 0:
                self.out.bias.zero_()

    def forward(self, x: Tensor) -> Tensor:
        return self.out(self.body(x))


def _others_index(N: int, device: torch.device) -> Tensor:
    """(N, N-1) indices of the other agents of each agent, in order."""
    idx = torch.arange(N, device=device)
    return torch.stack([torch.cat([idx[:i], idx[i + 1 :]]) for i in range(N)]) if N > 1 else (
        idx.new_zeros(N, 0)
    )


def relative_states(x: Tensor) -> Tensor:
    """x_j - x_i of the others j of each agent i: (..., N, n) -> (..., N, N-1, n)."""
    N = x.shape[-2]
    o = _others_index(N, x.device)
    return x[..., o, :] - x.unsqueeze(-2)


class Pool(nn.Module):
    """Combine per-other features (..., N, J, h) into (..., N, h): mean, max, or
    attention with a query from the ego features (..., N, q). J = 0 gives zeros."""

    def __init__(self, mode: str, hidden: int, query_dim: int) -> None:
        super().__init__()
        self.mode = mode
        if mode == "attention":
            self.query = nn.Linear(query_dim, hidden)
            self.key = nn.Linear(hidden, hidden)
        elif mode not in ("mean", "max"):
            raise InvalidValueError(f"unknown pooling {mode!r}")

    def forward(self, feats: Tensor, ego: Tensor) -> Tensor:
        if feats.shape[-2] == 0:
            return feats.new_zeros(*feats.shape[:-2], feats.shape[-1])
        if self.mode == "mean":
            return feats.mean(-2)
        if self.mode == "max":
            return feats.amax(-2)
        q = self.query(ego).unsqueeze(-2)  # (..., N, 1, h)
        k = self.key(feats)
        w = torch.softmax((q * k).sum(-1) / math.sqrt(k.shape[-1]), dim=-1)
        return (w.unsqueeze(-1) * feats).sum(-2)


class JointPolicy(nn.Module):
    """The paper's PolicyNet: (x (S, N, n), e (S, N, d)) -> u (S, N, m), fixed N."""

    def __init__(self, N: int, n: int, m: int, d: int, hidden: int, layers: int,
                 activation: Activation, layer_norm: bool) -> None:
        super().__init__()
        self.N, self.m = N, m
        self.net = MLP(N * (n + d), hidden, layers, N * m, activation, layer_norm, out_scale=0.1)

    def forward(self, x: Tensor, rel: Tensor, e: Tensor) -> Tensor:
        lead = x.shape[:-2]
        z = torch.cat([x.flatten(-2), e.flatten(-2)], dim=-1)
        return self.net(z).reshape(*lead, self.N, self.m)


class EgoPolicy(nn.Module):
    """Ego-centric PolicyNet shared by all agents: for agent i, encode each other j from
    (x_j - x_i, e_j), pool over j, and map (x_i, e_i, pooled) to u_i. Any N."""

    def __init__(self, n: int, m: int, d: int, hidden: int, layers: int,
                 activation: Activation, layer_norm: bool, pooling: str) -> None:
        super().__init__()
        self.encoder = MLP(n + d, hidden, 1, hidden, activation, layer_norm)
        self.pool = Pool(pooling, hidden, n + d)
        self.head = MLP(n + d + hidden, hidden, layers, m, activation, layer_norm, out_scale=0.1)

    def forward(self, x: Tensor, rel: Tensor, e: Tensor) -> Tensor:
        N = x.shape[-2]
        o = _others_index(N, x.device)
        ego = torch.cat([x, e], dim=-1)  # (..., N, n + d)
        others = torch.cat([rel, e[..., o, :]], dim=-1)  # (..., N, N-1, n + d)
        pooled = self.pool(self.encoder(others), ego)
        return self.head(torch.cat([ego, pooled], dim=-1))


class ControlMLP(nn.Module):
    """A smooth MLP f(features, u) -> scalar with its control derivatives in forward mode.

    The features enter the first layer through one linear map, the control u through
    another, so the control derivatives start from the constant matrix W_u and are
    propagated layer by layer: z' = W z_prev', z'' = W z_prev'', a' = s'(z) z',
    a'' = s''(z) z'^2 + s'(z) z'' (diagonal) or s''(z) z'_k z'_l + s'(z) z''_kl (full).
    This is exact and costs about 1 + 2m (diagonal) or 1 + m + m^2 (full) forward passes,
    with a first-order autograd graph (no double backward)."""

    def __init__(self, in_dim: int, m: int, hidden: int, layers: int, activation: str) -> None:
        super().__init__()
        self.activation = activation
        self.ctx_in = nn.Linear(in_dim, hidden)
        self.u_in = nn.Linear(m, hidden, bias=False)
        self.hidden = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(layers - 1))
        self.out = nn.Linear(hidden, 1)

    def forward(self, feats: Tensor, u: Tensor) -> Tensor:
        h = self.ctx_in(feats) + self.u_in(u)
        for layer in self.hidden:
            h = layer(_act(self.activation, h))
        return self.out(_act(self.activation, h)).squeeze(-1)

    def derivatives(self, feats: Tensor, u: Tensor, full: bool) -> tuple[Tensor, Tensor, Tensor]:
        # Derivatives are kept control-major, J (m, S, h) and K (m, S, h) or (m, m, S, h),
        # so each layer's propagation is one matmul with the layer's weight.
        z = self.ctx_in(feats) + self.u_in(u)  # (S, h)
        J = self.u_in.weight.t().unsqueeze(1)  # (m, 1, h): dz/du of the first layer
        K: Tensor | None = None  # second derivatives of z; zero for the first layer
        for layer in (*self.hidden, self.out):
            a, d1, d2 = activation_with_derivatives(self.activation, z)
            Ja = d1 * J
            Ka = d2 * J.unsqueeze(1) * J.unsqueeze(0) if full else d2 * J * J
            if K is not None:
                Ka = Ka + d1 * K
            Wt = layer.weight.t()
            z = layer(a)
            J, K = Ja @ Wt, Ka @ Wt
        assert K is not None
        c = z.squeeze(-1)
        g = J.squeeze(-1).t()  # (S, m)
        h = K.squeeze(-1).permute(2, 0, 1) if full else K.squeeze(-1).t()
        return c, g, h


class CostNet(nn.Module):
    """CostNet c(ego state, joint state | pooled others, ego control, ego embedding),
    one network shared by all agents; controls u in normalised units.

    ``form="quadratic"`` (default): a trunk phi = MLP(context) and
        c = b(phi) + 1/2 (u - mu(phi))' P(phi) (u - mu(phi)) + A tanh(f(phi, u) / A),
    P = L L' + p_min I with L lower triangular (softplus diagonal), f a smooth MLP: a
    state- and embedding-dependent minimiser and curvature (the exact ECE form of an
    LQ game) plus a bounded non-quadratic residual (|.| <= A = ``residual``). The bound
    keeps exp(-c/tau) normalisable: a flexible cost cannot hide deep wells away from the
    data, which the Laplace/importance-sampled likelihood would not see.
    ``form="mlp"``: c = f(context, u), a plain smooth MLP (the paper's literal form).

    Control derivatives (gradient, Hessian diagonal or full) come in forward mode
    (:meth:`derivatives`), so the ECE loss needs no double backward.
    ``control_prior`` k adds k/2 ||u||^2.
    """

    def __init__(self, N: int, n: int, m: int, d: int, hidden: int, layers: int,
                 activation: Activation, context: str, pooling: str,
                 control_prior: float = 0.0, form: str = "quadratic",
                 residual: float = 1.0) -> None:
        super().__init__()
        self.N, self.m, self.context_mode, self.activation = N, m, context, activation
        self.control_prior, self.form, self.residual = float(control_prior), form, float(residual)
        if context == "joint":
            ctx_dim = n + N * n + d
            self.encoder: MLP | None = None
        elif context == "pooled":
            self.encoder = MLP(n, hidden, 1, hidden, activation)
            self.pool = Pool(pooling, hidden, n + d)
            ctx_dim = n + hidden + d
        else:
            raise InvalidValueError(f"unknown cost context {context!r}")
        self.f: ControlMLP | None = None
        if form == "mlp":
            self.f = ControlMLP(ctx_dim, m, hidden, layers, activation)
        elif form == "quadratic":
            mods: list[nn.Module] = []
            width = ctx_dim
            for _ in range(layers):
                mods += [nn.Linear(width, hidden), activation_module(activation)]
                width = hidden
            self.trunk = nn.Sequential(*mods)
            self.mu = nn.Linear(width, m)
            self.chol = nn.Linear(width, m * (m + 1) // 2)
            self.bias = nn.Linear(width, 1)
            with torch.no_grad():  # start at P = I around the mean control
                self.mu.weight.mul_(0.1)
                self.mu.bias.zero_()
                self.chol.weight.mul_(0.1)
                self.chol.bias.zero_()
                self.chol.bias[:m] = math.log(math.e - 1.0)  # softplus^-1(1)
            self.f = ControlMLP(width, m, hidden, 1, activation) if residual > 0 else None
            rows, cols = torch.tril_indices(m, m)
            diag = rows == cols
            # diagonal entries first in the head's output, then the strict lower part
            order = torch.cat([torch.nonzero(diag).flatten(), torch.nonzero(~diag).flatten()])
            self.register_buffer("tril_rows", rows[order], persistent=False)
            self.register_buffer("tril_cols", cols[order], persistent=False)
        else:
            raise InvalidValueError(f"unknown cost form {form!r}; choose 'quadratic' or 'mlp'")

    p_min = 1e-3

    def context(self, x: Tensor, rel: Tensor, e: Tensor) -> Tensor:
        """Per-agent context features (..., N, c) from normalised states x (..., N, n),
        relative states rel (..., N, N-1, n) and embeddings e (..., N, d)."""
        if self.encoder is None:
            N = x.shape[-2]
            joint = x.flatten(-2).unsqueeze(-2).expand(*x.shape[:-2], N, -1)
            return torch.cat([x, joint, e], dim=-1)
        pooled = self.pool(self.encoder(rel), torch.cat([x, e], dim=-1))
        return torch.cat([x, pooled, e], dim=-1)

    def _quadratic(self, ctx: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """phi (..., h), minimiser mu (..., m), precision P (..., m, m), offset b (...)."""
        phi = self.trunk(ctx)
        m = self.m
        raw = self.chol(phi)
        vals = torch.cat([nn.functional.softplus(raw[..., :m]), raw[..., m:]], dim=-1)
        Lc = phi.new_zeros(*phi.shape[:-1], m, m)
        Lc = _fill_tril(Lc, self.tril_rows, self.tril_cols, vals)  # type: ignore[arg-type]
        eye = torch.eye(m, dtype=phi.dtype, device=phi.device)
        P = Lc @ Lc.transpose(-1, -2) + self.p_min * eye
        return phi, self.mu(phi), P, self.bias(phi).squeeze(-1)

    def forward(self, ctx: Tensor, u: Tensor) -> Tensor:
        """Cost (...,) of normalised controls u (..., m) in context ctx (...', c) (the
        leading shapes broadcast, e.g. ctx (S, 1, c) with u (S, K, m))."""
        if self.form == "mlp":
            assert self.f is not None
            c = self.f(ctx, u)
        else:
            phi, mu, P, b = self._quadratic(ctx)
            dlt = u - mu
            c = b + 0.5 * (dlt.unsqueeze(-2) @ P @ dlt.unsqueeze(-1)).squeeze(-1).squeeze(-1)
            if self.f is not None:
                A = self.residual
                c = c + A * torch.tanh(self.f(phi, u) / A)
        if self.control_prior:
            c = c + 0.5 * self.control_prior * (u * u).sum(-1)
        return c

    def derivatives(
        self, ctx: Tensor, u: Tensor, hessian: str = "diagonal"
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Cost (S,), control gradient (S, m) and control Hessian, diagonal (S, m) or
        full (S, m, m), at normalised controls u (S, m); every output is differentiable
        in the parameters and in (ctx, u)."""
        if hessian not in ("diagonal", "full"):
            raise InvalidValueError(f"hessian must be 'diagonal' or 'full', got {hessian!r}")
        full = hessian == "full"
        m = self.m
        eye = torch.eye(m, dtype=u.dtype, device=u.device)
        if self.form == "mlp":
            assert self.f is not None
            c, g, h = self.f.derivatives(ctx, u, full)
        else:
            phi, mu, P, b = self._quadratic(ctx)
            dlt = u - mu
            Pd = (P @ dlt.unsqueeze(-1)).squeeze(-1)
            c = b + 0.5 * (dlt * Pd).sum(-1)
            g = Pd
            h = P if full else torch.diagonal(P, dim1=-2, dim2=-1)
            if self.f is not None:
                A = self.residual
                fv, fg, fh = self.f.derivatives(phi, u, full)
                t = torch.tanh(fv / A)
                s1 = 1 - t * t  # d tanh(f/A) A / df
                s2 = -2 * t * s1 / A
                c = c + A * t
                g = g + s1.unsqueeze(-1) * fg
                if full:
                    outer = fg.unsqueeze(-1) * fg.unsqueeze(-2)
                    h = h + s1[:, None, None] * fh + s2[:, None, None] * outer
                else:
                    h = h + s1.unsqueeze(-1) * fh + s2.unsqueeze(-1) * fg * fg
        if self.control_prior:
            k = self.control_prior
            c = c + 0.5 * k * (u * u).sum(-1)
            g = g + k * u
            h = h + k * (eye if full else 1.0)
        return c, g, h


def _fill_tril(L: Tensor, rows: Tensor, cols: Tensor, vals: Tensor) -> Tensor:
    """L (..., m, m) with L[..., rows[k], cols[k]] = vals[..., k] (out of place)."""
    m = L.shape[-1]
    flat = L.reshape(*L.shape[:-2], m * m)
    idx = (rows * m + cols).expand(*vals.shape)
    return flat.scatter(-1, idx, vals).reshape(L.shape)


def _act(name: str, z: Tensor) -> Tensor:
    """sigma(z) by name, without building a module."""
    if name == "silu":
        return nn.functional.silu(z)
    if name == "softplus":
        return nn.functional.softplus(z)
    if name == "tanh":
        return torch.tanh(z)
    return torch.relu(z)


class DynamicsNet(nn.Module):
    """DynamicsNet: normalised (x_i (..., n), u_i (..., m)) -> (..., n), shared by all
    agents; the model turns the output into the next state (residual or absolute).

    ``control_affine``: the output is f(x) + G(x) u (G_raw = G_0 + MLP(x)), so the
    control response has unit scale by construction (latent controls cannot shrink into
    a tiny Jacobian while f(x) absorbs the motion). ``control_basis``:

    * ``"orthonormal"`` (default): G is G_raw orthonormalised (Gram-Schmidt), the drift
      projected off its span, f = (I - G G') f_raw; so ||G u|| = ||u|| and the control of
      an output y is u = G' y (:meth:`controls_of`), the motion along the control
      directions (the latent controls' gauge fixed: with unit columns alone it is free,
      and fitted latent controls grew to ~10 units cancelling near-parallel columns).
    * ``"innovation"``: G orthonormal, the drift free, u = G' (y - f); the caller's
      penalty on u sets the gauge (the mean motion in the drift).
    * ``"unit"``: unit-length columns, the drift free (checkpoints without the field).
    Twice differentiable where the columns of G_raw are linearly independent."""

    def __init__(self, n: int, m: int, hidden: int, layers: int, activation: Activation,
                 layer_norm: bool, residual: bool, control_affine: bool = False,
                 control_basis: str = "orthonormal") -> None:
        super().__init__()
        if control_basis not in ("orthonormal", "innovation", "unit"):
            raise InvalidValueError(f"unknown control_basis {control_basis!r}")
        self.residual = residual
        self.control_affine = control_affine
        self.control_basis = control_basis
        self.n, self.m = n, m
        if control_affine:
            self.net = MLP(n, hidden, layers, n, activation, layer_norm,
                           out_scale=0.1 if residual else 1.0)
            self.gain = MLP(n, hidden, layers, n * m, activation, layer_norm, out_scale=0.1)
            g0 = torch.randn(n, m)
            self.gain0 = nn.Parameter(g0 / g0.norm(dim=0, keepdim=True))
        else:
            self.net = MLP(n + m, hidden, layers, n, activation, layer_norm,
                           out_scale=0.1 if residual else 1.0)

    def control_matrix(self, x: Tensor) -> Tensor:
        """(..., n, m) G(x): orthonormal columns, or columns of unit norm (``"unit"``
        basis); ``control_affine`` only."""
        G = self.gain0 + self.gain(x).reshape(*x.shape[:-1], self.n, self.m)
        if self.control_basis == "unit":
            return G / G.norm(dim=-2, keepdim=True).clamp(min=1e-6)
        cols: list[Tensor] = []
        for j in range(self.m):  # modified Gram-Schmidt (smooth, m is small)
            c = G[..., j]
            for q in cols:
                c = c - (q * c).sum(-1, keepdim=True) * q
            cols.append(c / c.norm(dim=-1, keepdim=True).clamp(min=1e-6))
        return torch.stack(cols, dim=-1)

    def drift_and_gain(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(f(x) (..., n), G(x) (..., n, m)) of the control-affine output f + G u."""
        G = self.control_matrix(x)
        f = self.net(x)
        if self.control_basis == "orthonormal":  # the drift off the control directions
            return f - (G @ (G.transpose(-1, -2) @ f.unsqueeze(-1))).squeeze(-1), G
        return f, G

    def controls_of(self, x: Tensor, y: Tensor) -> Tensor:
        """(..., m) the u whose output f(x) + G(x) u is closest to y (..., n) (least
        squares): the latent control of an observed step (``control_affine`` only)."""
        if not self.control_affine:
            raise InvalidValueError("controls_of needs the control-affine network")
        f, G = self.drift_and_gain(x)
        r, Gt = (y - f).unsqueeze(-1), G.transpose(-1, -2)
        if self.control_basis != "unit":
            return (Gt @ r).squeeze(-1)
        eye = torch.eye(self.m, dtype=G.dtype, device=G.device)
        return torch.linalg.solve(Gt @ G + 1e-9 * eye, Gt @ r).squeeze(-1)

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        if self.control_affine:
            f, G = self.drift_and_gain(x)
            return f + (G @ u.unsqueeze(-1)).squeeze(-1)
        return self.net(torch.cat([x, u], dim=-1))


class FunctionPolicy(nn.Module):
    """A known policy in place of PolicyNet: ``fn(x, rel, e) -> u`` on normalised
    states (..., N, n), relative states (..., N, N-1, n), embeddings (..., N, d),
    returning normalised controls (..., N, m)."""

    def __init__(self, fn: Callable[[Tensor, Tensor, Tensor], Tensor]) -> None:
        super().__init__()
        self.fn = fn

    def forward(self, x: Tensor, rel: Tensor, e: Tensor) -> Tensor:
        return self.fn(x, rel, e)


class FunctionCost(nn.Module):
    """A known cost in place of CostNet: ``fn(ctx, u) -> (S,)`` with the joint context
    of :class:`CostNet` (ego state, joint state, ego embedding; normalised) and
    normalised controls u (S, m). Control derivatives come from autograd (double
    backward), so ``fn`` must be twice differentiable in u."""

    def __init__(self, fn: Callable[[Tensor, Tensor], Tensor]) -> None:
        super().__init__()
        self.fn = fn

    def context(self, x: Tensor, rel: Tensor, e: Tensor) -> Tensor:
        N = x.shape[-2]
        joint = x.flatten(-2).unsqueeze(-2).expand(*x.shape[:-2], N, -1)
        return torch.cat([x, joint, e], dim=-1)

    def forward(self, ctx: Tensor, u: Tensor) -> Tensor:
        return self.fn(ctx, u)

    def derivatives(self, ctx: Tensor, u: Tensor, hessian: str = "diagonal"
                    ) -> tuple[Tensor, Tensor, Tensor]:
        with torch.enable_grad():
            uu = u if u.requires_grad else u.detach().requires_grad_(True)
            c = self.fn(ctx, uu)
            (g,) = torch.autograd.grad(c.sum(), uu, create_graph=True)
            rows = [torch.autograd.grad(g[:, k].sum(), uu, create_graph=True)[0]
                    for k in range(u.shape[-1])]
        H = torch.stack(rows, dim=-2)
        return c, g, (torch.diagonal(H, dim1=-2, dim2=-1) if hessian == "diagonal" else H)
