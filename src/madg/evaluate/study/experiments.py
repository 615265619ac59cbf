"""The study's experiments, each an independent job returning its :class:`Results`:
madg's model (and its prototype preset and ablation variants) trained at one seed and
evaluated on held-out agents, one baseline at one seed, MA-IRL's weight recovery, and
the data sets they run on.

Every evaluation goes through the protocol's one path,
:func:`madg.evaluate.protocol.evaluate_predictor`, with madg's model behind the same
predictor interface as the baselines (:class:`madg.learn.predictor.MADGPredictor`).
"""

from __future__ import annotations

import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from madg.data.dataset import TEST, TRAIN, Dataset
from madg.errors import DataError, MadgError
from madg.evaluate.study.results import Results, RunKey
from madg.evaluate.study.settings import StudySettings


def generate_job(gs: Any) -> Dataset:
    """A data set of the study (an ablation's own or extra episodes)."""
    from madg.data.generate import generate

    return generate(gs)


def study_data(s: StudySettings, out: Path, index: int = 0) -> Dataset:
    """Generate the study's data set of generator seed ``s.seed + index`` and save it
    under ``out/data`` (``<scenario>.h5``, the others ``<scenario>-data<index>.h5``)."""
    from madg.data import io
    from madg.data.generate import generate
    from madg.evaluate.study.settings import generate_settings

    data = generate(generate_settings(s, seed=s.seed + index))
    if int((data.split == TEST).sum()) == 0:
        raise DataError("the study's data set has an empty test split; use more episodes")
    (out / "data").mkdir(exist_ok=True)
    name = s.scenario if index == 0 else f"{s.scenario}-data{index}"
    io.save(data, out / "data" / f"{name}.h5", overwrite=True)
    return data


def k_point(predictor: Any, data: Dataset, k: int) -> list[float]:
    """One row of the curve against k: [k, ADE, its 95 % bootstrap interval over the test
    episodes (low, high), FDE, goal reach (NaN without goals)]."""
    from madg.evaluate import statistics as S
    from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor

    e = evaluate_predictor(predictor, data, EvaluationSettings(observed=k))
    band = S.percentile_interval(S.episode_ade(e.predicted, e.target))
    goal = e.goal_reach_rate if e.goal_reach_rate is not None else float("nan")
    return [float(k), e.ade, float(band.low), float(band.high), e.fde, goal]


def curve_ks(s: StudySettings, data: Dataset) -> list[int]:
    """The k of the curve against k that the data's episodes allow."""
    return [kk for kk in s.curve_ks if 1 <= kk < data.horizon]


def madg_job(data: Dataset, s: StudySettings, out: Path, cfg: Any, key: RunKey,
             full: bool) -> Results:
    """Train with seed ``s.seed + key.seed``, fit the held-out agents' embeddings online
    and evaluate; ``full`` adds the probe, the one-step error, the learned cost in the
    solver, the in-sample setting and (first seed) the adaptation curve."""
    from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor, observe, select_split
    from madg.learn.predictor import MADGPredictor
    from madg.learn.train import train

    res = Results()
    method = key.label
    seed = s.seed + key.seed
    cpu = time.process_time()
    data_part = f"-data{key.data}" if key.data else ""
    run_dir = out / "runs" / f"{method.replace(':', '-')}{data_part}-seed{seed}"
    # A job runs only where no finished result of it is kept (madg.evaluate.study.cache):
    # a directory here is what an interrupted run of it left behind.
    shutil.rmtree(run_dir, ignore_errors=True)
    t = time.perf_counter()
    tr = train(data, replace(cfg, seed=seed), run_dir)
    res.add(method, "train_seconds", time.perf_counter() - t)
    res.add(method, "epochs", tr.epochs)
    ev_settings = EvaluationSettings(observed=s.observed)
    predictor = MADGPredictor(tr.model, loss=cfg.loss, steps=s.adapt_steps, seed=seed)
    initial = replace(predictor, embeddings="initial")
    ev = evaluate_predictor(predictor, data, ev_settings, method)
    res.record(method, ev, data)
    # A population (agent identities): the test agents' identities are trained on, and
    # the fit starts from (and keeps) each identity's learned embedding, not the mean one.
    known = data.agent_ids is not None
    initial_row = f"{method} (identities' embeddings)" if known else f"{method} (mean embedding)"
    ev0 = evaluate_predictor(initial, data, ev_settings, initial_row)
    if not known:
        res.add(method, "ade_mean_embedding", ev0.ade)
        if ev0.ade > 0:
            res.add(method, "adaptation_gain", 1.0 - ev.ade / ev0.ade)
    if key.seed == 0 and key.data == 0 and key.variant is None:
        # The curve against k with bands: the embeddings are fitted on each k's prefix.
        for kk in curve_ks(s, data):
            res.curves.setdefault(method, {}).setdefault("k_curve", []).append(
                k_point(predictor, data, kk))
    if not full:
        res.cpu[key.job_name] = time.process_time() - cpu
        return res
    res.record(initial_row, ev0, data)
    k = s.observed
    test = data.subset(select_split(data, "test"))
    embeddings = predictor.fit(*observe(test, k)).embeddings.detach()
    learned = _training_embeddings(tr.model, data)
    if learned is not None:
        from madg.evaluate.study.probes import adaptation_references, embedding_probes

        embedding_probes(learned[0], data, learned[1], embeddings.double(), test, k, res,
                         method)
        adaptation_references(tr.model, data, learned, test, k, seed, res, method)
    res.add(method, "one_step_velocity_error", _one_step_model_error(tr.model, test, embeddings,
                                                                     k))
    _learned_cost(tr.model, test, embeddings, k, res, method)
    _in_sample(tr.model, data, s, res, method)
    if key.seed == 0 and key.data == 0:  # the adaptation curve: error against k
        curve = []
        for kk in s.adaptation_ks:
            if not 1 <= kk < data.horizon:
                continue
            if kk == s.observed:  # the evaluations above (the same fits, seed and k)
                e2, e0 = ev, ev0
            else:
                at_k = EvaluationSettings(observed=kk)
                e2 = evaluate_predictor(predictor, data, at_k)
                e0 = evaluate_predictor(initial, data, at_k)
            curve.append((kk, e2.ade, e0.ade))
        res.curves.setdefault(method, {})["adaptation_k"] = [[float(c) for c in row]
                                                             for row in curve]
    res.cpu[key.job_name] = time.process_time() - cpu
    return res


def _learned_cost(model: Any, test: Dataset, embeddings: torch.Tensor, k: int, res: Results,
                  method: str) -> None:
    """The learned cost in madg's solver (held-out agents, fitted embeddings)."""
    from madg.evaluate.protocol import (
        EvaluationSettings,
        evaluate_predictions,
        learned_cost_predictions,
    )

    name = f"{method} (learned cost in solver)"
    t = time.perf_counter()
    try:
        pred = learned_cost_predictions(model, test, embeddings, k)
    except MadgError as e:
        res.notes.append(f"learned cost in the solver skipped: {e}")
        return
    res.record(name, evaluate_predictions(pred, test, k, EvaluationSettings(observed=k), name,
                                          time.perf_counter() - t), test)


def _one_step_model_error(model: Any, data: Dataset, embeddings: torch.Tensor, k: int
                          ) -> float:
    """Mean planar-velocity error (m/s) of one-step predictions x_{t+1} from the true x_t,
    t = k..T-1 (held-out agents with their fitted embeddings), in one batched call."""
    from madg.evaluate import metrics as M
    from madg.evaluate.protocol import planar_velocity

    p = next(model.parameters())
    E, T = data.num_episodes, data.horizon
    x = data.states[:, k:T]  # (E, T-k, N, n)
    flat = x.reshape(E * (T - k), *x.shape[2:]).to(p)
    emb = embeddings.detach().to(p).repeat_interleave(T - k, dim=0)
    with torch.no_grad():
        nxt, _ = model.rollout(flat, emb, 1)
    pred = nxt[:, -1].reshape(x.shape).to(data.states)
    return float(M.position_errors(planar_velocity(data, pred),
                                   planar_velocity(data, data.states[:, k + 1 :])).mean())


def _training_embeddings(model: Any, data: Dataset) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The learned embeddings (E_train, N, d) of the training episodes, if per episode."""
    table = getattr(model, "embeddings", None)
    if table is None:
        return None
    weight = table.weight if hasattr(table, "weight") else table
    idx = torch.nonzero(data.split == TRAIN).flatten()
    E, N = idx.numel(), data.num_agents
    if weight.shape[0] != E * N:
        return None  # identity or index embeddings: no per-episode ground truth
    return weight.detach().reshape(E, N, -1).double(), idx


def _in_sample(model: Any, data: Dataset, s: StudySettings, res: Results, method: str) -> None:
    """Training episodes rolled out from step k with their learned embeddings."""
    from madg.evaluate.protocol import EvaluationSettings, evaluate_predictions
    from madg.learn.adapt import predict

    learned = _training_embeddings(model, data)
    if learned is None:
        return
    emb, idx = learned
    train = data.subset(idx)
    p = next(model.parameters())
    with torch.no_grad():
        pred = predict(model, train.states.to(p), emb.to(p), s.observed)
    ev = evaluate_predictions(pred[:, s.observed + 1 :].to(train.states), train, s.observed,
                              EvaluationSettings(observed=s.observed, split="train"))
    res.add(method, "ade_in_sample", ev.ade)
    res.add(method, "fde_in_sample", ev.fde)


#: Methods whose predictions of the first test episodes the report draws (Fig. 5 of
#: the learned game beside the ceiling's; madg's policy model has its run's Fig. 5).
FIGURE_METHODS = ("learned_game", "inverse_game")
FIGURE_EPISODES = 4


def figure_data(ev: Any, data: Dataset, episodes: int = FIGURE_EPISODES) -> dict[str, Any]:
    """Fig. 5's data of an evaluation on the test split: its first ``episodes`` episodes'
    true states and the prediction after the k observed steps (observed steps prepended,
    so that the prediction starts at x_k)."""
    from madg.evaluate.protocol import select_split

    test = data.subset(select_split(data, "test"))
    e = min(episodes, test.num_episodes)
    states = test.states[:e].detach().cpu()
    k = int(ev.observed)
    predicted = torch.cat([states[:, : k + 1], ev.predicted[:e].detach().cpu().to(
        states.dtype)], dim=1)
    return {"states": states, "predicted": predicted, "observed": k, "split": "test"}


def baseline_job(data: Dataset, s: StudySettings, key: RunKey) -> Results:
    """Fit and evaluate one method other than madg's model (seed ``s.seed + key.seed``
    where it trains) on the test split (:func:`madg.evaluate.study.methods.fit_method`);
    with ``s.curve_ks`` (seed 0, first data set) its points of the curve against k: every
    k for a method that predicts after any k with one fit, the study's k only for a
    method fitted for one k (the others are :func:`curve_job`'s); ``full`` adds the
    shift tests."""
    from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor, one_step_errors
    from madg.evaluate.study.methods import fit_method, method_settings
    from madg.evaluate.study.settings import K_FITTED

    res = Results()
    name = key.method
    cpu, t = time.process_time(), time.perf_counter()
    fitted = fit_method(name, data, s.observed, s.seed + key.seed, method_settings(s))
    predictor = fitted.predictor
    res.settings[name] = fitted.settings
    res.add(name, "fit_seconds", time.perf_counter() - t)
    ev = evaluate_predictor(predictor, data, EvaluationSettings(observed=s.observed), name)
    res.record(name, ev, data)
    _note_unconverged(predictor, key, res)
    if name in ("constant_velocity", "behaviour_cloning"):
        res.add(name, "one_step_velocity_error", float(one_step_errors(
            predictor, data, "test", start=s.observed, quantity="velocity").mean()))
    if name == "inverse_game":
        _inverse_recovery(predictor, data, res)
    if key.seed == 0 and key.data == 0 and name in FIGURE_METHODS:
        res.figures[name] = figure_data(ev, data)
    if key.seed == 0 and key.data == 0:
        ks = curve_ks(s, data)
        for kk in ks if name not in K_FITTED else [k for k in ks if k == s.observed]:
            res.curves.setdefault(name, {}).setdefault("k_curve", []).append(
                k_point(predictor, data, kk))
    if s.full and key.seed == 0 and key.data == 0:
        from madg.evaluate.study.shifts import SHIFT_METHODS, shift_tests

        if name in SHIFT_METHODS:
            shift_tests(predictor, name, s, res)
    res.cpu[key.job_name] = time.process_time() - cpu
    return res


def _note_unconverged(predictor: object, key: RunKey, res: Results) -> None:
    """A note where a learned game's prediction solves did not all converge."""
    from madg.learn.game_predictor import GamePredictor

    if isinstance(predictor, GamePredictor) and (
            line := predictor.report.unconverged_line()) is not None:
        res.notes.append(f"{key.job_name}: {line}")


def curve_job(data: Dataset, s: StudySettings, key: RunKey) -> Results:
    """A point of the curve against k of a method fitted for one k (the learned
    baselines' encoders and the least-squares windows are chosen for it): fitted anew at
    k = ``key.observed`` on the train and validation splits and evaluated at that k."""
    from madg.evaluate.study.methods import fit_method, method_settings

    assert key.observed is not None
    res = Results()
    cpu = time.process_time()
    fitted = fit_method(key.method, data, key.observed, s.seed + key.seed, method_settings(s))
    res.curves.setdefault(key.method, {})["k_curve"] = [
        k_point(fitted.predictor, data, key.observed)]
    res.settings[f"{key.method} (k = {key.observed})"] = fitted.settings
    res.cpu[key.job_name] = time.process_time() - cpu
    return res


def _inverse_recovery(predictor: Any, data: Dataset, res: Results) -> None:
    """The inverse game's median goal error and weight cosine on the test split."""
    from madg.evaluate.protocol import select_split
    from madg.inverse.known import recovery

    if not predictor.last:
        return
    rec = recovery(predictor.last[0], data, select_split(data, "test"))
    res.add("inverse_game", "goal_error_median", float(rec.goal_error.median()))
    res.add("inverse_game", "weight_cosine_median", float(rec.weight_cosine.median()))


def mairl_job(s: StudySettings) -> Results:
    """MA-IRL on the prior work's data set: recovered against true weights (cosine)."""
    from madg.data.generate import GenerateSettings, generate
    from madg.evaluate import metrics as M
    from madg.evaluate.baselines import (
        MAIRLSettings,
        RolloutSettings,
        dataset_demonstrations,
        dataset_game_builder,
        mairl,
    )

    res = Results()
    t, cpu = time.perf_counter(), time.process_time()
    # Demonstrations and model rollouts alike sample the closed-loop ECE policy of one
    # 60-step solve with the prior work's N(0, I) control noise (its receding re-plans
    # cost ~40 s an MA-IRL iteration here; benchmarks/bench_mairl.py measures both modes;
    # demonstrations from re-plans with closed-loop model rollouts are a misspecified
    # model, which recovers agent 0's weights at cosine ~0.6 only).
    demos_ds = generate(GenerateSettings(scenario="maxent-madg", episodes=s.mairl_demos,
                                         seed=s.seed, mode="full"))
    demos = dataset_demonstrations(demos_ds)
    N = demos_ds.num_agents
    make_game = dataset_game_builder(demos_ds, horizon=demos_ds.horizon)
    true_w = demos_ds.params["weights"][0]  # (N, 3)
    result = mairl(demos, make_game, torch.ones(1, N, 3, dtype=demos_ds.states.dtype),
                   MAIRLSettings(iterations=s.mairl_iterations, schedule="in_turn",
                                 rollout=RolloutSettings(mode="closed_loop", rollouts=20,
                                                         control_noise=1.0),
                                 seed=s.seed + 1))
    cos = M.cosine_similarity(result.weights[0], true_w.to(result.weights))
    # The cosine is nearly free when one weight dominates; the error of the weights
    # normalised to sum 1 and the last relative feature mismatch can fail.
    w_hat = result.weights[0] / result.weights[0].sum(-1, keepdim=True)
    w_true = true_w.to(w_hat) / true_w.to(w_hat).sum(-1, keepdim=True)
    for i in range(N):
        res.add("mairl", f"cosine_agent{i}", float(cos[i]))
        res.add("mairl", f"weight_error_agent{i}", float((w_hat[i] - w_true[i]).abs().max()))
        if result.mismatch.numel():
            res.add("mairl", f"feature_mismatch_agent{i}",
                    float(result.mismatch[-1, 0, i].abs().max()))
        res.values.setdefault("mairl", {})[f"weights_agent{i}"] = [
            float(v) for v in result.weights[0, i]]
    res.add("mairl", "runtime_s", result.runtime_s)
    res.cpu["mairl"] = time.process_time() - cpu
    res.stages["MA-IRL weight recovery"] = time.perf_counter() - t
    return res
