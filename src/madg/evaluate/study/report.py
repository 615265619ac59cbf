"""The study's report: figures, ``report.md``, ``metrics.json`` and ``settings.json``,
and the targets the default study is measured against."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

from madg.data.dataset import Dataset
from madg.evaluate.study.results import Results
from madg.evaluate.study.settings import ABLATIONS, StudySettings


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
    preport.plot_error_by_horizon(res.curves, fig / "error_by_horizon.png")
    preport.plot_adaptation(res.curves, fig / "adaptation_k.png")


def _fmt(s: tuple[float, float, int] | None, digits: int = 3) -> str:
    if s is None:
        return "–"
    m, sd, n = s
    return f"{m:.{digits}f} ± {sd:.{digits}f}" if n > 1 else f"{m:.{digits}f}"


def targets(res: Results) -> list[tuple[str, str, bool | None]]:
    """The issue's targets: (target, measured, met) for the default study."""
    out: list[tuple[str, str, bool | None]] = []

    def mean(method: str, metric: str) -> float | None:
        s = res.summary(method, metric)
        return None if s is None else s[0]

    ade, cv, bc, orc = (mean("madg", "ade"), mean("constant_velocity", "ade"),
                        mean("behaviour_cloning", "ade"), mean("oracle", "ade"))
    if ade is not None and cv is not None:
        out.append(("madg ADE <= 0.5 x constant velocity", f"{ade:.3f} vs 0.5 x {cv:.3f}",
                    ade <= 0.5 * cv))
    if ade is not None and bc is not None:
        out.append(("madg ADE < behaviour cloning", f"{ade:.3f} vs {bc:.3f}", ade < bc))
    if ade is not None and orc is not None:
        out.append(("madg ADE <= 1.5 x oracle", f"{ade:.3f} vs 1.5 x {orc:.3f}",
                    ade <= 1.5 * orc))
    cr, dcr = mean("madg", "collision_rate"), mean("madg", "data_collision_rate")
    if cr is not None and dcr is not None:
        out.append(("madg collision rate <= data's", f"{cr:.3f} vs {dcr:.3f}", cr <= dcr + 1e-12))
    gain = mean("madg", "adaptation_gain")
    if gain is not None:
        out.append(("online adaptation cuts ADE >= 30 % vs mean embedding",
                    f"{100 * gain:.1f} %", gain >= 0.3))
    for name in ("goal", "weights"):
        r2 = mean("madg", f"probe_r2_{name}")
        if r2 is not None:
            out.append((f"embedding probe R^2 >= 0.8 ({name})", f"{r2:.3f}", r2 >= 0.8))
    cos = [mean("mairl", f"cosine_agent{i}") for i in range(8)]
    cos_v = [c for c in cos if c is not None]
    if cos_v:
        out.append(("MA-IRL cosine similarity >= 0.99 per agent",
                    ", ".join(f"{c:.4f}" for c in cos_v), min(cos_v) >= 0.99))
    return out


def write_report(s: StudySettings, out: Path, res: Results, seconds: float,
                 data: Dataset) -> None:
    """``settings.json``, ``metrics.json`` and ``report.md`` (figures linked)."""
    from madg import __version__
    from madg.data.io import write_json, write_text_atomic

    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(s).items()}
    write_json(out / "settings.json", {"study": settings, "madg_version": __version__,
                                       "seconds": seconds})
    tg = targets(res)
    write_json(out / "metrics.json", {
        "rows": res.rows(),
        "curves": res.curves,
        "targets": [{"target": t, "measured": m, "met": ok} for t, m, ok in tg],
        "notes": res.notes,
        "seconds": seconds,
        "stage_seconds": res.stages,
    })
    metrics = ["ade", "fde", "collision_rate", "goal_reach_rate", "min_distance_w1",
               "one_step_velocity_error"]
    lines = [
        "# madg study report", "",
        f"Scenario `{s.scenario}`, {data.num_episodes} episodes ({data.num_agents} agents, "
        f"{data.horizon} steps of {data.dt} s), k = {s.observed} observed steps, "
        f"{s.seeds} seed(s) per trained method; madg {__version__}; {seconds:.0f} s.",
        "" if not s.quick else "**Quick mode: budgets are tiny; the numbers mean nothing.**",
        "",
        "## Held-out agents (test split)", "",
        "| method | " + " | ".join(metrics) + " |",
        "|---" * (len(metrics) + 1) + "|",
    ]
    for method in res.values:
        if method.startswith("ablation:") or method == "mairl":
            continue
        if not any(m in res.values[method] for m in metrics):
            continue
        lines.append(f"| {method} | " + " | ".join(_fmt(res.summary(method, m))
                                                  for m in metrics) + " |")
    dcr = res.summary("constant_velocity", "data_collision_rate")
    lines += ["", f"Data collision rate on these steps: {_fmt(dcr)}.", ""]
    lines += ["## madg's model: more numbers", "",
              "| metric | value |", "|---|---|"]
    for m in ("ade_mean_embedding", "adaptation_gain", "probe_r2_goal", "probe_r2_weights",
              "ade_in_sample", "fde_in_sample", "train_seconds", "epochs"):
        lines.append(f"| {m} | {_fmt(res.summary('madg', m))} |")
    lines += ["", "## Ablations (test split, held-out agents)", "",
              "| variant | ADE | FDE | collision rate | adaptation gain |", "|---|---|---|---|---|",
              f"| madg (all terms) | {_fmt(res.summary('madg', 'ade'))} | "
              f"{_fmt(res.summary('madg', 'fde'))} | "
              f"{_fmt(res.summary('madg', 'collision_rate'))} | "
              f"{_fmt(res.summary('madg', 'adaptation_gain'))} |"]
    for name in s.ablations:
        m = f"ablation:{name}"
        lines.append(f"| {name}: {ABLATIONS[name][0]} | {_fmt(res.summary(m, 'ade'))} | "
                     f"{_fmt(res.summary(m, 'fde'))} | {_fmt(res.summary(m, 'collision_rate'))}"
                     f" | {_fmt(res.summary(m, 'adaptation_gain'))} |")
    lines.append("")
    lines.append(f"Ablations train for at most {s.ablation_epochs} epochs (the main model "
                 f"{s.epochs}), so compare them with each other.")
    if "mairl" in res.values:
        lines += ["", "## MA-IRL on the prior work's maxent-madg demonstrations", "",
                  f"{s.mairl_demos} demonstrations, {s.mairl_iterations} iterations.", "",
                  "| agent | recovered weights | cosine similarity |", "|---|---|---|"]
        i = 0
        while f"cosine_agent{i}" in res.values["mairl"]:
            w = res.values["mairl"].get(f"weights_agent{i}", [])
            lines.append(f"| {i} | {', '.join(f'{v:.3f}' for v in w)} | "
                         f"{_fmt(res.summary('mairl', f'cosine_agent{i}'), 4)} |")
            i += 1
    lines += ["", "## Targets", "", "| target | measured | met |", "|---|---|---|"]
    for t, m, ok in tg:
        lines.append(f"| {t} | {m} | {'yes' if ok else 'no'} |")
    if res.notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in res.notes]
    if res.stages:
        lines += ["", "## Time per stage", "", "| stage | seconds |", "|---|---|"]
        lines += [f"| {k} | {v:.1f} |" for k, v in res.stages.items()]
    lines += ["", "## Figures", ""]
    for p in sorted((out / "figures").glob("*.png")):
        lines.append(f"![{p.stem}](figures/{p.name})")
    write_text_atomic(out / "report.md", "\n".join(lines) + "\n")
