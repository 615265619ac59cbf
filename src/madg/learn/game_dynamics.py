"""The learned game's dynamics when the data's are unknown (issue 12, part 2).

:class:`LearnedDynamics` is a madg ``Dynamics`` (shared by all agents, Jacobians by
autograd, differentiable) around :class:`madg.learn.networks.DynamicsNet`. For data
without controls it is control-affine with an orthonormal control basis, so the latent
control of an observed step is a closed-form function of the network
(:meth:`LearnedDynamics.latent_controls`, u = sigma_u G(z)' (x' - x) / sigma_dx): no
free per-step parameters, the same map for training, new agents' prefixes and the
encoder. :func:`fit_dynamics` fits it to the transitions alone before the cost joins
(a few hundred full-batch steps), so the cost is never trained on the latent controls
of a random network.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

from madg.learn.networks import DynamicsNet


class LearnedDynamics(nn.Module):
    """Per-agent learned dynamics x' = x + sigma_dx * DynamicsNet((x - mu)/sigma, u/sigma_u)
    (two SiLU layers, residual). With ``control_affine`` the step is
    f(z) + G(z) u / sigma_u (``control_basis``: orthonormal G with the drift projected
    off its span, or the earlier unit columns; see :class:`DynamicsNet`)."""

    x_mean: Tensor
    x_std: Tensor
    dx_std: Tensor
    u_std: Tensor

    def __init__(self, n: int, m: int, dt: float, hidden: int = 64,
                 control_affine: bool = False, control_basis: str = "orthonormal") -> None:
        super().__init__()
        self._n, self._m, self.dt = n, m, dt
        self.control_affine = control_affine
        self.control_basis = control_basis
        self.position_indices = (0, 1)
        self.net = DynamicsNet(n, m, hidden, 2, "silu", layer_norm=False, residual=True,
                               control_affine=control_affine, control_basis=control_basis)
        for k, v in (("x_mean", torch.zeros(n)), ("x_std", torch.ones(n)),
                     ("dx_std", torch.ones(n)), ("u_std", torch.ones(m))):
            self.register_buffer(k, v)

    @property
    def state_dim(self) -> int:
        return self._n

    @property
    def control_dim(self) -> int:
        return self._m

    @torch.no_grad()
    def fit_normalisation(self, states: Tensor) -> None:
        n = self._n
        s = states.reshape(-1, n).to(self.x_mean)
        self.x_mean.copy_(s.mean(0))
        self.x_std.copy_(s.std(0).clamp(min=1e-3))
        dx = (states[:, 1:] - states[:, :-1]).reshape(-1, n).to(self.x_mean)
        self.dx_std.copy_(dx.std(0).clamp(min=1e-4))

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        dtype = self.x_mean.dtype
        xx, uu = x.to(dtype), u.to(dtype)
        step = self.net((xx - self.x_mean) / self.x_std, uu / self.u_std)
        return (xx + self.dx_std * step).to(x.dtype)

    def latent_controls(self, x: Tensor, x_next: Tensor) -> Tensor:
        """(..., m) the controls that best explain the steps x -> x_next (..., n) under
        this network (exact least squares of the control-affine step; for the
        orthonormal basis the motion along the control directions, in units of
        sigma_u). Differentiable in the network; callers detach where the controls are
        data."""
        dtype = self.x_mean.dtype
        xx, yy = x.to(dtype), x_next.to(dtype)
        if not self.control_affine:  # damped Gauss-Newton from zero
            return self._gauss_newton_controls(xx, yy).to(x.dtype)
        z = (xx - self.x_mean) / self.x_std
        u = self.net.controls_of(z, (yy - xx) / self.dx_std)
        return (u * self.u_std).to(x.dtype)

    def _gauss_newton_controls(self, x: Tensor, y: Tensor, iterations: int = 20,
                               damping: float = 1e-6) -> Tensor:
        shape = x.shape[:-1]
        xs, ys = x.reshape(-1, self._n).detach(), y.reshape(-1, self._n).detach()
        u = xs.new_zeros(xs.shape[0], self._m)
        eye = torch.eye(self._m, dtype=u.dtype, device=u.device)
        with torch.no_grad():
            for _ in range(iterations):
                _, B = self.jacobians(xs, u, create_graph=False)
                Bs = B / self.dx_std.unsqueeze(-1)
                r = (ys - self(xs, u)) / self.dx_std
                Bt = Bs.transpose(-1, -2)
                du = torch.linalg.solve(Bt @ Bs + damping * eye, (Bt @ r.unsqueeze(-1)))
                u = torch.where(torch.isfinite(du.squeeze(-1)), u + du.squeeze(-1), u)
        return u.detach().reshape(*shape, self._m)

    def jacobians(self, x: Tensor, u: Tensor, create_graph: bool = True
                  ) -> tuple[Tensor, Tensor]:
        """df/dx (S, n, n) and df/du (S, n, m), differentiable (create_graph) when the
        parameters require gradients and ``create_graph``."""
        with torch.enable_grad():
            xx = x.detach().requires_grad_(True) if not x.requires_grad else x
            uu = u.detach().requires_grad_(True) if not u.requires_grad else u
            y = self(xx, uu)
            build = create_graph and any(p.requires_grad for p in self.parameters())
            rows = [torch.autograd.grad(y[:, k].sum(), (xx, uu), create_graph=build,
                                        retain_graph=True) for k in range(self._n)]
        A = torch.stack([r[0] for r in rows], dim=1)
        B = torch.stack([r[1] for r in rows], dim=1)
        return A, B


def dynamics_loss(dyn: LearnedDynamics, x: Tensor, u: Tensor) -> Tensor:
    """The one-step dynamics loss: mean squared normalised residual of x (..., L+1, N, n)
    under controls u (..., L, N, m)."""
    pred = dyn(x[..., :-1, :, :], u)
    return (((pred - x[..., 1:, :, :]) / dyn.dx_std) ** 2).mean()


def latent_dynamics_loss(dyn: LearnedDynamics, x: Tensor, x_next: Tensor
                         ) -> tuple[Tensor, Tensor]:
    """(the dynamics loss at the latent controls of the steps x -> x_next (..., n), with
    the innovation gauge's penalty mean ||u||^2 where the basis has it; the latent
    controls, detached: data to the cost). The one place the gauge enters a loss."""
    u = dyn.latent_controls(x, x_next)
    loss = (((dyn(x, u.detach()) - x_next) / dyn.dx_std) ** 2).mean()
    if dyn.control_basis == "innovation":  # the gauge: the drift takes the mean motion
        loss = loss + (u ** 2).mean()
    return loss, u.detach()


def fit_dynamics(dyn: LearnedDynamics, states: Tensor, steps: int, lr: float,
                 tol: float = 1e-3, chunk: int = 50_000, seed: int = 0,
                 log: Callable[[str], None] | None = None) -> float:
    """Fit the latent-control dynamics to the transitions of states (E, T+1, N, n)
    alone: Adam on the dynamics loss at the latent controls of the current network,
    over all transitions (in chunks of ``chunk`` per step when there are more), until
    ``steps`` steps or the loss is below ``tol``. Returns the last loss."""
    x0 = states[:, :-1].reshape(-1, states.shape[-1])
    x1 = states[:, 1:].reshape(-1, states.shape[-1])
    S = x0.shape[0]
    if log and steps:
        log(f"dynamics warm-up: fitting the learned dynamics to {S} transitions "
            f"(up to {steps} steps)")
    opt = torch.optim.Adam(dyn.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seed)
    loss, done = float("nan"), 0
    while done < steps:
        done += 1
        idx = (torch.randint(S, (chunk,), generator=gen).to(x0.device) if chunk < S
               else slice(None))
        total, _ = latent_dynamics_loss(dyn, x0[idx], x1[idx])
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        loss = float(total.detach())
        if not math.isfinite(loss) or loss < tol:  # non-finite: the training reports it
            break
    if log and steps:
        log(f"dynamics warm-up: loss {loss:.4f} after {done} full-batch steps")
    return loss
