"""The targets of issues 11, 12 and 13 that the study's report is measured against, each
with its reference, the measured value with its 95 % paired-bootstrap interval over the
test episodes, and a verdict that can fail: "met" where the whole interval lies on the
target's side, "missed" where it lies on the other side, "undecided" otherwise."""

from __future__ import annotations

import torch

from madg.evaluate import statistics as S
from madg.evaluate.study.intervals import (
    COLLISION_BAND,
    Target,
    band_verdict,
    bound_verdict,
    episode_values,
    ratio_interval,
    strongest_baseline,
)
from madg.evaluate.study.results import Results


def _ratio(res: Results, a: str, b: str, metric: str = "ade") -> S.Interval | None:
    xa, xb = episode_values(res, a, metric), episode_values(res, b, metric)
    if xa is None or xb is None or xa.shape != xb.shape or float(xb.mean()) == 0:
        return None
    return ratio_interval(xa, xb)


def _ratio_target(res: Results, a: str, b: str, bound: float, metric: str = "ade",
                  upper: bool = True) -> Target | None:
    iv = _ratio(res, a, b, metric)
    if iv is None:
        return None
    sign = "<=" if upper else ">="
    return Target(f"{a} {metric} {sign} {bound} x {b}'s", f"{bound} (ratio)",
                  S.format_interval(iv), bound_verdict(iv, bound, upper))


def targets(res: Results) -> list[Target]:
    """Every target the study's numbers can decide (those without numbers are left out)."""
    out: list[Target] = []

    def add(t: Target | None) -> None:
        if t is not None:
            out.append(t)

    strongest = strongest_baseline(res, exclude=("learned_game", "inverse_game", "mairl_goal"))
    # Issue 12: the learned game against the ceiling and the strongest baseline.
    add(_ratio_target(res, "learned_game", "inverse_game", 1.25))
    if strongest is not None:
        add(_ratio_target(res, "learned_game", strongest, 0.8))
    bcs = [(float(x.mean()), m) for m in ("recurrent_bc", "behaviour_cloning")
           if (x := episode_values(res, m, "ade")) is not None]
    bc = min(bcs)[1] if bcs else None  # the strongest behaviour cloning
    if bc is not None and bc != strongest:
        add(_ratio_target(res, "learned_game", bc, 0.8))
    add(_ratio_target(res, "learned_game", "inverse_game", 0.8, "goal_reach", upper=False))
    # Issue 11: the inverse game beats madg's model and behaviour cloning at k = 10.
    for other in ("madg", "behaviour_cloning"):
        for metric, lower in (("ade", True), ("goal_reach", False)):
            a, b = episode_values(res, "inverse_game", metric), episode_values(res, other, metric)
            if a is None or b is None or a.shape != b.shape:
                continue
            c = S.compare(a, b, lower_is_better=lower)
            verdict = {"better": "met", "worse": "missed"}.get(str(c.verdict), "undecided")
            out.append(Target(f"inverse_game {metric} better than {other}'s",
                              "paired difference excludes 0",
                              f"{S.format_interval(c.difference)} (a - b)", verdict))
    # Issue 13: goal reach and the collision rate's distance from the data's.
    for method in ("learned_game", "madg"):
        g, gd = episode_values(res, method, "goal_reach"), episode_values(res, method,
                                                                        "data_goal_reach")
        if g is not None and gd is not None:
            iv = ratio_interval(g, gd) if float(gd.mean()) > 0 else None
            if iv is not None:
                out.append(Target(f"{method} goal reach >= 0.8 x the data's", "0.8 (ratio)",
                                  S.format_interval(iv), bound_verdict(iv, 0.8, upper=False)))
        coll, ex = episode_values(res, method, "collision"), episode_values(
            res, method, "collision_excess")
        if coll is not None and ex is not None and coll.shape == ex.shape:
            # Newcombe's paired score interval, not the bootstrap: a prediction that
            # collides in exactly the data's episodes gave the bootstrap [0, 0].
            iv = S.paired_proportion_difference(coll, (coll - ex).clamp(0.0, 1.0))
            out.append(Target(f"{method} collision rate within ±{COLLISION_BAND} of the data's "
                              "(two-sided)", f"|difference| <= {COLLISION_BAND}",
                              S.format_interval(iv), band_verdict(iv, COLLISION_BAND)))
    # madg's policy model (the earlier targets, now with intervals).
    cv = "cv_least_squares" if "cv_least_squares" in res.episodes else "constant_velocity"
    add(_ratio_target(res, "madg", cv, 0.5))
    add(_ratio_target(res, "madg", "oracle", 1.5))
    for m in ("behaviour_cloning", "recurrent_bc"):
        add(_ratio_target(res, "madg", m, 1.0))
    gain = res.summary("madg", "adaptation_gain")
    if gain is not None:
        vals = torch.tensor(res.values["madg"]["adaptation_gain"], dtype=torch.float64)
        verdict = "met" if float(vals.min()) >= 0.3 else "missed" if float(vals.max()) < 0.3 \
            else "undecided"
        out.append(Target("madg online adaptation cuts ADE >= 30 % vs the mean embedding",
                          "0.30 (every seed)", f"{gain[0]:.3f} ± {gain[1]:.3f}", verdict))
    for name in ("goal", "weights"):
        r2 = res.values.get("madg", {}).get(f"probe_r2_{name}")
        if r2:
            lo, hi = min(r2), max(r2)
            verdict = "met" if lo >= 0.8 else "missed" if hi < 0.8 else "undecided"
            out.append(Target(f"madg embedding probe R^2 >= 0.8 ({name}; over seeds)", "0.8",
                              f"{sum(r2) / len(r2):.3f} (range {lo:.3f}-{hi:.3f})", verdict))
    out.extend(probe_targets(res))
    for ref in ("random training embedding", "nearest-neighbour embedding"):
        a, b = episode_values(res, "madg", "ade"), episode_values(res, f"madg ({ref})", "ade")
        if a is not None and b is not None and a.shape == b.shape:
            c = S.compare(a, b)
            verdict = {"better": "met", "worse": "missed"}.get(str(c.verdict), "undecided")
            out.append(Target(f"madg online adaptation beats the {ref}",
                              "paired ADE difference < 0",
                              f"{S.format_interval(c.difference)} (adapted - {ref})", verdict))
    cos = [res.summary("mairl", f"cosine_agent{i}") for i in range(8)]
    err = [res.summary("mairl", f"weight_error_agent{i}") for i in range(8)]
    cos_v = [c[0] for c in cos if c is not None]
    err_v = [e[0] for e in err if e is not None]
    if cos_v:
        out.append(Target("MA-IRL cosine similarity >= 0.99 per agent", "0.99",
                          ", ".join(f"{c:.4f}" for c in cos_v),
                          "met" if min(cos_v) >= 0.99 else "missed"))
    if err_v:
        out.append(Target("MA-IRL normalised per-weight error <= 0.05 per agent "
                          "(weights scaled to sum 1)", "0.05",
                          ", ".join(f"{e:.3f}" for e in err_v),
                          "met" if max(err_v) <= 0.05 else "missed"))
    return out


def probe_targets(res: Results, method: str = "madg") -> list[Target]:
    """The embedding probe's R^2 gain over the probe on the prefix's start, heading and
    speed, per target (:data:`madg.evaluate.study.probes.PROBE_TARGETS`), with its paired
    bootstrap interval over the test episodes: met where the interval lies above 0,
    missed where it lies below."""
    from madg.evaluate.study.probes import PROBE_TARGETS, probe_gain

    out = []
    for name in PROBE_TARGETS:
        iv = probe_gain(res, method, name)
        if iv is None or not bool(torch.isfinite(iv.estimate)):
            continue
        out.append(Target(f"{method} embedding probe R^2 above a probe on the prefix's start "
                          f"position, heading and speed ({name})", "gain > 0",
                          f"{S.format_interval(iv)} (R^2 gain)",
                          bound_verdict(iv, 0.0, upper=False)))
    return out
