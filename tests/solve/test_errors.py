"""Bad input raises madg.errors types naming the problem; ill-posed LQ games are reported
(ok=False or SolverError); diverging games are flagged, never returned as silent NaN."""

from __future__ import annotations

import math

import pytest
import torch

from madg.errors import MadgError, NonFiniteError, ShapeError, SolverError
from madg.game import Agent, Game, LinearDynamics, QuadraticCost
from madg.game.library import MAXENT_MADG_X0, maxent_madg_game
from madg.solve import LQGame, SolverSettings, simulate, solve_game, solve_lq_game

F64 = torch.float64


def _crossing(horizon=6):
    x0 = torch.tensor(MAXENT_MADG_X0[2], dtype=F64).unsqueeze(0)
    return maxent_madg_game(x0, horizon=horizon), x0


# ---- input validation ---------------------------------------------------------------------


def test_wrong_x0_shape_raises_shape_error():
    game, x0 = _crossing()
    with pytest.raises(ShapeError, match=r"x0 must be \(B, n=8\)"):
        solve_game(game, x0[:, :7])
    with pytest.raises(ShapeError, match="x0"):
        solve_game(game, x0.unsqueeze(0))
    # Batch disagreeing with the params' batch.
    two = torch.cat([x0, x0])
    game2 = maxent_madg_game(two, horizon=6)
    with pytest.raises(ShapeError, match="batch"):
        solve_game(game2, torch.cat([x0, x0, x0]))
    # The error types are madg's and ValueErrors.
    assert issubclass(ShapeError, MadgError) and issubclass(ShapeError, ValueError)


def test_non_finite_inputs_raise_non_finite_error():
    game, x0 = _crossing()
    bad = x0.clone()
    bad[0, 3] = math.nan
    with pytest.raises(NonFiniteError, match="x0"):
        solve_game(game, bad)
    bad[0, 3] = math.inf
    with pytest.raises(NonFiniteError, match="x0"):
        solve_game(game, bad)
    p = dict(game.params[0])
    p["weights"] = p["weights"].clone()
    p["weights"][0, 1] = math.nan
    with pytest.raises(NonFiniteError, match=r"params\[0\]\['weights'\]"):
        game.with_params((p, game.params[1]))


def test_mismatched_params_and_agents_raise_shape_error():
    game, _ = _crossing()
    with pytest.raises(ShapeError, match="params has 1 entries for 2 agents"):
        Game(agents=game.agents, horizon=6, dt=0.1, params=(game.params[0],))
    # A time-varying parameter shorter than the horizon.
    p = dict(game.params[0])
    p["reference"] = p["reference"][:, :3]
    with pytest.raises(ShapeError, match="reference"):
        game.with_params((p, game.params[1]))
    # Per-agent params with different batch sizes.
    q = dict(game.params[1])
    q["weights"] = q["weights"].expand(3, -1)
    r = dict(game.params[0])
    r["weights"] = r["weights"].expand(2, -1)
    with pytest.raises(ShapeError, match="batch"):
        game.with_params((r, q))


def test_warm_start_shape_is_checked():
    game, x0 = _crossing()
    with pytest.raises(ShapeError, match="warm-start"):
        solve_game(game, x0, warm_start=torch.zeros(1, 5, 4, dtype=F64))


def test_simulate_rejects_mismatched_batch():
    game, x0 = _crossing()
    sol = solve_game(game, x0)
    with pytest.raises(ShapeError, match="batch"):
        simulate(game, sol, x0=torch.cat([x0, x0]))


def test_simulate_rejects_bad_noise_and_a_game_of_another_batch():
    """Found by fuzzing the Python API: temperature=nan and control_noise=-1 sampled
    silently, process_noise=nan was ignored, and a game of 2 games simulated a
    solution of 1 without a word."""
    game, x0 = _crossing()
    sol = solve_game(game, x0)
    for kw, name in ((dict(temperature=math.nan), "temperature"),
                     (dict(temperature=math.inf), "temperature"),
                     (dict(control_noise=-1.0), "control_noise"),
                     (dict(process_noise=math.nan), "process_noise"),
                     (dict(process_noise=-0.1), "process_noise")):
        with pytest.raises(MadgError, match=name):
            simulate(game, sol, **kw)
    two = game.with_params([{k: torch.cat([v, v]) for k, v in p.items()}
                            for p in game.params])
    with pytest.raises(ShapeError, match="the game's params have batch 2, the solution 1"):
        simulate(two, sol)


def test_lq_game_validation():
    b, T, n, M = 1, 3, 2, 2
    kw = dict(
        A=torch.eye(n, dtype=F64).expand(b, T, n, n),
        B=torch.ones(b, T, n, M, dtype=F64),
        Q=torch.eye(n, dtype=F64).expand(b, T, 2, n, n),
        l=torch.zeros(b, T, 2, n, dtype=F64),
        R=torch.eye(M, dtype=F64).expand(b, T, 2, M, M),
        Q_T=torch.eye(n, dtype=F64).expand(b, 2, n, n),
        l_T=torch.zeros(b, 2, n, dtype=F64),
        control_dims=(1, 1),
    )
    LQGame(**kw)  # fine
    with pytest.raises(ShapeError, match=r"LQGame\.R"):
        LQGame(**{**kw, "R": torch.eye(3, dtype=F64).expand(b, T, 2, 3, 3)})
    with pytest.raises(ShapeError, match=r"LQGame\.B"):
        LQGame(**{**kw, "control_dims": (1, 2)})
    nan_l = kw["l"].clone()
    nan_l[0, 1, 0, 0] = math.nan
    with pytest.raises(NonFiniteError, match=r"LQGame\.l"):
        LQGame(**{**kw, "l": nan_l})
    with pytest.raises(ValueError, match="temperature"):
        solve_lq_game(LQGame(**kw), temperature=-1.0)


# ---- ill-posed LQ games -----------------------------------------------------------------


def _singular_coupled_game(batch_ok: bool):
    """Two scalar-control agents, n = 2, T = 1, B^i = e_i, R^ii = 1, terminal
    Z^1 = [[1, 2], [2, 5]], Z^2 = [[5, 2], [2, 1]] (both PD). Then S^ii = 2 > 0 but
    S = [[2, 2], [2, 2]] is singular: the coupled first-order conditions have no unique
    solution. With ``batch_ok`` a second, well-posed game rides in the same batch."""
    Z1 = torch.tensor([[1.0, 2.0], [2.0, 5.0]], dtype=F64)
    Z2 = torch.tensor([[5.0, 2.0], [2.0, 1.0]], dtype=F64)
    games = [torch.stack([Z1, Z2])]
    if batch_ok:
        games.append(torch.stack([torch.eye(2, dtype=F64)] * 2))
    b = len(games)
    return LQGame(
        A=torch.eye(2, dtype=F64).expand(b, 1, 2, 2),
        B=torch.eye(2, dtype=F64).expand(b, 1, 2, 2),
        Q=torch.zeros(b, 1, 2, 2, 2, dtype=F64),
        l=torch.zeros(b, 1, 2, 2, dtype=F64),
        R=torch.eye(2, dtype=F64).expand(b, 1, 2, 2, 2),
        Q_T=torch.stack(games),
        l_T=torch.ones(b, 2, 2, dtype=F64),
        control_dims=(1, 1),
    )


def test_singular_coupled_system_is_reported():
    with pytest.raises(SolverError, match=r"games \[0\]"):
        solve_lq_game(_singular_coupled_game(batch_ok=True))
    sol = solve_lq_game(_singular_coupled_game(batch_ok=True), check=False)
    assert sol.ok.tolist() == [False, True]
    # The well-posed neighbour is solved normally: S = 2 I, P = (B'Z A)/2 = I/2.
    torch.testing.assert_close(sol.P[1, 0], 0.5 * torch.eye(2, dtype=F64))
    assert bool(torch.isfinite(sol.P[1]).all())


def test_indefinite_own_control_hessian_is_reported():
    """R^11 = -1 with Z = 0: agent 1's minimisation is unbounded below."""
    lq = _singular_coupled_game(batch_ok=False)
    R = lq.R.clone()
    R[:, :, 0, 0, 0] = -1.0
    fields = {k: getattr(lq, k) for k in ("A", "B", "Q", "l", "l_T")}
    bad = LQGame(**fields, R=R, Q_T=torch.zeros_like(lq.Q_T), control_dims=(1, 1))
    assert solve_lq_game(bad, check=False).ok.tolist() == [False]
    with pytest.raises(SolverError, match="positive definite"):
        solve_lq_game(bad)


# ---- divergence -------------------------------------------------------------------------


class Cubic:
    """x+ = x^3 + u: from |x0| > 1 the zero-control rollout overflows."""

    state_dim = 1
    control_dim = 1

    def __call__(self, x, u):
        return x**3 + u


def _cubic_game(horizon=12):
    cost = QuadraticCost(Q=torch.eye(1, dtype=F64), R=torch.eye(1, dtype=F64))
    return Game(agents=(Agent(Cubic(), cost),), horizon=horizon, dt=0.1)


def _no_nan(sol):
    return {
        k: bool(torch.isnan(getattr(sol, k)).any())
        for k in ("states", "controls", "gains", "offsets", "covariances", "value_matrices",
                  "value_vectors", "costs", "residual")
    }


def test_diverging_game_is_flagged_and_not_nan():
    game = _cubic_game()
    x0 = torch.tensor([[2.0], [0.5]], dtype=F64)  # game 0 overflows, game 1 is benign
    sol = solve_game(game, x0)
    assert bool(sol.failed[0]) or not bool(sol.converged[0])
    assert not bool(sol.converged[0])
    nan = _no_nan(sol)
    assert not any(nan.values()), f"NaN in {[k for k, v in nan.items() if v]}"
    # The benign game in the same batch is unaffected by its neighbour.
    alone = solve_game(game, x0[1:])
    assert bool(alone.converged[0]) and bool(sol.converged[1])
    torch.testing.assert_close(sol.controls[1], alone.controls[0], rtol=1e-12, atol=1e-12)


def test_unstable_linear_game_is_flagged_and_not_nan():
    """x+ = 1e3 x: the zero-control rollout exceeds the divergence threshold."""
    cost = QuadraticCost(Q=torch.eye(1, dtype=F64), R=torch.eye(1, dtype=F64))
    dyn = LinearDynamics(torch.tensor([[1e3]], dtype=F64), torch.tensor([[1.0]], dtype=F64))
    game = Game(agents=(Agent(dyn, cost),), horizon=200, dt=0.1)
    sol = solve_game(game, torch.tensor([[1.0]], dtype=F64))
    assert bool(sol.failed[0]) or not bool(sol.converged[0])
    nan = _no_nan(sol)
    assert not any(nan.values()), f"NaN in {[k for k, v in nan.items() if v]}"


def test_settings_validation():
    with pytest.raises(ValueError, match="max_iterations"):
        SolverSettings(max_iterations=0)
    with pytest.raises(ValueError, match="tolerance"):
        SolverSettings(tolerance=0.0)
    with pytest.raises(ValueError, match="temperature"):
        SolverSettings(temperature=-0.1)


@pytest.mark.parametrize(
    "name",
    ["tolerance", "temperature", "control_regularization", "state_regularization",
     "divergence_threshold"],
)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_settings_refuse_non_finite_values_naming_the_field(name, value):
    with pytest.raises(NonFiniteError, match=f"SolverSettings.{name} must be finite"):
        SolverSettings(**{name: value})
    SolverSettings(**{name: 0.5})  # a finite value of the same field is accepted


def test_settings_refuse_negative_counts():
    from madg.errors import InvalidValueError

    for name in ("max_forced_steps", "max_step_halvings", "max_regularization_increases",
                 "watchdog_after", "extrapolate_after"):
        with pytest.raises(InvalidValueError, match=name):
            SolverSettings(**{name: -1})
    with pytest.raises(InvalidValueError, match="divergence_threshold"):
        SolverSettings(divergence_threshold=0.0)


def test_bad_types_raise_madg_errors():
    game, _ = _crossing()
    with pytest.raises(MadgError, match="torch.Tensor"):
        game.check_state([0.0] * 8)
    with pytest.raises(TypeError):  # still a TypeError for callers that catch those
        game.check_state([0.0] * 8)
    # an integer x0 (torch.tensor of whole numbers) used to fail deep in the solver
    # ("expected scalar type Float but found Long")
    with pytest.raises(MadgError, match="floating-point tensor.*torch.int64"):
        solve_game(game, torch.zeros(1, 8, dtype=torch.long))


@pytest.mark.parametrize("name", ["tolerance", "temperature", "control_regularization",
                                  "state_regularization", "divergence_threshold"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_solver_settings_are_refused(name, value):
    # temperature=nan used to give converged=True with NaN covariances.
    with pytest.raises(NonFiniteError, match=name):
        SolverSettings(**{name: value})
