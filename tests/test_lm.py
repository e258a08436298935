"""The Levenberg–Marquardt loop's stopping rules: each ends the solve where its name says."""
import torch

from liquidctl.lm import levenberg_marquardt


def rosenbrock(t, jac):
    """Residuals (10(y − x²), 1 − x) with their exact Jacobian; the minimum E = 0 is at (1, 1)."""
    x, y = t[0], t[1]
    r = torch.stack([10 * (y - x * x), 1 - x])
    J = torch.stack([torch.stack([-20 * x, torch.ones_like(x) * 10]),
                     torch.stack([-torch.ones_like(x), torch.zeros_like(x)])]) if jac else None
    return r, J


START = torch.tensor([-1.2, 1.0], dtype=torch.float64)


def test_gtol_ends_the_solve_at_that_gradient_norm_once_the_plateau_rule_is_off():
    norms = []
    for gtol in (1e-1, 1e-4, 1e-8):
        theta, rep = levenberg_marquardt(rosenbrock, START, 200, gtol, ptol=0.0)
        assert rep.status == "gradient" and rep.gradient_norm < gtol
        norms.append(rep.gradient_norm)
    assert norms[2] < norms[1] < norms[0]
    assert torch.allclose(theta, torch.ones(2, dtype=torch.float64), atol=1e-6)


def test_the_good_enough_rules_stop_first_by_default_and_max_iter_caps():
    _, rep = levenberg_marquardt(rosenbrock, START, 200, 1e-8)
    assert rep.status in ("converged", "plateau") and rep.gradient_norm > 1e-8
    _, rep = levenberg_marquardt(rosenbrock, START, 3, 1e-8, ptol=0.0)
    assert rep.status == "max_iter" and rep.iterations == 3


def test_no_progress_keeps_the_best_theta():
    def flat_then_wall(t, jac):          # a residual that no step can lower: E is at its minimum already
        r = torch.stack([t[0] * 0 + 1.0, t[1] * 0 + 2.0])
        return r, (torch.eye(2, dtype=t.dtype) if jac else None)

    theta, rep = levenberg_marquardt(flat_then_wall, START, 50, 1e-8, ptol=0.0)
    assert rep.status == "no_progress" and torch.equal(theta, START)


def test_on_step_sees_every_accepted_step_and_ends_on_the_result():
    steps = []
    theta, rep = levenberg_marquardt(rosenbrock, START, 200, 1e-8, ptol=0.0,
                                     on_step=lambda it, th, E: steps.append((it, th.clone(), E)))
    assert [s[0] for s in steps] == list(range(1, rep.iterations + 1))
    es = [s[2] for s in steps]
    assert all(b < a for a, b in zip(es, es[1:]))                 # only accepted (descending) steps
    assert torch.equal(steps[-1][1], theta) and es[-1] == rep.objective_after


def test_both_damping_rules_and_scalings_reach_the_minimum():
    for damping in ("nielsen", "dg"):
        for scaling in ("diag", "max"):
            theta, rep = levenberg_marquardt(rosenbrock, START, 500, 1e-8, ptol=0.0, damping=damping, scaling=scaling)
            assert rep.status == "gradient", (damping, scaling, rep.status)
            assert torch.allclose(theta, torch.ones(2, dtype=torch.float64), atol=1e-6)
            assert rep.rejected >= 0 and rep.iterations < 500


def test_the_running_maximum_scaling_damps_a_shrinking_column_by_its_largest_scale():
    """r = (s(t)·θ₀ − 1, θ₁ − 1) with a column scale s that falls as θ₀ grows: with the running maximum
    of diag(JᵀJ) the first step's scale keeps damping θ₀, so from the same start and λ the second step
    of scaling="max" is shorter in θ₀ than that of the per-iteration diagonal."""
    def fun(t, jac):
        s = 1 / (1 + t[0] ** 2)
        r = torch.stack([s * t[0] - 1, t[1] - 1])
        ds = -2 * t[0] * s * s
        J = torch.stack([torch.stack([s + t[0] * ds, torch.zeros_like(s)]),
                         torch.stack([torch.zeros_like(s), torch.ones_like(s)])]) if jac else None
        return r, J

    steps = {}
    for scaling in ("diag", "max"):
        seen = []
        levenberg_marquardt(fun, torch.tensor([0.0, 0.0], dtype=torch.float64), 2, 1e-12, ptol=0.0, lam0=1.0,
                            scaling=scaling, on_step=lambda it, th, E: seen.append(th.clone()))
        steps[scaling] = seen
    assert torch.allclose(steps["diag"][0], steps["max"][0])              # the first step is the same
    assert abs(float(steps["max"][1][0] - steps["max"][0][0])) < abs(float(steps["diag"][1][0] - steps["diag"][0][0]))


def test_the_report_times_each_iteration_and_finds_when_an_objective_was_reached():
    _, rep = levenberg_marquardt(rosenbrock, START, 200, 1e-8, ptol=0.0)
    es = [e for e, _ in rep.history]
    assert len(rep.elapsed_ms) == len(es) and rep.elapsed_ms == sorted(rep.elapsed_ms)
    assert rep.elapsed_ms[-1] <= rep.solve_ms
    k = next(i for i, e in enumerate(es) if e <= 1.0)             # the first iterate at E ≤ 1
    assert rep.ms_to_reach(1.0) == rep.elapsed_ms[k]
    assert rep.ms_to_reach(es[0]) == rep.elapsed_ms[0]            # the start already has it
    assert rep.ms_to_reach(-1.0) is None                          # E ≥ 0: never
