"""Bootstrap intervals cover at the nominal rate; verdicts need the paired interval to
exclude zero; the seed spread and the per-episode metrics agree with closed forms."""

from __future__ import annotations

import pytest
import torch

from madg.errors import ShapeError
from madg.evaluate import metrics as M
from madg.evaluate import statistics as S

F64 = torch.float64


@pytest.mark.parametrize("distribution", ["normal", "exponential"])
def test_interval_covers_the_true_mean_at_the_nominal_rate(distribution: str):
    # 400 independent data sets of 100 episodes each, one interval per row.
    g = torch.Generator().manual_seed(1)
    if distribution == "normal":
        x, mean = 0.45 + 0.1 * torch.randn(400, 100, generator=g, dtype=F64), 0.45
    else:
        x, mean = torch.empty(400, 100, dtype=F64).exponential_(2.0, generator=g), 0.5
    ci = S.percentile_interval(x, level=0.95, resamples=2000, seed=3)
    coverage = float(ci.covers(mean).double().mean())
    assert 0.92 <= coverage <= 0.98, coverage
    # Negative control: a 50 % interval covers about half the time, not 95 %.
    half = S.percentile_interval(x, level=0.5, resamples=2000, seed=3)
    assert 0.40 <= float(half.covers(mean).double().mean()) <= 0.60


def test_interval_width_matches_the_standard_error():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(200, generator=g, dtype=F64)
    ci = S.percentile_interval(x, resamples=8000, seed=0)
    se = float(x.std(correction=0)) / 200**0.5
    assert float(ci.high - ci.low) == pytest.approx(2 * 1.96 * se, rel=0.08)
    assert float(ci.estimate) == pytest.approx(float(x.mean()))


def test_same_seed_same_interval_and_other_seed_other_interval():
    x = torch.rand(50, generator=torch.Generator().manual_seed(0), dtype=F64)
    a, b = S.percentile_interval(x, seed=5), S.percentile_interval(x, seed=5)
    c = S.percentile_interval(x, seed=6)
    assert float(a.low) == float(b.low) and float(a.high) == float(b.high)
    assert float(a.low) != float(c.low)


def test_verdict_flips_from_undecided_to_better_when_the_difference_grows():
    g = torch.Generator().manual_seed(2)
    b = 0.5 + 0.2 * torch.rand(60, generator=g, dtype=F64)
    noise = 0.05 * torch.randn(60, generator=g, dtype=F64)
    # Tiny shift, inside the noise: no verdict either way.
    small = S.compare(b - 0.001 + noise, b)
    assert small.verdict == S.Verdict.UNDECIDED
    assert bool(small.difference.covers(0.0))
    large = S.compare(b - 0.1 + noise, b)
    assert large.verdict == S.Verdict.BETTER and large.verdict == "better"
    assert float(large.difference.high) < 0
    assert S.compare(b + 0.1 + noise, b).verdict == S.Verdict.WORSE
    # Higher is better (e.g. goal reach): the same numbers read the other way.
    assert S.compare(b - 0.1 + noise, b, lower_is_better=False).verdict == S.Verdict.WORSE


def test_pairing_detects_what_unpaired_intervals_cannot():
    # Per-episode difficulty varies a lot; method a is better by 0.02 on every episode.
    g = torch.Generator().manual_seed(4)
    b = torch.rand(50, generator=g, dtype=F64)
    a = b - 0.02
    c = S.compare(a, b)
    assert c.verdict == S.Verdict.BETTER
    assert bool(c.a.covers(float(c.b.estimate)))  # the marginal intervals overlap
    torch.testing.assert_close(c.difference.low, torch.tensor(-0.02, dtype=F64))


def test_paired_difference_rejects_unpaired_shapes():
    with pytest.raises(ShapeError):
        S.paired_difference(torch.zeros(5), torch.zeros(6))
    with pytest.raises(ShapeError):
        S.compare(torch.zeros(2, 5), torch.zeros(2, 5))


def test_seed_spread_and_format():
    s = S.seed_spread([0.40, 0.45, 0.50])
    assert s.mean == pytest.approx(0.45) and s.std == pytest.approx(0.05)
    assert (s.low, s.high, s.seeds) == (0.40, 0.50, 3)
    assert S.seed_spread([0.3]).std == 0.0
    ci = S.Interval(torch.tensor(0.4523), torch.tensor(0.4312), torch.tensor(0.4704), 0.95)
    assert S.format_interval(ci) == "0.452 [0.431, 0.470]" == str(ci)
    nan = S.Interval(torch.tensor(float("nan")), torch.tensor(0.0), torch.tensor(1.0), 0.95)
    assert S.format_interval(nan) == "n/a"


def test_episode_metrics_average_to_the_protocol_metrics():
    g = torch.Generator().manual_seed(0)
    pred, true = torch.randn(2, 7, 9, 3, 4, generator=g, dtype=F64)
    torch.testing.assert_close(S.episode_ade(pred, true).mean(), M.ade(pred, true))
    torch.testing.assert_close(S.episode_fde(pred, true).mean(), M.fde(pred, true))
    assert S.episode_ade(pred, true).shape == (7,)


def _paired_draws(g: torch.Generator, n: int, p_data: float, flip_on: float,
                  flip_off: float) -> tuple[torch.Tensor, torch.Tensor]:
    d = (torch.rand(n, generator=g, dtype=torch.float64) < p_data).double()
    u = torch.rand(n, generator=g, dtype=torch.float64)
    pred = torch.where(d > 0, (u >= flip_on).double(), (u < flip_off).double())
    return pred, d


@pytest.mark.parametrize(("p_data", "flip_on", "flip_off"),
                         [(0.06, 0.1, 0.01), (0.06, 0.0, 0.02), (0.3, 0.2, 0.1)])
def test_paired_proportion_interval_covers_the_true_difference(p_data: float, flip_on: float,
                                                               flip_off: float) -> None:
    # Paired 0/1 draws (a prediction's collisions against the data's) of known rates;
    # rare discordance is where the percentile bootstrap undercovers (negative control).
    g = torch.Generator().manual_seed(0)
    true = p_data * (1 - flip_on) + (1 - p_data) * flip_off - p_data
    cover = boot_cover = 0
    reps, boot_reps = 600, 200
    for r in range(reps):
        pred, d = _paired_draws(g, 50, p_data, flip_on, flip_off)
        cover += bool(S.paired_proportion_difference(pred, d).covers(true))
        if r < boot_reps:
            boot_cover += bool(S.paired_difference(pred, d, resamples=500, seed=r).covers(true))
    assert cover / reps >= 0.93
    if p_data < 0.1:  # rare events: the bootstrap's interval is too short
        assert boot_cover / boot_reps < 0.85


def test_paired_proportion_interval_keeps_a_width_where_the_bootstrap_collapses() -> None:
    # Both collide in the same 3 of 50 episodes: the bootstrap gives [0, 0].
    a = torch.zeros(50, dtype=torch.float64)
    a[[11, 16, 17]] = 1.0
    boot = S.paired_difference(a, a)
    assert float(boot.low) == float(boot.high) == 0.0
    iv = S.paired_proportion_difference(a, a)
    assert float(iv.estimate) == 0.0
    assert -0.1 < float(iv.low) < -0.03 and 0.03 < float(iv.high) < 0.1
    # More episodes, a shorter interval; a large difference excludes 0.
    big = a.repeat(4)
    assert float(S.paired_proportion_difference(big, big).high) < float(iv.high)
    b = torch.zeros(50, dtype=torch.float64)
    b[:25] = 1.0
    assert float(S.paired_proportion_difference(b, a).low) > 0
    lo, hi = S.wilson_interval(3, 50)
    assert lo == pytest.approx(0.02061, abs=1e-4) and hi == pytest.approx(0.16217, abs=1e-4)
