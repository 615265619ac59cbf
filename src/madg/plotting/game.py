"""The learned game cost as a heat map (issue 12, part 6).

One agent's stage cost over a grid of its positions (its velocity and the other agents'
states held at one step of an episode), from the learned game
(:class:`madg.learn.game_train.GameModel`), beside the true cost of the game that
generated the data where it is known (the scenario's game with the episode's private
parameters, :meth:`madg.data.scenarios.Scenario.game_for`). Both are shown relative to
their minimum over the grid (a cost's offset does not change the game). Matplotlib with
the Agg backend; the file is written atomically.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torch import Tensor  # noqa: E402

from madg.data.dataset import Dataset  # noqa: E402
from madg.errors import InvalidValueError, MadgError  # noqa: E402
from madg.plotting._save import save_figure  # noqa: E402


def episode_embeddings(model: Any, data: Dataset, episode: int) -> Tensor:
    """(N, d) embeddings of an episode's agents: the trained ones for a training
    episode, else fitted on the whole episode by the equilibrium likelihood."""
    train = torch.nonzero(data.split == 0).flatten()
    hit = torch.nonzero(train == episode).flatten()
    if hit.numel() and hit.item() < model.embeddings.shape[0] and (
            data.num_agents == model.embeddings.shape[1]):
        return model.embeddings[int(hit.item())]
    from madg.evaluate.protocol import PredictionInfo
    from madg.learn.game_predictor import GamePredictor

    info = PredictionInfo(observed=data.horizon, steps=0, dt=data.dt, dynamics=data.dynamics,
                          scenario=data.scenario, episodes=torch.tensor([episode]),
                          controls=None if data.controls is None
                          else data.controls[episode:episode + 1])
    predictor = GamePredictor(model, data=data)
    goals = predictor._goals(info)
    return predictor.fit_embeddings(data.states[episode:episode + 1], info, goals)[0]


def cost_grids(model: Any, data: Dataset, episode: int, step: int, agent: int = 0,
               resolution: int = 81, margin: float = 2.0
               ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """Grid axes gx (G,), gy (G,), the learned cost (G, G) (rows y, columns x) and the
    true cost (G, G) or None, of ``agent`` at ``step`` of ``episode``."""
    E, T1, N = data.num_episodes, data.horizon + 1, data.num_agents
    if not 0 <= episode < E:
        raise InvalidValueError(f"episode {episode} out of range (0..{E - 1})")
    if not 0 <= step < T1 - 1:
        raise InvalidValueError(f"step {step} out of range (0..{T1 - 2}: a stage cost)")
    if not 0 <= agent < N:
        raise InvalidValueError(f"agent {agent} out of range (0..{N - 1})")
    if resolution < 2:
        raise InvalidValueError("resolution must be >= 2")
    net = model.cost
    px, py = net.spec.position
    xs = data.states[episode]  # (T+1, N, n)
    pos = xs[..., [px, py]].reshape(-1, 2)
    lo, hi = pos.min(0).values - margin, pos.max(0).values + margin
    gx = torch.linspace(float(lo[0]), float(hi[0]), resolution)
    gy = torch.linspace(float(lo[1]), float(hi[1]), resolution)
    G = resolution * resolution
    X, Y = torch.meshgrid(gx, gy, indexing="xy")  # (G, G): rows y
    joint = xs[step].unsqueeze(0).repeat(G, 1, 1).to(torch.float64)  # (G, N, n)
    joint[:, agent, px] = X.flatten().to(joint)
    joint[:, agent, py] = Y.flatten().to(joint)

    e = episode_embeddings(model, data, episode).detach()
    m = model.control_dim
    dtype = net.state_mean.dtype
    goals = None
    if net.spec.goal_conditioned:
        goals = data.params["goal"][episode].to(dtype).unsqueeze(0).expand(G, N, 2)
    anchors = None
    if net.spec.anchored:  # every row is agent i's cost: its own first state for all
        anchors = xs[0, agent].to(dtype).expand(G, N, -1)
    with torch.no_grad():
        learned = net.value(joint.to(dtype), joint.new_zeros(G, N, m).to(dtype),
                            e.to(dtype).unsqueeze(0).expand(G, N, -1), goals,
                            anchors)[:, agent]
    learned = learned.reshape(resolution, resolution).double()
    return gx, gy, learned - learned.min(), _true_cost(data, episode, step, agent, joint)


def _true_cost(data: Dataset, episode: int, step: int, agent: int,
               joint: Tensor) -> Tensor | None:
    """The data's own game's stage cost of ``agent`` at the joint states (G, N, n), or
    None where the data's game is not known."""
    from madg.data.scenarios import get_scenario

    try:
        game = get_scenario(data.scenario).game_for(data, episodes=torch.tensor([episode]))
    except (MadgError, KeyError, ValueError):  # no scenario, no spec, no weights
        return None
    G, N, n = joint.shape
    M = sum(a.dynamics.control_dim for a in game.agents)
    params = {k: v.expand(G, *v.shape[1:]) for k, v in game.params[agent].items()}
    t = torch.full((G,), step, dtype=torch.long)
    with torch.no_grad():
        c = game.agents[agent].cost(joint.reshape(G, N * n), joint.new_zeros(G, M), t, params)
    res = int(round(G ** 0.5))
    c = c.reshape(res, res).double()
    return c - c.min()


def plot_game_cost(model: Any, data: Dataset, path: Path, episode: int = 0, step: int = 0,
                   agent: int = 0, resolution: int = 81, margin: float = 2.0) -> Path:
    """Draw ``agent``'s learned stage cost over its positions at ``step`` of ``episode``
    (the others placed where they are), beside the true cost where the data has it;
    write the PNG to ``path``."""
    gx, gy, learned, true = cost_grids(model, data, episode, step, agent, resolution, margin)
    panels = [("learned game cost", learned)] + ([("true cost (the data's game)", true)]
                                                 if true is not None else [])
    fig, axes = plt.subplots(1, len(panels), figsize=(5.6 * len(panels), 5.0), squeeze=False)
    px, py = model.cost.spec.position
    xs = data.states[episode]
    N = data.num_agents
    colours = plt.get_cmap("tab10")
    extent = (float(gx[0]), float(gx[-1]), float(gy[0]), float(gy[-1]))
    for ax, (title, grid) in zip(axes[0], panels, strict=True):
        # A high quantile caps the colour scale: a collision term's peak would
        # otherwise flatten the rest of the map.
        top = float(torch.quantile(grid.flatten(), 0.98))
        im = ax.imshow(grid.numpy(), origin="lower", extent=extent, cmap="viridis",
                       vmin=0.0, vmax=max(top, 1e-9), aspect="equal")
        ax.contour(gx.numpy(), gy.numpy(), grid.numpy(),
                   levels=torch.linspace(0.0, max(top, 1e-9), 12)[1:].tolist(),
                   colors="white", linewidths=0.4, alpha=0.6)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="cost - min (capped at 98 %)")
        for j in range(N):
            c = colours(j % 10)
            ax.plot(xs[:, j, px], xs[:, j, py], "--", color=c, lw=1.0, alpha=0.8)
            ax.plot(float(xs[0, j, px]), float(xs[0, j, py]), "^", color=c, ms=6,
                    mec="black", mew=0.5)  # the path's start
            marker = "*" if j == agent else "o"
            ax.plot(float(xs[step, j, px]), float(xs[step, j, py]), marker, color=c,
                    ms=13 if j == agent else 9, mec="black",
                    label=f"agent {j}" + (" (drawn)" if j == agent else ""))
        if "goal" in data.params:
            g = data.params["goal"][episode, agent]
            ax.plot(float(g[0]), float(g[1]), "X", color=colours(agent % 10), ms=11,
                    mec="black", label=f"agent {agent}'s goal")
        ax.set_title(title, fontsize=11)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
    fig.suptitle(f"agent {agent}'s stage cost over its position, episode {episode}, step "
                 f"{step} (others at their step-{step} states; dashed: the paths, triangles: their "
                 "starts)", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, Path(path))
