"""The learned cost and dynamics as madg game components.

:class:`LearnedCost` makes the trained CostNet, with an agent's embedding as its
private parameter ``params["embedding"]`` (S, d), a madg ``Cost``:
``(x (S, n) joint, u (S, M) joint or None, t (S,), params) -> (S,)``.
:class:`ModelDynamics` makes the model's dynamics (DynamicsNet, or the known model
it was trained with) a madg ``Dynamics``: ``state_dim``, ``control_dim``,
``__call__(x (S, n_i), u (S, m_i))``. Both convert to the network's dtype and back, so
they run inside the float64 solver; :func:`learned_game` assembles a whole game.

Note what the ECE loss makes CostNet: exp(-C_i(x, u_i)/tau) is the distribution of
agent i's control in state x, i.e. C_i plays the role of the agent's soft state-action
cost (cost-to-go included), not of a one-step stage cost. As a stage cost of a
T-step game it therefore counts the future again; short horizons (receding-horizon
use) follow the learned behaviour most closely.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from madg.errors import InvalidValueError
from madg.game.costs import Params
from madg.game.game import Agent, Game
from madg.learn.model import MADGModel


class LearnedCost:
    """Agent ``agent``'s learned cost, a madg Cost.

    Args:
        model: the trained model (its CostNet and normalisation).
        agent: the agent's index in the joint state.
        num_agents: N of the games it is used in (model-compatible).
        terminal: cost at the terminal step (u is None): "zero_control" evaluates the
            cost with a zero control, "none" gives 0.
    """

    def __init__(self, model: MADGModel, agent: int, num_agents: int | None = None,
                 terminal: str = "zero_control") -> None:
        if terminal not in ("zero_control", "none"):
            raise InvalidValueError(f"terminal must be 'zero_control' or 'none', got {terminal!r}")
        self.model, self.agent, self.terminal = model, agent, terminal
        self.num_agents = model.spec.num_agents if num_agents is None else num_agents
        model.check_agents(self.num_agents)
        if not 0 <= agent < self.num_agents:
            raise InvalidValueError(f"agent {agent} out of range for {self.num_agents} agents")

    def __call__(self, x: Tensor, u: Tensor | None, t: Tensor, params: Params) -> Tensor:
        model, i, N = self.model, self.agent, self.num_agents
        if u is None and self.terminal == "none":
            return x.sum(-1) * 0.0  # zero, but a function of x (the solver differentiates it)
        dtype = model.state_mean.dtype
        S = x.shape[0]
        n, m = model.spec.state_dim, model.spec.control_dim
        xs = x.to(dtype).reshape(S, N, n)
        e = params["embedding"].to(dtype)
        emb = e.new_zeros(S, N, e.shape[-1])
        emb[:, i] = e  # the other agents' embeddings do not enter agent i's cost
        ctx = model.cost_context(xs, emb)[:, i]
        ui = x.new_zeros(S, m, dtype=dtype) if u is None else u[:, i * m : (i + 1) * m].to(dtype)
        return model.cost(ctx, model.norm_control(ui)).to(x.dtype)


class ModelDynamics:
    """The model's per-agent dynamics as a madg Dynamics (shared by all agents)."""

    def __init__(self, model: MADGModel) -> None:
        self.model = model
        self.position_indices = (0, 1)

    @property
    def state_dim(self) -> int:
        return self.model.spec.state_dim

    @property
    def control_dim(self) -> int:
        return self.model.spec.control_dim

    @property
    def dt(self) -> float:
        return self.model.spec.dt

    def __call__(self, x: Tensor, u: Tensor) -> Tensor:
        dtype = self.model.state_mean.dtype
        nxt = self.model.step(x.to(dtype).unsqueeze(-2), u.to(dtype).unsqueeze(-2))
        return nxt.squeeze(-2).to(x.dtype)


def learned_game(
    model: MADGModel,
    embeddings: Tensor,
    horizon: int,
    dynamics: str = "model",
    terminal: str = "zero_control",
    extra_params: Mapping[str, Tensor] | None = None,
) -> Game:
    """A game whose agents have the learned cost with embeddings (B, N, d).

    Args:
        dynamics: "model" (the trained model's dynamics: DynamicsNet or the known model
            it used) or "known" (the data's madg.game dynamics model).
        extra_params: more per-agent parameters shared by all agents (rarely needed).
    """
    from madg.learn.model import known_dynamics

    B, N, _ = embeddings.shape
    if dynamics == "model":
        dyn = ModelDynamics(model)
    elif dynamics == "known":
        known = known_dynamics(model.spec.dynamics, model.spec.dt)
        if known is None:
            raise InvalidValueError(
                f"the model's data has no known dynamics ({model.spec.dynamics!r})")
        dyn = known  # type: ignore[assignment]
    else:
        raise InvalidValueError(f"dynamics must be 'model' or 'known', got {dynamics!r}")
    agents = tuple(
        Agent(dynamics=dyn, cost=LearnedCost(model, i, N, terminal), name=f"agent{i}")
        for i in range(N)
    )
    params = tuple(
        {"embedding": embeddings[:, i].detach().to(torch.float64), **(extra_params or {})}
        for i in range(N)
    )
    return Game(agents=agents, horizon=horizon, dt=model.spec.dt, params=params)
