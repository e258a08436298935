"""Dense Levenberg–Marquardt (§4.2 "Interactive Numerical Solver").

Minimises E(θ) = Σ r(θ)² for a residual function that also returns its
Jacobian. Damping follows Nielsen's rule (gain-ratio driven, doubled on
rejection) or, with ``damping="dg"``, fixed factors (÷``down`` on an accepted
step, ×``up`` on a rejected one). The damping matrix is diag(JᵀJ) floored so
parameters that do not act yet (a basis axis of zero) stay solvable; with
``scaling="max"`` it is the running maximum of that diagonal over the
iterations (Moré's scaling, as in MINPACK), so a parameter whose column
shrinks as the solve goes on keeps its damping instead of taking ever longer
steps that are then rejected.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch


@dataclass
class LMReport:
    iterations: int = 0
    objective_before: float = 0.0
    objective_after: float = 0.0
    gradient_norm: float = 0.0
    solve_ms: float = 0.0
    rejected: int = 0
    status: str = ""
    history: list = field(default_factory=list)
    elapsed_ms: list = field(default_factory=list)     # per history entry: ms since the solve began

    def ms_to_reach(self, objective: float) -> float | None:
        """Milliseconds until E first fell to ``objective`` or below (None: it did not)."""
        for (e, _), ms in zip(self.history, self.elapsed_ms):
            if e <= objective:
                return ms
        return self.solve_ms if self.objective_after <= objective else None

    def objectives(self) -> list[float]:
        """E at the initial θ and after each accepted step (what ``liquidctl report`` plots)."""
        es = [e for e, _ in self.history]
        if not es or es[-1] != self.objective_after:
            es.append(self.objective_after)
        return es

    def as_dict(self) -> dict:
        return {"iterations": self.iterations, "objective_before": self.objective_before,
                "objective_after": self.objective_after, "gradient_norm": self.gradient_norm,
                "solve_ms": self.solve_ms, "status": self.status, "objective_history": self.objectives()}


def levenberg_marquardt(fun, theta0: torch.Tensor, max_iter: int = 100, gtol: float = 1e-3,
                        ftol: float = 1e-6, etol: float = 1e-4, ptol: float = 2e-3, window: int = 5,
                        lam0: float = 1e-3, on_step=None, damping: str = "nielsen",
                        down: float = 3.0, up: float = 2.0, scaling: str = "diag") -> tuple[torch.Tensor, LMReport]:
    """``fun(θ, jacobian: bool) -> (r (R,), J (R, n) or None)``; θ any shape (solved flat).

    ``on_step(iteration, θ, E)``, when given, is called after every accepted step (an editor draws
    the liquid moving toward the solution while the solve goes on).

    Stops on the first of these rules; the report's ``status`` names it:

    - ``gradient``: ‖∇E‖₂ = ‖2 Jᵀr‖₂ < ``gtol`` (a stationary point);
    - ``converged``: an accepted step lowered E by less than ``ftol``
      relative, or E fell below ``etol`` times its initial value;
    - ``plateau``: the last ``window`` iterations together lowered E by less
      than ``ptol`` relative (the deformation no longer changes visibly);
      ``ptol`` = 0 turns this rule and ``converged`` off, so the solve runs
      until ``gtol``, ``max_iter`` or ``no_progress``;
    - ``max_iter``: ``max_iter`` iterations without meeting another rule;
    - ``no_progress``: no step along the damped direction lowers E any more
      (damping past 1e12): the last accepted θ is returned.
    """
    if damping not in ("nielsen", "dg") or scaling not in ("diag", "max"):
        raise ValueError(f"levenberg_marquardt: unknown damping {damping!r} or scaling {scaling!r}")
    t0 = time.perf_counter()
    shape = theta0.shape
    work = theta0.dtype                      # the residual's dtype; the normal equations are float64
    theta = theta0.reshape(-1).double()
    r, J = (t.double() for t in fun(theta.view(shape).to(work), True))
    E = float(r @ r)
    rep = LMReport(objective_before=E)
    lam, nu = lam0, 2.0
    status = "max_iter"
    for it in range(max_iter):
        g = J.T @ r
        gnorm = 2 * float(g.norm())
        rep.history.append((E, gnorm))
        rep.elapsed_ms.append((time.perf_counter() - t0) * 1e3)
        if gnorm < gtol:
            status = "gradient"
            break
        A = J.T @ J
        diag = torch.diagonal(A).clone()
        diag = torch.maximum(diag, diag.max() * 1e-6 + 1e-12)
        if scaling == "max":
            dmax = diag if it == 0 else torch.maximum(dmax, diag)
            diag = dmax
        while True:
            step = torch.linalg.solve(A + lam * torch.diag(diag), -g)
            r_new = fun((theta + step).view(shape).to(work), False)[0].double()
            E_new = float(r_new @ r_new)
            predicted = float(-(2 * g @ step) - step @ A @ step)
            if E_new < E and predicted > 0:
                rho = (E - E_new) / predicted
                if damping == "nielsen":
                    lam *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
                    nu = 2.0
                else:
                    lam /= down
                break
            rep.rejected += 1
            if damping == "nielsen":
                lam *= nu
                nu *= 2
            else:
                lam *= up
            if lam > 1e12:
                break
        rep.iterations = it + 1
        if not (E_new < E):
            status = "no_progress"
            break
        theta = theta + step
        dE = E - E_new
        if on_step is not None:           # before the next Jacobian: an editor's preview comes one evaluation sooner
            on_step(it + 1, theta.view(shape).to(work), E_new)
        r, J = (t.double() for t in fun(theta.view(shape).to(work), True))
        E = float(r @ r)
        if ptol > 0 and (dE < ftol * max(E, 1e-30) or E < etol * rep.objective_before):
            status = "converged"
            break
        if ptol > 0 and len(rep.history) >= window and rep.history[-window][0] - E < ptol * E:
            status = "plateau"
            break
    g = J.T @ r
    rep.gradient_norm = 2 * float(g.norm())
    rep.objective_after = E
    rep.status = status if status != "max_iter" or rep.gradient_norm >= gtol else "gradient"
    rep.solve_ms = (time.perf_counter() - t0) * 1e3
    return theta.view(shape).to(work), rep
