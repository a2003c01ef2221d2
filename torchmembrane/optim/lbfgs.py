"""L-BFGS with a user-supplied preconditioner, as a closure-based torch optimizer.

The two-loop recursion uses ``H0 = P^{-1}`` where P approximates the Hessian (for the
membrane: the projected Hessian of the local energy terms, factorised once per
quasistatic step); without one, ``H0 = (s.y / y.y) I``.  Each iteration:

    d = -H g;   t: Armijo backtracking from t = 1;   x <- x + t d;
    keep (s, y) = (t d, g_new - g) when s.y > 1e-10 |s| |y| (curvature condition).

Convergence: ``|g|_inf <= max(grad_tol_abs, grad_tol * |g_0|_inf)`` or a relative
energy change below ``energy_tol`` in two consecutive iterations.  A failed line
search restores the parameters of the last accepted point; a closure that raises
restores them and re-raises; a zero gradient at the start returns at once.

Like ``torch.optim.LBFGS``, ``step(closure)`` returns the loss (here the final one,
detached); what the solve did is in ``optimizer.last_result`` (a :class:`SolveResult`).
With an optim.closure.DeferredClosure the line search's trials run the forward pass alone
and only the accepted one backpropagates, bit for bit as a plain closure would.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import torch

from .closure import DeferredClosure
from .linesearch import backtracking


@dataclasses.dataclass
class SolveResult:
    """What one ``step(closure)`` did (``PreconditionedLBFGS.last_result``).

    Attributes:
        converged: a tolerance was met.
        reason: why it stopped, in words.
        iterations, evaluations, line_search_steps: work done.
        energy, energy_start: final and initial objective.
        grad_norm: final |g|_inf.
        parts_change: per-term change of the objective (final - initial), when the
            closure returns ``(loss, parts)``.
    """

    converged: bool
    reason: str
    iterations: int
    evaluations: int
    line_search_steps: int
    energy: float
    energy_start: float
    grad_norm: float
    parts_change: dict = dataclasses.field(default_factory=dict)


class PreconditionedLBFGS(torch.optim.Optimizer):
    """Closure-based L-BFGS with an optional preconditioner and a safe line search.

    Args:
        params: the parameters (usually ``[membrane.control_points]``).
        history: number of (s, y) pairs kept.
        max_iter: iterations per ``step``.
        grad_tol: relative gradient tolerance (to |g_0|_inf).
        grad_tol_abs: absolute gradient tolerance (energy units per parameter unit).
        energy_tol: relative energy change tolerance.

    Attributes:
        last_result: the :class:`SolveResult` of the latest ``step`` (None before the
            first, or when the latest raised).
    """

    def __init__(self, params, history: int = 10, max_iter: int = 200, grad_tol: float = 1e-6,
                 grad_tol_abs: float = 0.0, energy_tol: float = 1e-12):
        for name, value in (("history", history), ("max_iter", max_iter)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        for name, value in (("grad_tol", grad_tol), ("grad_tol_abs", grad_tol_abs), ("energy_tol", energy_tol)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        defaults = dict(history=history, max_iter=max_iter, grad_tol=grad_tol, grad_tol_abs=grad_tol_abs,
                        energy_tol=energy_tol)
        super().__init__(params, defaults)
        if len(self.param_groups) != 1:
            raise ValueError("PreconditionedLBFGS supports a single parameter group")
        self._params = self.param_groups[0]["params"]
        self._precondition: Callable[[torch.Tensor], torch.Tensor] | None = None
        self.last_result: SolveResult | None = None

    def add_param_group(self, param_group: dict) -> None:
        """Add a group of parameters (tensors) with the defaults filled in.

        The same checks as ``torch.optim.Optimizer.add_param_group``, without its dynamo
        guard: importing torch._dynamo on the first call took 1.5 s, a third of a short
        run's start (issue 16).
        """
        if not isinstance(param_group, dict):
            raise TypeError(f"param_group must be a dict, got {type(param_group).__name__}")
        params = param_group["params"]
        if isinstance(params, set):
            raise TypeError("parameters must be an ordered collection (a list), not a set")
        params = [params] if isinstance(params, torch.Tensor) else list(params)
        for p in params:
            if not isinstance(p, torch.Tensor):
                raise TypeError(f"the optimizer takes tensors, got {torch.typename(p)}")
            if not p.is_leaf:
                raise ValueError("can't optimize a non-leaf tensor")
        seen = {id(p) for group in self.param_groups for p in group["params"]}
        if any(id(p) in seen for p in params) or len({id(p) for p in params}) != len(params):
            raise ValueError("a parameter appears in more than one group (or twice)")
        group = {**self.defaults, **param_group, "params": params}
        self.param_groups.append(group)

    # ----------------------------------------------------------- flat views
    def _gather(self) -> torch.Tensor:
        return torch.cat([p.detach().reshape(-1) for p in self._params])

    def _gather_grad(self) -> torch.Tensor:
        return torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in self._params])

    def _assign(self, flat: torch.Tensor) -> None:
        offset = 0
        for p in self._params:
            n = p.numel()
            p.copy_(flat[offset:offset + n].view_as(p))
            offset += n

    # ----------------------------------------------------------- memory
    @property
    def _memory(self) -> dict:
        return self.state.setdefault(self._params[0], {"s": [], "y": []})

    def reset(self) -> None:
        """Forget the curvature pairs (call when the energy landscape changes, e.g. a tether breaks)."""
        self._memory["s"].clear()
        self._memory["y"].clear()

    def set_preconditioner(self, apply: Callable[[torch.Tensor], torch.Tensor] | None) -> None:
        """Use ``apply(v) ~ P^{-1} v`` (flat vectors) as the initial inverse Hessian; resets the memory."""
        self._precondition = apply
        self.reset()

    def _direction(self, g: torch.Tensor) -> torch.Tensor:
        s_list, y_list = self._memory["s"], self._memory["y"]
        q = -g.clone()
        alphas = []
        rhos = [1.0 / torch.dot(y, s) for s, y in zip(s_list, y_list)]
        for s, y, rho in reversed(list(zip(s_list, y_list, rhos))):
            a = rho * torch.dot(s, q)
            alphas.append(a)
            q.add_(y, alpha=-a)
        if self._precondition is not None:
            r = self._precondition(q)
        elif s_list:
            r = q * (torch.dot(s_list[-1], y_list[-1]) / torch.dot(y_list[-1], y_list[-1]))
        else:
            r = q / max(q.abs().max().item(), 1e-300)  # first step: unit max-norm move
        for (s, y, rho), a in zip(zip(s_list, y_list, rhos), reversed(alphas)):
            b = rho * torch.dot(y, r)
            r.add_(s * (a - b))  # tensor scalars: no device sync per pair
        return r

    def _descent(self, g: torch.Tensor) -> tuple[torch.Tensor, float]:
        """A descent direction and its slope g . d < 0: L-BFGS, else without memory, else -g."""
        d = self._direction(g)
        slope = torch.dot(g, d).item()
        if not slope < 0:
            self.reset()
            d = self._direction(g)
            slope = torch.dot(g, d).item()
            if not slope < 0:
                d, slope = -g, -torch.dot(g, g).item()
        return d, slope

    def _remember(self, s: torch.Tensor, y: torch.Tensor) -> None:
        """Keep the pair (s, y) when s . y > 1e-10 |s| |y| (the curvature condition), the newest ``history``."""
        sy = torch.dot(s, y).item()
        if sy > 1e-10 * s.norm().item() * y.norm().item():
            mem = self._memory
            mem["s"].append(s)
            mem["y"].append(y)
            if len(mem["s"]) > self.param_groups[0]["history"]:
                mem["s"].pop(0)
                mem["y"].pop(0)

    def _start(self, evaluate, x0: torch.Tensor) -> tuple[float, dict]:
        """The objective and its parts at the start; a closure that raises restores x0 first."""
        try:
            f, parts0 = evaluate()
        except Exception:
            self._assign(x0)
            raise
        if not math.isfinite(f):
            raise FloatingPointError(
                "the objective is not finite at the starting point"
                + (f" (terms: {', '.join(k for k, v in parts0.items() if not math.isfinite(v))})" if parts0 else "")
            )
        return f, parts0

    # ----------------------------------------------------------- step
    @torch.no_grad()
    def step(self, closure) -> torch.Tensor:
        """Minimise the closure's objective; the closure zeroes grads, evaluates and backpropagates.

        The closure returns the loss tensor, or ``(loss, parts)`` with ``parts`` a dict of
        named scalar tensors.

        Returns:
            the loss at the final (accepted) point, detached; ``float(loss)`` equals
            ``self.last_result.energy``, which with the rest of the solve's details is set
            by every call that returns.
        """
        group = self.param_groups[0]
        counts = {"evaluations": 0}
        self.last_result = None

        deferred = isinstance(closure, DeferredClosure)  # trials backpropagate only once accepted

        def evaluate(gradient: bool = True):
            with torch.enable_grad():
                out = closure() if gradient or not deferred else closure.evaluate()
            counts["evaluations"] += 1
            counts["pending"] = None if gradient or not deferred else out  # its backward, if accepted
            loss, parts = out if isinstance(out, tuple) else (out, {})
            counts["loss"] = torch.as_tensor(loss).detach()  # the tensor behind the float returned
            return float(counts["loss"]), {k: float(torch.as_tensor(v).detach()) for k, v in parts.items()}

        x0 = self._gather()
        f, parts0 = self._start(evaluate, x0)
        g = self._gather_grad()
        loss = counts["loss"]  # the loss tensor at the current point x, beside f
        f_start, parts = f, parts0
        g0_norm = g.abs().max().item()
        tol = max(group["grad_tol_abs"], group["grad_tol"] * g0_norm)
        result = dict(iterations=0, line_search_steps=0)

        def finish(converged, reason):
            self.last_result = SolveResult(
                converged=converged, reason=reason, iterations=result["iterations"],
                evaluations=counts["evaluations"], line_search_steps=result["line_search_steps"],
                energy=f, energy_start=f_start, grad_norm=g.abs().max().item(),
                parts_change={k: parts[k] - parts0[k] for k in parts0 if k in parts},
            )
            return loss

        if g0_norm == 0.0:
            return finish(True, "zero gradient at the start")
        small_changes = 0
        x = x0
        for it in range(1, group["max_iter"] + 1):
            d, slope = self._descent(g)
            trial = {}

            def phi(t):
                self._assign(x + t * d)
                value, trial_parts = evaluate(gradient=False)
                trial["parts"] = trial_parts  # backtracking returns on the accepted evaluation
                trial["loss"] = counts["loss"]
                return value

            try:
                ls = backtracking(phi, f, slope, step=1.0)
            except Exception:
                self._assign(x)
                raise
            result["line_search_steps"] += ls.evaluations
            if not ls.ok:
                self._assign(x)
                evaluate()  # leave the gradients of the restored point in .grad
                self.reset()
                return finish(False, f"line search failed: {ls.reason}")
            parts = trial["parts"]
            if counts["pending"] is not None:  # the accepted trial was the last evaluated: its gradient now
                closure.gradient(counts.pop("pending"))
            g_new = self._gather_grad()
            s = ls.step * d
            self._remember(s, g_new - g)
            change = abs(ls.value - f)
            x, f, g, loss = x + s, ls.value, g_new, trial["loss"]
            result["iterations"] = it
            if g.abs().max().item() <= tol:
                return finish(True, f"gradient below {tol:.3g}")
            small_changes = small_changes + 1 if change <= group["energy_tol"] * max(1.0, abs(f)) else 0
            if small_changes >= 2:
                return finish(True, "energy change below tolerance")
        return finish(False, f"iteration budget of {group['max_iter']} reached")
