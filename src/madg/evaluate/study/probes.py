"""Controls for madg's model that can fail (issue 13): the embedding probe against a
probe on observable features of the prefix, and the online adaptation against training
embeddings that lie on the manifold of real ones (a random training agent's, the
nearest-neighbour episode's), not only the mean embedding."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.errors import MadgError
from madg.evaluate.study.results import Results


def prefix_features(states: Tensor, k: int) -> Tensor:
    """(E, N, 5) observable features of each agent's prefix 0..k: start position,
    heading (cos, sin) and speed at step k (from the last observed displacement)."""
    p = states[..., :2].double()
    v = p[:, k] - p[:, k - 1]
    speed = v.norm(dim=-1, keepdim=True)
    heading = v / speed.clamp_min(1e-9)
    return torch.cat([p[:, 0], heading, speed], -1)


def prefix_probe(data: Dataset, train_idx: Tensor, test: Dataset, k: int, res: Results,
                 method: str) -> None:
    """R^2 of a linear probe on :func:`prefix_features` (fit on the training agents,
    scored on the held-out ones), and the embedding probe's gain over it."""
    from madg.evaluate import metrics as M

    f_tr = prefix_features(data.states[train_idx], k)
    f_te = prefix_features(test.states, k)
    for name in ("goal", "weights"):
        if name not in data.params:
            continue
        try:
            probe = M.linear_probe(f_tr, data.params[name][train_idx].double(), f_te,
                                   test.params[name].double(), ridge=1e-3)
        except MadgError as e:
            res.notes.append(f"prefix probe {name} skipped: {e}")
            continue
        r2 = float(probe.mean_r2)
        res.add(method, f"probe_r2_{name}_prefix", r2)
        emb = res.values.get(method, {}).get(f"probe_r2_{name}")
        if emb:
            res.add(method, f"probe_r2_gain_{name}", emb[-1] - r2)


def adaptation_references(model: Any, data: Dataset, learned: tuple[Tensor, Tensor],
                          test: Dataset, k: int, seed: int, res: Results, method: str) -> None:
    """madg's prediction of the test split with a random training agent's embedding and
    with the nearest-neighbour training episode's embeddings (prefix states 0..k closest
    in L2), scored like every method; the adaptation gain against each."""
    from madg.evaluate.protocol import EvaluationSettings, evaluate_predictions
    from madg.learn.adapt import predict

    emb_tr, idx_tr = learned
    E, N = test.num_episodes, test.num_agents
    g = torch.Generator().manual_seed(seed)
    flat = emb_tr.reshape(-1, emb_tr.shape[-1])
    random_emb = flat[torch.randint(0, flat.shape[0], (E * N,), generator=g)].reshape(E, N, -1)
    a = test.states[:, : k + 1].double().flatten(1)
    b = data.states[idx_tr, : k + 1].double().flatten(1)
    nn_emb = emb_tr[torch.cdist(a, b).argmin(1)]
    p = next(model.parameters())
    ade = res.values.get(method, {}).get("ade", [float("nan")])[-1]
    for label, emb in (("random training embedding", random_emb),
                       ("nearest-neighbour embedding", nn_emb)):
        with torch.no_grad():
            pred = predict(model, test.states.to(p), emb.to(p), k)
        name = f"{method} ({label})"
        ev = evaluate_predictions(pred[:, k + 1 :].to(test.states), test, k,
                                  EvaluationSettings(observed=k), name)
        res.record(name, ev, test)
        key = "random" if label.startswith("random") else "nn"
        if ev.ade > 0:
            res.add(method, f"adaptation_gain_{key}", 1.0 - ade / ev.ade)
