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
    opt.step(make_closure(rosenbrock, x))
    res = opt.last_result
    assert res.converged, res.reason
    torch.testing.assert_close(x.detach(), torch.ones(4, dtype=torch.float64), atol=1e-6, rtol=0)
    assert res.energy < 1e-12 and res.energy_start > 1


def test_a_deferred_closure_backpropagates_accepted_points_only_and_changes_no_bit():
    """With optim.closure.DeferredClosure the line search's trials run the forward pass alone and only
    the accepted one backpropagates: on Rosenbrock (whose full steps are often rejected) the iterates,
    energies and counts are bit for bit those of the plain closure, with fewer backward passes."""
    from torchmembrane.optim.closure import DeferredClosure

    start = torch.tensor([-1.2, 1.0, -0.5, 0.8], dtype=torch.float64)
    runs = {}
    for kind in ("plain", "deferred"):
        x = start.clone().requires_grad_(True)
        backward_passes = {"n": 0}

        def forward():
            x.grad = None
            loss = rosenbrock(x)
            return loss, {"f": loss}

        def backward(loss):
            backward_passes["n"] += 1
            loss.backward()

        deferred = DeferredClosure(forward, backward)
        closure = deferred if kind == "deferred" else lambda: deferred()  # the plain one hides the split
        opt = PreconditionedLBFGS([x], max_iter=40, grad_tol_abs=1e-9, grad_tol=0)
        opt.step(closure)
        runs[kind] = (x.detach().clone(), x.grad.clone(), opt.last_result, backward_passes["n"])
    (x_p, g_p, r_p, b_p), (x_d, g_d, r_d, b_d) = runs["plain"], runs["deferred"]
    assert torch.equal(x_p, x_d) and torch.equal(g_p, g_d)  # the accepted point's gradient is in .grad
    assert (r_p.energy, r_p.iterations, r_p.evaluations) == (r_d.energy, r_d.iterations, r_d.evaluations)
    rejected = r_p.evaluations - r_p.iterations - 1  # trials beyond the start and one per iteration
    assert rejected > 0, "Rosenbrock should reject some full steps"
    assert b_p == r_p.evaluations and b_d == r_d.evaluations - rejected


def test_exact_preconditioner_solves_a_quadratic_in_one_iteration():
    gen = torch.Generator().manual_seed(0)
    m = torch.randn(20, 20, generator=gen, dtype=torch.float64)
    a = m @ m.T + 20 * torch.eye(20, dtype=torch.float64)
    b = torch.randn(20, generator=gen, dtype=torch.float64)
    x = torch.zeros(20, dtype=torch.float64, requires_grad=True)
    opt = PreconditionedLBFGS([x], grad_tol_abs=1e-10, grad_tol=0)
    opt.set_preconditioner(lambda v: torch.linalg.solve(a, v))
    opt.step(make_closure(lambda x: 0.5 * x @ a @ x - b @ x, x))
    res = opt.last_result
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
    opt.step(make_closure(fn, x))
    res = opt.last_result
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
    opt = PreconditionedLBFGS([x])
    loss = opt.step(make_closure(lambda x: ((x - 1.0) ** 2).sum(), x))
    res = opt.last_result
    assert res.converged and res.iterations == 0 and res.evaluations == 1
    assert isinstance(loss, torch.Tensor) and float(loss) == res.energy == 0.0


def test_failed_line_search_restores_and_says_why():
    # an objective that increases along every direction the optimizer can take: a wrong gradient
    x = torch.zeros(2, dtype=torch.float64, requires_grad=True)

    def closure():
        x.grad = torch.tensor([1.0, 0.0], dtype=torch.float64)  # claims descent along -e1
        return (x.detach() ** 2).sum() + x.detach()[0].abs() * 10  # but -e1 increases it
    opt = PreconditionedLBFGS([x])
    loss = opt.step(closure)
    res = opt.last_result
    assert not res.converged and "line search failed" in res.reason
    assert float(loss) == res.energy == res.energy_start == 0.0  # the restored point's loss
    torch.testing.assert_close(x.detach(), torch.zeros(2, dtype=torch.float64))


def test_non_finite_start_names_the_term():
    x = torch.zeros(2, dtype=torch.float64, requires_grad=True)

    def closure():
        x.grad = torch.zeros(2, dtype=torch.float64)
        return torch.tensor(math.inf), {"bending": torch.tensor(1.0), "push": torch.tensor(math.inf)}

    opt = PreconditionedLBFGS([x])
    with pytest.raises(FloatingPointError, match="push"):
        opt.step(closure)
    assert opt.last_result is None


def test_parts_change_and_state_dict():
    x = torch.tensor([-1.2, 1.0], dtype=torch.float64, requires_grad=True)
    opt = PreconditionedLBFGS([x], max_iter=5)
    loss = opt.step(make_closure(rosenbrock, x, parts=True))
    res = opt.last_result
    assert not res.converged and "budget" in res.reason
    assert float(loss) == res.energy
    assert res.parts_change["f"] == pytest.approx(res.energy - res.energy_start)
    state = opt.state_dict()
    assert len(state["state"][0]["s"]) == 5
    opt2 = PreconditionedLBFGS([x], max_iter=5)
    opt2.load_state_dict(state)
    assert len(opt2._memory["s"]) == 5


def test_step_returns_the_final_loss_as_a_detached_tensor():
    x = torch.tensor([-1.2, 1.0, -0.5, 0.8], dtype=torch.float64, requires_grad=True)
    opt = PreconditionedLBFGS([x], max_iter=500, grad_tol_abs=1e-9, grad_tol=0)
    loss = opt.step(make_closure(rosenbrock, x))
    res = opt.last_result
    assert isinstance(loss, torch.Tensor) and loss.dtype == torch.float64 and loss.grad_fn is None
    assert res.converged and res.iterations > 1
    assert loss.item() == res.energy  # bit-for-bit, not approximately
    assert loss.item() == rosenbrock(x.detach()).item()  # the loss at the parameters left in place


def test_grad_tol_abs_is_a_param_group_option():
    x = torch.tensor([-1.2, 1.0], dtype=torch.float64, requires_grad=True)
    opt = PreconditionedLBFGS([x], max_iter=500, grad_tol=0)
    opt.param_groups[0]["grad_tol_abs"] = 1e-3
    opt.step(make_closure(rosenbrock, x))
    loose = opt.last_result
    opt.param_groups[0]["grad_tol_abs"] = 1e-10
    opt.step(make_closure(rosenbrock, x))
    assert loose.converged and loose.reason == "gradient below 0.001" and loose.grad_norm <= 1e-3
    assert opt.last_result.converged and opt.last_result.grad_norm <= 1e-10


@pytest.mark.parametrize("make_optimizer", [
    lambda p: PreconditionedLBFGS(p, grad_tol_abs=1e-10, grad_tol=0),
    lambda p: torch.optim.LBFGS(p, max_iter=100, line_search_fn="strong_wolfe", tolerance_grad=1e-10,
                               tolerance_change=0.0),
], ids=["PreconditionedLBFGS", "torch.optim.LBFGS"])
def test_swappable_with_torch_lbfgs(make_optimizer):
    """The same calling code drives both optimizers to the minimum of a quadratic."""
    a = torch.tensor([[3.0, 1.0], [1.0, 2.0]], dtype=torch.float64)
    b = torch.tensor([1.0, -1.0], dtype=torch.float64)
    x = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    opt = make_optimizer([x])

    def closure():
        opt.zero_grad()
        loss = 0.5 * x @ a @ x - b @ x
        loss.backward()
        return loss

    loss = opt.step(closure)  # ours: the final loss; torch.optim.LBFGS: the loss of its first evaluation
    x_star = torch.linalg.solve(a, b)
    assert isinstance(loss, torch.Tensor) and loss.shape == ()
    torch.testing.assert_close(x.detach(), x_star, atol=1e-8, rtol=0)
    with torch.no_grad():
        assert float(0.5 * x @ a @ x - b @ x) == pytest.approx(-0.5 * float(b @ x_star), rel=1e-12)


@pytest.mark.parametrize("kwargs, match", [(dict(history=0), "history"), (dict(max_iter=1.5), "max_iter"),
                                           (dict(grad_tol=-1.0), "grad_tol"), (dict(energy_tol=math.nan), "energy_tol")])
def test_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PreconditionedLBFGS([torch.zeros(1, requires_grad=True)], **kwargs)
