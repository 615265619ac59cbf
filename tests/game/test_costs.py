"""Cost features and costs against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from madg.game import (
    AccelerationNorm,
    Collision,
    ControlEffort,
    Cost,
    FeatureCost,
    GoalDistance,
    GoalQuadratic,
    InverseDistance,
    QuadraticCost,
    ReferenceTracking,
    Speed,
)

F64 = torch.float64
T0 = torch.zeros(1, dtype=F64)

# Three agents, state (x, y, vx, vy) each: agent 0 at (3, 4) moving (1, 2); agent 1 at
# (3, 6) (2 m above); agent 2 at (7, 4) (4 m to the right).
X = torch.tensor([[3.0, 4.0, 1.0, 2.0, 3.0, 6.0, 0.0, 0.0, 7.0, 4.0, 0.0, 0.0]], dtype=F64)
U = torch.tensor([[3.0, 4.0, 0.0, 1.0, 1.0, 1.0]], dtype=F64)
OTHERS = ((4, 5), (8, 9))


def test_goal_features():
    p = {"goal": torch.zeros(1, 2, dtype=F64)}
    gd = GoalDistance(position=(0, 1))
    torch.testing.assert_close(gd(X, U, T0, p), torch.tensor([math.sqrt(25 + 1e-3)], dtype=F64))
    gq = GoalQuadratic(position=(0, 1))
    torch.testing.assert_close(gq(X, None, T0, p), torch.tensor([25.0], dtype=F64))
    p1 = {"goal": torch.tensor([[3.0, 6.0]], dtype=F64)}
    torch.testing.assert_close(gq(X, U, T0, p1), torch.tensor([4.0], dtype=F64))


def test_pairwise_features():
    inv = InverseDistance(position=(0, 1), others=OTHERS)
    torch.testing.assert_close(
        inv(X, U, T0, {}), torch.tensor([1 / (2 + 1e-6) + 1 / (4 + 1e-6)], dtype=F64)
    )
    col = Collision(position=(0, 1), others=OTHERS)
    p = {"radius": torch.tensor([0.25], dtype=F64)}
    # d = ||p_i - p_j|| - 2r = 1.5 and 3.5; (0.2 d + 1)^-10
    expected = 1.3**-10 + 1.7**-10
    torch.testing.assert_close(col(X, U, T0, p), torch.tensor([expected], dtype=F64))
    # Deep overlap stays finite and large (the base is clamped positive).
    Y = X.clone()
    Y[0, 4:6] = Y[0, 0:2]
    deep = Collision(position=(0, 1), others=((4, 5),), scale=1.0)(
        Y, U, T0, {"radius": torch.tensor([5.0], dtype=F64)}
    )
    assert bool(torch.isfinite(deep).all()) and float(deep[0]) > 1e20


def test_control_features_and_terminal_zero():
    an = AccelerationNorm(control=(0, 1))
    torch.testing.assert_close(an(X, U, T0, {}), torch.tensor([math.sqrt(25 + 1e-6)], dtype=F64))
    ce = ControlEffort(control=(0, 1))
    torch.testing.assert_close(ce(X, U, T0, {}), torch.tensor([25.0], dtype=F64))
    for f in (an, ce):
        torch.testing.assert_close(f(X, None, T0, {}), torch.zeros(1, dtype=F64))
    torch.testing.assert_close(ControlEffort(control=(2, 3))(X, U, T0, {}),
                               torch.tensor([1.0], dtype=F64))


def test_state_features():
    ref = {"reference": torch.tensor([[3.0, 3.0, 1.0, 0.0]], dtype=F64)}
    rt = ReferenceTracking(state=(0, 1, 2, 3))
    torch.testing.assert_close(rt(X, U, T0, ref), torch.tensor([1.0 + 4.0], dtype=F64))
    sp = Speed(velocity=(2, 3))
    torch.testing.assert_close(sp(X, None, T0, {}), torch.tensor([5.0], dtype=F64))


def test_feature_cost_is_the_weighted_sum():
    feats = (GoalQuadratic(position=(0, 1)), ControlEffort(control=(0, 1)), Speed(velocity=(2, 3)))
    p = {
        "goal": torch.zeros(1, 2, dtype=F64),
        "weights": torch.tensor([[0.5, 2.0, -1.0]], dtype=F64),
    }
    cost = FeatureCost(feats)
    assert cost.names == ("goal_quadratic", "control_effort", "speed")
    torch.testing.assert_close(
        cost.feature_values(X, U, T0, p), torch.tensor([[25.0, 25.0, 5.0]], dtype=F64)
    )
    torch.testing.assert_close(cost(X, U, T0, p), torch.tensor([12.5 + 50.0 - 5.0], dtype=F64))
    # Terminal: control features vanish; terminal=False drops the state features too.
    torch.testing.assert_close(cost(X, None, T0, p), torch.tensor([12.5 - 5.0], dtype=F64))
    torch.testing.assert_close(FeatureCost(feats, terminal=False)(X, None, T0, p),
                               torch.zeros(1, dtype=F64))
    assert isinstance(cost, Cost)


def test_quadratic_cost_hand_value():
    Q = torch.tensor([[2.0, 0.0], [0.0, 4.0]], dtype=F64)
    R = torch.tensor([[6.0]], dtype=F64)
    H = torch.tensor([[1.0, -1.0]], dtype=F64)
    q, r = torch.tensor([1.0, 1.0], dtype=F64), torch.tensor([2.0], dtype=F64)
    Q_T, q_T = 10 * torch.eye(2, dtype=F64), torch.tensor([0.0, -1.0], dtype=F64)
    x, u = torch.tensor([[1.0, 2.0]], dtype=F64), torch.tensor([[3.0]], dtype=F64)
    c = QuadraticCost(Q=Q, R=R, q=q, H=H, r=r, Q_T=Q_T, q_T=q_T)
    # 1/2 x'Qx + q'x + 1/2 u'Ru + u'Hx + r'u = 9 + 3 + 27 - 3 + 6
    torch.testing.assert_close(c(x, u, T0, {}), torch.tensor([42.0], dtype=F64))
    # terminal 1/2 x'Q_T x + q_T'x = 25 - 2
    torch.testing.assert_close(c(x, None, T0, {}), torch.tensor([23.0], dtype=F64))
    # Defaults: Q_T, q_T fall back to Q, q; unset terms are zero.
    c0 = QuadraticCost(Q=Q, R=R)
    torch.testing.assert_close(c0(x, None, T0, {}), torch.tensor([9.0], dtype=F64))
    torch.testing.assert_close(c0(x, u, T0, {}), torch.tensor([36.0], dtype=F64))


@pytest.mark.parametrize("S", [1, 5])
def test_features_are_batch_first(S):
    x = X.expand(S, -1)
    u = U.expand(S, -1)
    p = {"goal": torch.zeros(S, 2, dtype=F64), "radius": torch.full((S,), 0.25, dtype=F64),
         "reference": torch.zeros(S, 4, dtype=F64)}
    t = torch.zeros(S, dtype=F64)
    for f in (GoalDistance((0, 1)), GoalQuadratic((0, 1)), InverseDistance((0, 1), OTHERS),
              Collision((0, 1), OTHERS), AccelerationNorm((0, 1)), ControlEffort((0, 1)),
              ReferenceTracking((0, 1, 2, 3)), Speed((2, 3))):
        v = f(x, u, t, p)
        assert v.shape == (S,), f.name


# ---- closed-form derivatives against autograd -------------------------------------


def _local_features():
    return [
        GoalDistance(position=(0, 1)),
        GoalQuadratic(position=(4, 5)),
        ReferenceTracking(state=(0, 1, 2, 3)),
        Speed(velocity=(2, 3)),
        AccelerationNorm(control=(0, 1)),
        ControlEffort(control=(2, 3)),
    ]


@pytest.mark.parametrize("feature", _local_features(), ids=lambda f: f.name)
def test_local_feature_derivatives_match_autograd(feature):
    gen = torch.Generator().manual_seed(3)
    S, n = 7, X.shape[1]
    x = torch.randn(S, n, generator=gen, dtype=F64)
    u = torch.randn(S, U.shape[1], generator=gen, dtype=F64)
    t = torch.zeros(S, dtype=F64)
    p = {
        "goal": torch.randn(S, 2, generator=gen, dtype=F64),
        "reference": torch.randn(S, 4, generator=gen, dtype=F64),
    }
    ins = list(feature.inputs(n))
    z = torch.cat([x, u], -1)

    def f(zi):
        zz = z.clone()
        zz[:, ins] = zi
        return feature(zz[:, :n], zz[:, n:], t, p)

    zi = z[:, ins].clone().requires_grad_(True)
    (g,) = torch.autograd.grad(f(zi).sum(), zi, create_graph=True)
    H = torch.stack([torch.autograd.grad(g[:, k].sum(), zi, retain_graph=True)[0]
                     for k in range(len(ins))], dim=-1)
    g_cf, H_cf = feature.derivatives(x, u, t, p)
    torch.testing.assert_close(g_cf, g.detach(), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(H_cf, H.detach(), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(
    "feature",
    [InverseDistance(position=(0, 1), others=OTHERS), Collision(position=(0, 1), others=OTHERS)],
    ids=lambda f: f.name,
)
def test_pair_derivatives_match_autograd(feature):
    gen = torch.Generator().manual_seed(4)
    # distances from well inside the collision radius (clamped base) to far away
    delta = torch.randn(9, 2, 2, generator=gen, dtype=F64) * torch.tensor(
        [0.05, 0.3, 1.0, 3.0, 10.0, 0.5, 2.0, 0.01, 0.7], dtype=F64
    ).view(-1, 1, 1)
    p = {"radius": torch.full((9,), 0.25, dtype=F64)}
    dl = delta.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(feature.pair(dl, p).sum(), dl, create_graph=True)
    h0 = torch.autograd.grad(g[..., 0].sum(), dl, retain_graph=True)[0]
    h1 = torch.autograd.grad(g[..., 1].sum(), dl)[0]
    H = torch.stack([h0, h1], dim=-1)
    g_cf, H_cf = feature.pair_derivatives(delta, p)
    torch.testing.assert_close(g_cf, g.detach(), rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(H_cf, H.detach(), rtol=1e-9, atol=1e-10)
