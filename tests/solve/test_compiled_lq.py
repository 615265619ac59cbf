"""The LQ solution as one compiled autograd node (madg.solve.compiled_lq) against autograd
through the torch recursion (solve_lq_autograd), in float64: every output and the
gradient of every LQ field for seeds on every output; float32 games; its callers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_lq_adjoint import _random_lq

from madg.solve.compiled_lq import _CompiledLQ, compiled_lq_serves, solve_lq_compiled
from madg.solve.differentiable import solve_lq_autograd
from madg.solve.lq import LQGame

FIELDS = ("A", "B", "Q", "l", "R", "H", "r", "Q_T", "l_T")


def _outputs(sol):
    return [sol.P, sol.a, sol.own_hessian, sol.control_gradient, sol.Z, sol.zeta]


def _grads(solve, lq, seeds, fields=FIELDS, dtype=torch.float64):
    leaves = {k: getattr(lq, k).to(dtype).clone().requires_grad_(True) for k in fields}
    rest = {k: getattr(lq, k).to(dtype) for k in FIELDS if k not in fields}
    sol = solve(LQGame.trusted(control_dims=lq.control_dims, **leaves, **rest))
    outs = _outputs(sol)
    loss = sum((o * s.to(o.dtype)).sum() for o, s in zip(outs, seeds, strict=True)
               if s is not None)
    grads = torch.autograd.grad(loss, list(leaves.values()))
    return [o.detach() for o in outs], dict(zip(leaves, grads, strict=True)), sol.ok


def _sym(k, g):
    # autograd gives the gradient of the matrices as used: Q, R, Q_T enter symmetrised
    # (compare the symmetric parts, all a symmetric perturbation sees)
    return 0.5 * (g + g.mT) if k in ("Q", "R", "Q_T") else g


@pytest.mark.parametrize(("b", "n", "dims"), [(70, 4, (1, 2)), (2, 6, (2, 3)), (5, 4, (2, 2))])
def test_outputs_and_gradients_equal_autograd_through_the_torch_recursion(rng, b, n, dims):
    """(70 games: two blocks of lanes; two games: the one-lane build; seeds on P, a, the
    own-control Hessians, the control gradients and the first values.)"""
    lq = _random_lq(rng, b=b, n=n, dims=dims)
    ref_out = _outputs(solve_lq_autograd(lq))
    seeds = [torch.as_tensor(rng.standard_normal(o.shape)) for o in ref_out]
    want, want_g, want_ok = _grads(solve_lq_autograd, lq, seeds)
    got, got_g, got_ok = _grads(solve_lq_compiled, lq, seeds)
    assert bool(want_ok.all()) and torch.equal(want_ok, got_ok)
    for w, h in zip(want, got, strict=True):
        torch.testing.assert_close(h, w, rtol=1e-10, atol=1e-12)
    for k in FIELDS:
        torch.testing.assert_close(_sym(k, got_g[k]), _sym(k, want_g[k]), rtol=1e-9,
                                   atol=1e-10, msg=k)


@pytest.mark.parametrize("only", range(6))
def test_each_output_seed_reaches_the_fields(rng, only):
    # One output seeded at a time: each path through the adjoint on its own (a seed the
    # kernel dropped would give zero gradients here and fail against autograd).
    lq = _random_lq(rng, b=4, n=4, dims=(1, 2))
    ref_out = _outputs(solve_lq_autograd(lq))
    seeds = [torch.as_tensor(rng.standard_normal(o.shape)) if i == only else None
             for i, o in enumerate(ref_out)]
    _, want_g, _ = _grads(solve_lq_autograd, lq, seeds)
    _, got_g, _ = _grads(solve_lq_compiled, lq, seeds)
    assert max(float(want_g[k].abs().max()) for k in FIELDS) > 1e-3
    for k in FIELDS:
        torch.testing.assert_close(_sym(k, got_g[k]), _sym(k, want_g[k]), rtol=1e-9,
                                   atol=1e-10, msg=(only, k))


def test_only_the_fields_asked_for_get_gradients(rng):
    lq = _random_lq(rng, b=3, n=4, dims=(1, 2))
    seeds = [torch.as_tensor(rng.standard_normal(o.shape))
             for o in _outputs(solve_lq_autograd(lq))]
    _, want_g, _ = _grads(solve_lq_autograd, lq, seeds, fields=("R", "l_T"))
    _, got_g, _ = _grads(solve_lq_compiled, lq, seeds, fields=("R", "l_T"))
    for k in ("R", "l_T"):
        torch.testing.assert_close(_sym(k, got_g[k]), _sym(k, want_g[k]), rtol=1e-9, atol=1e-10)


def test_float32_games_are_solved_in_float64_and_cast_back(rng):
    lq = _random_lq(rng, b=6, n=4, dims=(1, 2))
    seeds = [torch.as_tensor(rng.standard_normal(o.shape))
             for o in _outputs(solve_lq_autograd(lq))]
    want, want_g, _ = _grads(solve_lq_autograd, lq, seeds)
    got, got_g, _ = _grads(solve_lq_compiled, lq, seeds, dtype=torch.float32)
    for w, h in zip(want, got, strict=True):
        assert h.dtype == torch.float32
        torch.testing.assert_close(h.double(), w, rtol=1e-5, atol=1e-5)
    for k in FIELDS:
        assert got_g[k].dtype == torch.float32
        torch.testing.assert_close(_sym(k, got_g[k]).double(), _sym(k, want_g[k]),
                                   rtol=1e-4, atol=1e-4, msg=k)


def test_gradcheck_and_no_gradients_of_gradients(rng):
    lq = _random_lq(rng, b=2, T=3, n=2, dims=(1, 1))
    values = [getattr(lq, k).clone().requires_grad_(True) for k in FIELDS]

    def f(*vals):
        # Q, R and Q_T are symmetric in every LQ game (their gradients: the symmetric
        # parts), so the check perturbs them symmetrically
        vals = [0.5 * (v + v.mT) if k in ("Q", "R", "Q_T") else v
                for k, v in zip(FIELDS, vals, strict=True)]
        P, a, own, y, Z, zeta, _ = _CompiledLQ.apply(lq.control_dims, *vals)
        return P, a, own, y, Z, zeta

    assert torch.autograd.gradcheck(f, values, eps=1e-6, atol=1e-6)
    P = f(*values)[0]
    (g,) = torch.autograd.grad(P.sum(), values[4], create_graph=True)
    with pytest.raises(RuntimeError,
                       match="once_differentiable|differentiate|does not require grad"):
        g.sum().backward()


def test_the_kernels_off_serve_nothing(rng, monkeypatch):
    lq = _random_lq(rng, b=2, n=4, dims=(1, 2))
    assert compiled_lq_serves(lq)
    monkeypatch.setenv("MADG_NO_KERNEL", "1")
    assert not compiled_lq_serves(lq)


def test_the_learned_games_likelihood_gradient_is_the_torch_recursions(rng, monkeypatch):
    # the training's likelihood takes the compiled node; with the kernels off, the torch
    # recursion: the same log-likelihood and gradients (float64 game)
    from madg.learn.game_likelihood import lq_log_likelihood

    lq = _random_lq(rng, b=8, T=6, n=4, dims=(2, 2))
    out = {}
    for off in ("", "1"):
        monkeypatch.setenv("MADG_NO_KERNEL", off)
        R = lq.R.clone().requires_grad_(True)
        Q = lq.Q.clone().requires_grad_(True)
        g = LQGame.trusted(control_dims=lq.control_dims, R=R, Q=Q,
                           **{k: getattr(lq, k) for k in FIELDS if k not in ("R", "Q")})
        lik = lq_log_likelihood(g, temperature=0.5)
        gR, gQ = torch.autograd.grad(lik.log_prob.sum(), [R, Q])
        out[off] = (lik.log_prob.detach(), lik.ok, _sym("R", gR), _sym("Q", gQ))
    assert bool(out[""][1].all())
    for h, w in zip(out[""], out["1"], strict=True):
        if h.dtype == torch.bool:
            assert torch.equal(h, w)
        else:
            torch.testing.assert_close(h, w, rtol=1e-9, atol=1e-10)
    assert np.isfinite(out[""][0].numpy()).all()


def test_writing_into_an_output_leaves_the_gradient_alone(rng):
    # the outputs are copies, not views of what the backward reads
    lq = _random_lq(rng, b=3, n=4, dims=(1, 2))
    R = lq.R.clone().requires_grad_(True)
    g = LQGame.trusted(control_dims=lq.control_dims, R=R,
                       **{k: getattr(lq, k) for k in FIELDS if k != "R"})
    (want,) = torch.autograd.grad(solve_lq_compiled(g).a.sum(), R)
    sol = solve_lq_compiled(g)
    loss = sol.a.sum()
    with torch.no_grad():
        sol.P.mul_(100.0)  # an output the loss does not use, written in place
    (got,) = torch.autograd.grad(loss, R)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
