"""The line search and the preconditioned L-BFGS, including injected faults."""
import math

import pytest
import torch

from torchmembrane.optim import PreconditionedLBFGS, backtracking


def rosenbrock(x):
    return ((1 - x[:-1]) ** 2).sum() + 100 * ((x[1:] - x[:-1] ** 2) ** 2).sum()


def make_closure(fn, x, parts=False):
    def closure():
        x.grad = None
        loss = fn(x)
        loss.backward()
        return (loss, {"f": loss}) if parts else loss

    return closure


def test_backtracking_on_a_parabola():
    phi = lambda t: (t - 0.3) ** 2  # noqa: E731
    res = backtracking(phi, phi(0.0), -0.6, step=1.0)
    assert res.ok and phi(res.step) <= phi(0.0) + 1e-4 * res.step * -0.6
    assert abs(res.step - 0.3) < 1e-12  # the quadratic model is exact here
    bad = backtracking(phi, phi(0.0), 0.5)
    assert not bad.ok and "descent" in bad.reason


def test_backtracking_never_accepts_non_finite_values():
    seen = []

    def phi(t):
        seen.append(t)
        return math.nan if t > 0.01 else (t - 0.3) ** 2

    res = backtracking(phi, 0.09, -0.6)
    assert res.ok and res.step <= 0.01 and math.isfinite(res.value)
    assert all(s > 0.01 for s in seen[:-1])


def test_rosenbrock_converges():
    x = torch.tensor([-1.2, 1.0, -0.5, 0.8], dtype=torch.float64, requires_grad=True)
    opt = PreconditionedLBFGS([x], max_iter=500, grad_tol_abs=1e-9, grad_tol=0)
    res = opt.step(make_closure(rosenbrock, x))
    assert res.converged, res.reason
    torch.testing.assert_close(x.detach(), torch.ones(4, dtype=torch.float64), atol=1e-6, rtol=0)
    assert res.energy < 1e-12 and res.energy_start > 1


def test_exact_preconditioner_solves_a_quadratic_in_one_iteration():
    gen = torch.Generator().manual_seed(0)
    m = torch.randn(20, 20, generator=gen, dtype=torch.float64)
    a = m @ m.T + 20 * torch.eye(20, dtype=torch.float64)
    b = torch.randn(20, generator=gen, dtype=torch.float64)
    x = torch.zeros(20, dtype=torch.float64, requires_grad=True)
    opt = PreconditionedLBFGS([x], grad_tol_abs=1e-10, grad_tol=0)
    opt.set_preconditioner(lambda v: torch.linalg.solve(a, v))
    res = opt.step(make_closure(lambda x: 0.5 * x @ a @ x - b @ x, x))
    assert res.converged and res.iterations == 1
    torch.testing.assert_close(x.detach(), torch.linalg.solve(a, b))


def test_nan_trial_points_are_rejected():
    calls = {"n": 0}

    def fn(x):
        calls["n"] += 1
        value = ((x - 3.0) ** 2).sum()
        return value if x.detach().abs().max() < 2.0 else value * math.nan  # NaN beyond |x| = 2

    x = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    opt = PreconditionedLBFGS([x], max_iter=50)
    res = opt.step(make_closure(fn, x))
    assert math.isfinite(res.energy)
    assert x.detach().abs().max() < 2.0  # never accepted a non-finite state
    assert res.energy < ((torch.zeros(3) - 3) ** 2).sum().item()


def test_a_raising_closure_restores_the_parameters():
    x = torch.tensor([1.0, 2.0], dtype=torch.float64, requires_grad=True)
    start = x.detach().clone()
    calls = {"n": 0}

    def fn(x):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("solver exploded")
        return ((x - 5.0) ** 2).sum()

    opt = PreconditionedLBFGS([x])
    with pytest.raises(RuntimeError, match="exploded"):
        opt.step(make_closure(fn, x))
    # restored to the last accepted point: the start or a point with lower energy, never the failing trial
    assert ((x.detach() - 5.0) ** 2).sum() <= ((start - 5.0) ** 2).sum()
    assert calls["n"] == 3


def test_zero_gradient_returns_at_once():
    x = torch.ones(4, dtype=torch.float64, requires_grad=True)
    res = PreconditionedLBFGS([x]).step(make_closure(lambda x: ((x - 1.0) ** 2).sum(), x))
    assert res.converged and res.iterations == 0 and res.evaluations == 1


def test_failed_line_search_restores_and_says_why():
    # an objective that increases along every direction the optimizer can take: a wrong gradient
    x = torch.zeros(2, dtype=torch.float64, requires_grad=True)

    def closure():
        x.grad = torch.tensor([1.0, 0.0], dtype=torch.float64)  # claims descent along -e1
        return (x.detach() ** 2).sum() + x.detach()[0].abs() * 10  # but -e1 increases it
    res = PreconditionedLBFGS([x]).step(closure)
    assert not res.converged and "line search failed" in res.reason
    torch.testing.assert_close(x.detach(), torch.zeros(2, dtype=torch.float64))


def test_non_finite_start_names_the_term():
    x = torch.zeros(2, dtype=torch.float64, requires_grad=True)

    def closure():
        x.grad = torch.zeros(2, dtype=torch.float64)
        return torch.tensor(math.inf), {"bending": torch.tensor(1.0), "push": torch.tensor(math.inf)}

    with pytest.raises(FloatingPointError, match="push"):
        PreconditionedLBFGS([x]).step(closure)


def test_parts_change_and_state_dict():
    x = torch.tensor([-1.2, 1.0], dtype=torch.float64, requires_grad=True)
    opt = PreconditionedLBFGS([x], max_iter=5)
    res = opt.step(make_closure(rosenbrock, x, parts=True))
    assert not res.converged and "budget" in res.reason
    assert res.parts_change["f"] == pytest.approx(res.energy - res.energy_start)
    state = opt.state_dict()
    assert len(state["state"][0]["s"]) == 5
    opt2 = PreconditionedLBFGS([x], max_iter=5)
    opt2.load_state_dict(state)
    assert len(opt2._memory["s"]) == 5


@pytest.mark.parametrize("kwargs, match", [(dict(history=0), "history"), (dict(max_iter=1.5), "max_iter"),
                                           (dict(grad_tol=-1.0), "grad_tol"), (dict(energy_tol=math.nan), "energy_tol")])
def test_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PreconditionedLBFGS([torch.zeros(1, requires_grad=True)], **kwargs)
