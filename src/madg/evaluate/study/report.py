"""The study's report: figures, ``report.md``, ``metrics.json`` and ``settings.json``,
and the targets the default study is measured against."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

from madg.data.dataset import Dataset
from madg.evaluate.statistics import compare, format_interval
from madg.evaluate.study.intervals import comparisons, episode_values, fmt_interval, fmt_spread
from madg.evaluate.study.results import Results
from madg.evaluate.study.settings import ABLATIONS, StudySettings
from madg.evaluate.study.targets import targets


def figures(data: Dataset, out: Path, res: Results, main_runs: Sequence[Path]) -> None:
    """The paper's figures of the data and the first main run, and the study's curves."""
    from madg.plotting import data as pdata
    from madg.plotting import learn as plearn
    from madg.plotting import report as preport

    fig = out / "figures"
    pdata.plot_episode(data, 0, fig / "fig2_episode.png")
    pdata.plot_all(data, fig / "fig3_all_episodes.png")
    if main_runs:
        plearn.plot_run(main_runs[0], fig)
    for method, pred in res.figures.items():
        plearn.plot_predictions(pred, fig / f"fig5_{method}.png",
                                f"{method}: predicted against true (test, k = "
                                f"{pred['observed']})")
    preport.plot_error_by_horizon(res.curves, fig / "error_by_horizon.png")
    if any("adaptation_k" in cs for cs in res.curves.values()):
        preport.plot_adaptation(res.curves, fig / "adaptation_k.png")
    if any("k_curve" in cs for cs in res.curves.values()):
        preport.plot_k_curve(res.curves, fig / "error_against_k.png")


def _fmt(s: tuple[float, float, int] | None, digits: int = 3) -> str:
    if s is None:
        return "–"
    m, sd, n = s
    return f"{m:.{digits}f} ± {sd:.{digits}f}" if n > 1 else f"{m:.{digits}f}"


HYGIENE = ("Every default setting of madg's model and every baseline's setting was tuned "
           "on a crossing data set of generator seed 7 (`madg generate --scenario crossing "
           "--episodes 500 --seed 7`), never on the study's seed-0 episodes; each fit "
           "makes its choices (windows, early stopping) on the train and validation "
           "splits only.")


def _method_rows(res: Results) -> list[str]:
    cols = ("ade", "fde", "goal_reach", "collision")
    lines = ["| method | ADE (m) [95 %] | ADE seed spread | FDE (m) [95 %] | goal reach [95 %] "
             "| collision rate [95 %] | min-distance W1 |", "|---|---|---|---|---|---|---|"]
    for method in res.values:
        if method.startswith("ablation:") or method == "mairl" or "ade" not in res.values[method]:
            continue
        cells = [fmt_interval(res, method, c) for c in cols]
        cells.insert(1, fmt_spread(res, method, "ade"))
        lines.append(f"| {method} | " + " | ".join(cells) + " | "
                     f"{_fmt(res.summary(method, 'min_distance_w1'))} |")
    return lines


def write_report(s: StudySettings, out: Path, res: Results, seconds: float,
                 data: Dataset, parts: Sequence[Results] | None = None) -> None:
    """``settings.json``, ``metrics.json`` and ``report.md`` (figures linked); ``res``
    pooled over the data sets ``parts`` (one per generator seed) where there are
    several."""
    from madg import __version__
    from madg.data.io import write_json, write_text_atomic

    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(s).items()}
    write_json(out / "settings.json", {"study": settings, "methods": res.settings,
                                       "tuning": HYGIENE, "madg_version": __version__,
                                       "seconds": seconds})
    tg = targets(res)
    cmp = comparisons(res)
    write_json(out / "metrics.json", {
        "rows": res.rows(),
        "episodes": res.episodes,
        "curves": res.curves,
        "targets": [t.row() for t in tg],
        "comparisons": cmp,
        "notes": res.notes,
        "seconds": seconds,
        "stage_seconds": res.stages,
        "job_cpu_seconds": res.cpu,
        "per_data_seed": [{"data_seed": s.seed + j, "rows": p.rows(), "episodes": p.episodes,
                           "targets": [t.row() for t in targets(p)]}
                          for j, p in enumerate(parts or [])],
    })
    lines = [
        "# madg study report", "",
        f"Scenario `{s.scenario}`, {data.num_episodes} episodes ({data.num_agents} agents, "
        f"{data.horizon} steps of {data.dt} s), k = {s.observed} observed steps, "
        f"{s.seeds} seed(s) per trained method, {s.data_seeds} data set(s) (generator "
        f"seed(s) {', '.join(str(s.seed + j) for j in range(s.data_seeds))}); madg "
        f"{__version__}; {seconds:.0f} s."
        + (f" Scenario options `{s.options}`." if s.options.strip() else "")
        + (f" A population of {s.population} agent identities (fixed weights, recurring "
           "across episodes)." if s.population is not None else ""),
        "" if not s.quick else "**Quick mode: budgets are tiny; the numbers mean nothing.**",
        "", f"Tuning: {HYGIENE}", "",
        "## Held-out agents (test split)", "",
        "Intervals: 95 % percentile bootstrap over the test episodes (4000 resamples), "
        "each episode's value averaged over the seeds first; goal reach and collision: "
        "Wilson's score interval with the episode as the trial. The seed spread is the "
        "standard deviation of the per-seed means over the test episodes."
        + (" Pooled over the data sets: the test episodes of all of them; a seed's mean "
           "spans seed i's runs on every data set (each data set's table follows)."
           if parts else ""), "",
        *_method_rows(res)]
    for j, part in enumerate(parts or []):
        lines += ["", f"### Data set {j} (generator seed {s.seed + j}) alone", "",
                  *_method_rows(part)]
    dcr = res.summary("constant_velocity", "data_collision_rate")
    lines += ["", f"Data collision rate on these steps: {_fmt(dcr)}.", ""]
    if cmp:
        lines += ["## Comparisons: the learned game (a) against b", "",
                  "| b | measure | value [95 %] | verdict |", "|---|---|---|---|"]
        lines += [f"| {r['against']} | {r['measure']} | {r['value']} | {r['verdict']} |"
                  for r in cmp]
        lines += ["", "A verdict is better / worse only where the paired interval excludes 0.",
                  ""]
    lines += ["## madg's model: more numbers", "", "| metric | value |", "|---|---|"]
    for m in ("ade_mean_embedding", "adaptation_gain", "adaptation_gain_random",
              "adaptation_gain_nn", "ade_in_sample", "fde_in_sample", "train_seconds",
              "epochs"):
        lines.append(f"| {m} | {_fmt(res.summary('madg', m))} |")
    lines += _probe_lines(res)
    if "inverse_game" in res.values:
        lines += ["", "## The inverse game (known features, the ceiling)", "",
                  f"Fit: {s.inverse_starts} start(s) x {s.inverse_steps} BFGS iterations per "
                  "test episode, with the empirical prior of the training split's goals and "
                  "weights (`madg infer`'s defaults are 1 x 32; `--full` uses 4 x 40 at "
                  "least). Median goal error "
                  f"{_fmt(res.summary('inverse_game', 'goal_error_median'))} m, median weight "
                  f"cosine {_fmt(res.summary('inverse_game', 'weight_cosine_median'), 4)}.", ""]
    lines += _ablation_lines(s, res)
    lines += _mairl_lines(s, res)
    lines += ["", "## Targets", "", "| target | reference | measured [95 %] | verdict |",
              "|---|---|---|---|"]
    lines += [f"| {t.target} | {t.reference} | {t.measured} | {t.verdict} |" for t in tg]
    lines += ["", "met / missed: the whole interval lies on the target's side / the other "
              "side; undecided: it straddles the bound."]
    lines += _curve_lines(res)
    lines += _shift_lines(res)
    if "learned_game_goals" in res.values:
        lines += ["", "Goal-conditioned track: `learned_game_goals` is given every agent's "
                  "goal (as a robot's announced destination); its reference is the oracle "
                  "(issue 12: ADE within 2x the oracle's)."]
    if res.notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in res.notes]
    if res.stages:
        lines += ["", "## Time per stage", "", "| stage | seconds |", "|---|---|"]
        lines += [f"| {k} | {v:.1f} |" for k, v in res.stages.items()]
    if res.cpu:
        lines += ["", "## CPU seconds per job (one torch thread each)", "",
                  "| job | CPU s |", "|---|---|"]
        lines += [f"| {k} | {v:.1f} |" for k, v in res.cpu.items()]
        lines += ["", f"Sum: {sum(res.cpu.values()):.0f} CPU s."]
    lines += ["", "## Figures", ""]
    for p in sorted((out / "figures").glob("*.png")):
        lines.append(f"![{p.stem}](figures/{p.name})")
    write_text_atomic(out / "report.md", "\n".join(lines) + "\n")


def _probe_lines(res: Results, method: str = "madg") -> list[str]:
    from madg.evaluate.study.probes import PROBE_TARGETS, probe_gain

    rows = []
    for name, what in PROBE_TARGETS.items():
        if res.summary(method, f"probe_r2_{name}") is None:
            continue
        iv = probe_gain(res, method, name)
        rows.append(f"| {name}: {what} | {_fmt(res.summary(method, f'probe_r2_{name}'))} | "
                    f"{_fmt(res.summary(method, f'probe_r2_{name}_prefix'))} | "
                    f"{'–' if iv is None else format_interval(iv)} |")
    if not rows:
        return []
    return ["", "Linear probes of the held-out agents' fitted embeddings against a probe on "
            "the prefix's observable features (start position, heading and speed at step "
            "k), both fitted on the training agents; R^2 mean ± seed spread, the gain's 95 % "
            "paired bootstrap over the test episodes:", "",
            "| target | R^2 embedding | R^2 prefix features | R^2 gain [95 %] |",
            "|---|---|---|---|", *rows]


def _ablation_lines(s: StudySettings, res: Results) -> list[str]:
    lines = ["", "## Ablations (test split, held-out agents)", "",
             "| variant | ADE [95 %] | ADE - all_terms [95 %] | verdict | FDE [95 %] | "
             "adaptation gain |", "|---|---|---|---|---|---|"]
    control = episode_values(res, "ablation:all_terms", "ade")
    for name in s.ablations:
        m = f"ablation:{name}"
        diff, verdict = "–", "–"
        x = episode_values(res, m, "ade")
        if control is not None and x is not None and x.shape == control.shape \
                and name != "all_terms":
            c = compare(x, control)
            diff, verdict = format_interval(c.difference), str(c.verdict)
        lines.append(f"| {name}: {ABLATIONS[name][0]} | {fmt_interval(res, m, 'ade')} | "
                     f"{diff} | {verdict} | {fmt_interval(res, m, 'fde')} | "
                     f"{_fmt(res.summary(m, 'adaptation_gain'))} |")
    lines += ["", f"Matched budget: every variant, the all-terms control included, trains "
              f"for at most {s.ablation_epochs} epochs with the same patience (madg's main "
              f"model: {s.epochs}); the data-size variants scale epochs, patience and the "
              "validation interval by the study's training episodes / theirs, the same "
              "number of gradient steps, validated at the same ones. "
              "Compare a variant with all_terms (better = lower ADE than the control)."]
    return lines


def _mairl_lines(s: StudySettings, res: Results) -> list[str]:
    if "mairl" not in res.values:
        return []
    lines = ["", "## MA-IRL on the prior work's maxent-madg demonstrations", "",
             f"{s.mairl_demos} demonstrations, {s.mairl_iterations} iterations.", "",
             "| agent | recovered weights | cosine similarity | normalised per-weight error "
             "| last relative feature mismatch |", "|---|---|---|---|---|"]
    i = 0
    while f"cosine_agent{i}" in res.values["mairl"]:
        w = res.values["mairl"].get(f"weights_agent{i}", [])
        lines.append(f"| {i} | {', '.join(f'{v:.3f}' for v in w)} | "
                     f"{_fmt(res.summary('mairl', f'cosine_agent{i}'), 4)} | "
                     f"{_fmt(res.summary('mairl', f'weight_error_agent{i}'))} | "
                     f"{_fmt(res.summary('mairl', f'feature_mismatch_agent{i}'))} |")
        i += 1
    return lines


def _curve_lines(res: Results) -> list[str]:
    rows = [(m, c) for m, cs in res.curves.items() for name, c in cs.items() if name == "k_curve"]
    if not rows:
        return []
    from madg.evaluate.study.settings import K_FITTED

    lines = ["", "## Against k (seed 0, first data set; ADE with its 95 % bootstrap "
             "interval over the test episodes)", "",
             f"Methods fitted for one k ({', '.join(K_FITTED)}: their encoders take the "
             "k-step prefix, the least-squares windows are chosen on validation at k) are "
             "fitted once per k; every other method is fitted once and predicts after any "
             "k (madg's model and the learned game fit the new agents' embeddings on the "
             "k-step prefix, the inverse game and MA-IRL fit each episode's prefix).", "",
             "| method | k | ADE [95 %] | FDE | goal reach |", "|---|---|---|---|---|"]
    for m, c in rows:
        lines += [f"| {m} | {int(r[0])} | {r[1]:.3f} [{r[2]:.3f}, {r[3]:.3f}] | {r[4]:.3f} | "
                  f"{r[5]:.3f} |" for r in sorted(c)]
    return lines


def _shift_lines(res: Results) -> list[str]:
    from madg.evaluate.study.shifts import SHIFTS

    shifts = [n for n in SHIFTS if f"shift:{n}" in res.values]
    if not shifts:
        return []
    methods = sorted({m.split(":", 1)[1] for n in shifts for m in res.values[f"shift:{n}"]
                      if m.startswith("ade:")})
    lines = ["", "## Shift tests (fitted on the crossing, evaluated on unseen geometries; "
             "ADE, seed 0, all 100 episodes)", "",
             "| shift | " + " | ".join(methods) + " |", "|---" * (len(methods) + 1) + "|"]
    for n in shifts:
        cells = [_fmt(res.summary(f"shift:{n}", f"ade:{m}")) for m in methods]
        lines.append(f"| {n}: {SHIFTS[n][0]} | " + " | ".join(cells) + " |")
    return lines
