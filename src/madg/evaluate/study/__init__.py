"""The one-command study (``madg run``): data, model, baselines, evaluation, ablations,
and the report.

Steps, each reported as it runs (a live bar on a terminal, one line per job otherwise):

1. generate the study's data set (default: 500 ``crossing`` episodes, seeded);
2. train madg's model over ``seeds`` seeds; for every seed fit the held-out (test)
   agents' embeddings online on the first k steps with frozen networks and predict the
   rest (the protocol of :mod:`madg.evaluate.protocol`, madg's model behind the same
   predictor interface as the baselines); also the mean embedding (no adaptation), the
   in-sample setting and the embedding probe;
3. the baselines: constant velocity, behaviour cloning (per seed), the true-cost oracle,
   the paper's prototype preset (per seed), and MA-IRL on the prior work's
   ``maxent-madg`` demonstrations (weight recovery, cosine similarity);
4. ablations: every variant trained and evaluated over the same seeds;
5. ``report/``: ``report.md`` (settings, tables of every metric for every method, the
   ablation table, the targets and whether they are met), ``metrics.json`` (every number
   of those tables: method, metric, mean, std, seeds), ``settings.json`` and figures.

Modules: :mod:`~madg.evaluate.study.settings` (the settings, ablations and training
configurations), :mod:`~madg.evaluate.study.experiments` (each job),
:mod:`~madg.evaluate.study.jobs` (where jobs run: this process or Dask),
:mod:`~madg.evaluate.study.results` (what they return, keyed by :class:`RunKey`),
:mod:`~madg.evaluate.study.run` (the schedule) and :mod:`~madg.evaluate.study.report`.

No number is tuned on the test split: training uses train/val only; the test split is
touched once per method, by the protocol.
"""

from madg.evaluate.study.jobs import JobError
from madg.evaluate.study.report import targets
from madg.evaluate.study.results import Results, RunKey
from madg.evaluate.study.run import report_order, run_study
from madg.evaluate.study.settings import (
    ABLATIONS,
    BASELINES,
    DEFAULT_ABLATIONS,
    StudySettings,
    load_study_config,
)

__all__ = [
    "ABLATIONS",
    "BASELINES",
    "DEFAULT_ABLATIONS",
    "JobError",
    "Results",
    "RunKey",
    "StudySettings",
    "load_study_config",
    "report_order",
    "run_study",
    "targets",
]
