"""Controls for madg's model that can fail (issue 13): the embedding probe against a
probe on observable features of the prefix, and the online adaptation against training
embeddings that lie on the manifold of real ones (a random training agent's, the
nearest-neighbour episode's), not only the mean embedding."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.errors import MadgError
from madg.evaluate.study.results import Results

#: The embedding probe's targets: name -> what it is. ``goal`` is absolute (the start
#: and heading of the prefix nearly give it away); ``goal_longitudinal`` and
#: ``goal_lateral`` are the goal relative to the start along the prefix's heading and
#: across it (the remaining distance a goal-distance cost does not show); ``weights`` the
#: private cost weights.
PROBE_TARGETS = {
    "goal": "absolute goal position (x, y)",
    "goal_longitudinal": "goal - start along the prefix's heading (p_k - p_0)",
    "goal_lateral": "goal - start across the prefix's heading",
    "weights": "private cost weights",
}


def prefix_features(states: Tensor, k: int) -> Tensor:
    """(E, N, 5) observable features of each agent's prefix 0..k: start position,
    heading (cos, sin) and speed at step k (from the last observed displacement)."""
    p = states[..., :2].double()
    v = p[:, k] - p[:, k - 1]
    speed = v.norm(dim=-1, keepdim=True)
    heading = v / speed.clamp_min(1e-9)
    return torch.cat([p[:, 0], heading, speed], -1)


def probe_targets(states: Tensor, params: Mapping[str, Tensor], k: int) -> dict[str, Tensor]:
    """The probe's targets (name -> (E, N, D)) that the data's parameters give: the goal,
    the goal relative to the start along the prefix's heading (the direction of
    p_k - p_0: agents may start at rest, so the velocity at step 0 has none) and across
    it, and the weights."""
    out: dict[str, Tensor] = {}
    if "goal" in params:
        goal = params["goal"].double()
        p = states[..., :2].double()
        d = p[:, k] - p[:, 0]
        e = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        rel = goal - p[:, 0]
        out["goal"] = goal
        out["goal_longitudinal"] = (rel * e).sum(-1, keepdim=True)
        out["goal_lateral"] = (rel[..., 1] * e[..., 0] - rel[..., 0] * e[..., 1]).unsqueeze(-1)
    if "weights" in params:
        out["weights"] = params["weights"].double()
    return out


def probe_sums(target: Tensor, predicted: Tensor) -> dict[str, Tensor]:
    """Per-episode sums over the agents, each (E, D): the squared error ``sse``, the
    target ``sy``, its square ``syy`` and the agent count ``n`` (the R^2 of any set of
    episodes follows from them: :func:`r2_from_sums`)."""
    y, yhat = target.double(), predicted.double().to(target.device)
    n = torch.full_like(y[:, 0], float(y.shape[1]))
    return {"sse": ((yhat - y) ** 2).sum(1), "sy": y.sum(1), "syy": (y ** 2).sum(1), "n": n}


def r2_from_sums(sse: Tensor, sy: Tensor, syy: Tensor, n: Tensor) -> Tensor:
    """R^2 (...) of the episodes along the second-last axis: per-episode sums (..., E, D)
    over the episode's ``n`` (..., E, D) agents; SS_tot about those episodes' mean, the
    mean over the dimensions of non-zero SS_tot (NaN if none)."""
    n = n.sum(-2)
    sst = syy.sum(-2) - sy.sum(-2) ** 2 / n
    defined = sst > 1e-12 * syy.sum(-2).clamp_min(1e-300)
    r2 = torch.where(defined, 1 - sse.sum(-2) / torch.where(defined, sst, 1.0), 0.0)
    return r2.sum(-1) / defined.sum(-1)


def r2_gain_interval(sse: Tensor, sse_base: Tensor, sy: Tensor, syy: Tensor, n: Tensor,
                     resamples: int = 4000, seed: int = 0) -> Any:
    """The 95 % paired-bootstrap interval over episodes of R^2(probe) - R^2(baseline
    probe) from per-episode sums (E, D) (:func:`probe_sums`; the same resampled episodes
    for both probes and for SS_tot)."""
    from madg.evaluate import statistics as S

    E = sse.shape[0]
    index = S.bootstrap_indices(E, resamples, seed)  # (R, E)
    gain = (r2_from_sums(sse[index], sy[index], syy[index], n[index])
            - r2_from_sums(sse_base[index], sy[index], syy[index], n[index]))
    ok = gain[~torch.isnan(gain)]
    est = r2_from_sums(sse, sy, syy, n) - r2_from_sums(sse_base, sy, syy, n)
    if ok.numel() == 0:
        nan = torch.tensor(float("nan"), dtype=torch.float64)
        return S.Interval(estimate=nan, low=nan, high=nan, level=0.95)
    low, high = torch.quantile(ok, torch.tensor([0.025, 0.975], dtype=ok.dtype))
    return S.Interval(estimate=est, low=low, high=high, level=0.95)


def embedding_probes(emb_train: Tensor, data: Dataset, train_idx: Tensor, emb_test: Tensor,
                     test: Dataset, k: int, res: Results, method: str) -> None:
    """Linear probes of every target of :func:`probe_targets`: on the embeddings (fit on
    the training agents' learned ones, scored on the held-out agents' fitted ones) and,
    the baseline, on :func:`prefix_features` (start, heading, speed); records each R^2,
    the gain, and the per-episode sums the report's intervals of the gain are drawn
    from (``probe:<target>:<sum>:<d>`` of ``method``)."""
    from madg.evaluate import metrics as M

    y_tr = probe_targets(data.states[train_idx], {n: v[train_idx] for n, v in
                                                  data.params.items()}, k)
    y_te = probe_targets(test.states, test.params, k)
    f_tr, f_te = prefix_features(data.states[train_idx], k), prefix_features(test.states, k)
    for name, y in y_te.items():
        try:
            emb = M.linear_probe(emb_train, y_tr[name], emb_test.to(emb_train), y, ridge=1e-3)
            pre = M.linear_probe(f_tr, y_tr[name], f_te, y, ridge=1e-3)
        except MadgError as e:
            res.notes.append(f"probe {name} skipped: {e}")
            continue
        r2, r2_pre = float(emb.mean_r2), float(pre.mean_r2)
        res.add(method, f"probe_r2_{name}", r2)
        res.add(method, f"probe_r2_{name}_prefix", r2_pre)
        res.add(method, f"probe_r2_gain_{name}", r2 - r2_pre)
        x_te = emb_test.double().to(emb.weight)
        sums = probe_sums(y, x_te @ emb.weight + emb.bias)
        sums["sse_prefix"] = probe_sums(y, f_te @ pre.weight + pre.bias)["sse"]
        for stat, v in sums.items():
            for d in range(v.shape[-1]):
                res.add_episodes(method, f"probe:{name}:{stat}:{d}", v[:, d])


def probe_gain(res: Results, method: str, name: str) -> Any | None:
    """The interval of ``method``'s R^2 gain on target ``name`` over the prefix probe,
    from its per-episode sums (each episode's squared errors averaged over the seeds: the
    mean of the seeds' R^2 on the shared SS_tot), or None without them."""
    from madg.evaluate.study.intervals import episode_values

    cols: dict[str, list[Tensor]] = {}
    d = 0
    while True:
        got = {stat: episode_values(res, method, f"probe:{name}:{stat}:{d}")
               for stat in ("sse", "sse_prefix", "sy", "syy", "n")}
        if any(v is None for v in got.values()):
            break
        for stat, v in got.items():
            assert v is not None
            cols.setdefault(stat, []).append(v)
        d += 1
    if not d:
        return None
    m = {stat: torch.stack(v, -1) for stat, v in cols.items()}
    return r2_gain_interval(m["sse"], m["sse_prefix"], m["sy"], m["syy"], m["n"])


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
