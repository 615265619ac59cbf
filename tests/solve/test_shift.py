"""The solver's shift rule (madg.solve.shift), shared by every LQ solve that regularises."""

from __future__ import annotations

import torch

from madg.solve.shift import grow_shift, lowered_shift, raised_shift


def test_raise_and_lower_follow_the_rule() -> None:
    mu = torch.tensor([0.0, 1e-4, 1e-3, 5.0], dtype=torch.float64)
    torch.testing.assert_close(raised_shift(mu), torch.tensor([1e-3, 1e-3, 1e-2, 50.0],
                                                              dtype=torch.float64))
    low = lowered_shift(torch.tensor([1e-2, 1e-3, 0.5], dtype=torch.float64), 7e-6)
    torch.testing.assert_close(low, torch.tensor([1e-3, 7e-6, 0.05], dtype=torch.float64))
    # bit for bit the solver's former mu * 0.1
    x = torch.rand(1000, dtype=torch.float64) + 0.01
    assert torch.equal(lowered_shift(x, 0.0), x * 0.1)


def test_growth_stops_at_the_first_shift_that_is_ok_per_game_and_at_the_cap() -> None:
    need = torch.tensor([0.0, 2e-3, 0.5, 1e9], dtype=torch.float64)  # smallest ok shift
    calls: list[torch.Tensor] = []

    def probe(m: torch.Tensor) -> torch.Tensor:
        calls.append(m.clone())
        return m >= need

    mu0 = torch.zeros(4, dtype=torch.float64)
    mu, ok = grow_shift(mu0, probe(mu0), probe, increases=4)
    torch.testing.assert_close(mu, torch.tensor([0.0, 1e-2, 1.0, 1.0], dtype=torch.float64))
    assert ok.tolist() == [True, True, True, False]  # the last one hit the cap
    assert len(calls) == 5
    # nothing to raise: no probe
    calls.clear()
    same, _ = grow_shift(mu, torch.ones(4, dtype=torch.bool), probe, increases=4)
    assert torch.equal(same, mu) and not calls
