"""Validation against experiment: the dam-break surge front of Martin & Moyce (1952), square column (n² = 2).

Data (typed in bench/dambreak_bench.py, with their sources): the paper's
Table 2 (n² = 2, a = 2¼ in) as quoted by the Ocellaris CFD code, cross-checked
against PySPH's digitisation of its Figure 3. Setup: a column a × 2a at the
left wall of a 5a × 2.5a tank, 32 cells across the column (160 × 80, 8,169
particles), T = t·sqrt(2g/a) up to 3.4; front = 99.5th percentile of the
particles' x (why: bench/dambreak_bench.py).

Measured (2026-12-15; bench/dambreak_bench.py): our front is ahead of Table
2 by a signed mean of +7.0 % (mean |e| 7.7 %) at 32 cells, +7.2 % at 16,
+6.6 % at 64; seeds and 4–16 particles per cell move it by ≤ 0.15 %, CFL 1 →
0.25 by −0.6 %, PIC instead of FLIP by −1.1 %, the volume correction,
pressure tolerance, extrapolation depth, ghost-fluid θ and the pressure level
set's radius by ≤ 0.3 %; pure FLIP at CFL 0.05 gives +6.3 % (32) and +5.8 % (16),
while PhiFlow's recipe drops from +3.0 to +1.2 % at 16 cells from CFL 1 to 0.125
(session 17): the gap between the two is no time-step effect. The lead is the
answer of the inviscid, free-slip, instantly released model, not a discretisation error; issue 10's
3 % aim is not met (README, "Dam-break validation"). The bounds below hold
that figure: gravity 10 % off either way (±5 % in the signed error) fails
them, as does any change that moves the converged front by ~2 %.

About 6 s on one core.
"""
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from dambreak_bench import (FIG3_T, FIG3_Z, G, TABLE2_T, TABLE2_Z, cross_check, dam_scene,  # noqa: E402
                            delayed_errors, errors, main, nearest_face_p2g, run)

from sim.flip import apply_boundaries, gravity_force  # noqa: E402
from sim.levelset import fill_enclosed_air, particle_levelset  # noqa: E402
from sim.pressure import project  # noqa: E402
from sim.scene import seed_particles  # noqa: E402
from sim.transfer import face_stencils, p2g  # noqa: E402


def released_face_flux(cells: int, a: float = 0.25) -> float:
    """∫ a_x dy over the column's face x = a at release (m²/s²): one projection of the seeded column, at rest,
    through the simulator's own free surface (sim.flip.step's level set, holes filled, ghost fluid)."""
    scene = dam_scene(cells, a)
    model = scene.model()
    s = seed_particles(scene)
    dt = 1e-4
    u, _ = p2g(model.grid, s.x, s.v, face_stencils(model.grid, s.x))
    u = apply_boundaries(model, [ua + da for ua, da in zip(u, gravity_force(s, model, u, dt))])
    phi, w = particle_levelset(model.grid, s.x, kernel="linear", return_weights=True)
    phi = fill_enclosed_air(phi, w, model.solid_cells, model.params.rest_particles_per_cell())
    u, _, _ = project(model.grid, u, phi, model.solid_cells, 1e-6, 500)
    return float(u[0][cells, :2 * cells].double().sum()) * scene.dx / dt


def exact_face_flux(a: float = 0.25, height: float = 0.5, g: float = G, terms: int = 100_000) -> float:
    """The same flux for the potential flow at release (the t → 0 dam break): the pressure solves Laplace's
    equation in the column with p = 0 on the top and the face, ∂p/∂x = 0 at the back wall and ∂p/∂y = −ρg on
    the floor. With k_n = (n + ½)π/H its series gives a_x(a, y) = (2g/H) Σ tanh(k_n a) cos(k_n y)/k_n, so
    ∫₀ᴴ a_x dy = (2g/H) Σ (−1)ⁿ tanh(k_n a)/k_n². (0.9301·g·a for H = 2a.)"""
    k = (np.arange(terms) + 0.5) * np.pi / height
    return float(2 * g / height * np.sum((-1.0) ** np.arange(terms) * np.tanh(k * a) / k ** 2))


@pytest.mark.parametrize("cells", [8, 64])
def test_released_column_accelerates_like_the_exact_potential_flow(cells, one_thread):
    """The free-surface boundary at the instant of release: the face flux within 1 % of the series (measured
    0.03 % at 8 cells, 0.01 % at 64). At 64 cells the seeded column has a floor cell that the tent-kernel level
    set reads as air; before sim.levelset.fill_enclosed_air the flux there was 35 % low."""
    assert exact_face_flux() / (G * 0.25) == pytest.approx(0.9301, abs=1e-4)
    assert released_face_flux(cells) == pytest.approx(exact_face_flux(), rel=0.01)


@pytest.fixture(scope="module")
def fronts(one_thread):
    return {cells: run(cells, t_max=3.4) for cells in (16, 32)}


def test_reference_data_is_consistent():
    """Table 2 and the Fig. 3 digitisation are increasing and agree within 0.10 in z/a (measured 0.091)."""
    for t, z in ((TABLE2_T, TABLE2_Z), (FIG3_T, FIG3_Z)):
        assert len(t) == len(z)
        assert np.all(np.diff(t) > 0) and np.all(np.diff(z) > 0)
        assert z[0] > 1.0                               # z/a = 1 at release, before the first record
    assert cross_check() <= 0.10


def test_front_rules_on_the_initial_column(fronts):
    """At T = 0 both rules put the front at the column's face, z/a = 1, within a cell (1/32)."""
    r = fronts[32]
    assert abs(r["Z_particles"][0] - 1) < 1 / 32
    assert abs(r["Z_levelset"][0] - 1) < 1 / 32


def test_front_against_martin_moyce_at_32_cells(fronts):
    """Signed mean error vs Table 2 in [+5 %, +9 %] (measured +7.0 %), mean |e| ≤ 8.5 % (7.7 %), and the
    Fig. 3 digitisation says the same (mean |e| ≤ 10 %, measured 8.7 % on its 5 points, 4 of them in T < 2.6
    where the lead is largest)."""
    r = fronts[32]
    e = errors(r["T"], r["Z_particles"])
    f = errors(r["T"], r["Z_particles"], FIG3_T, FIG3_Z)
    report = f"Table 2: {e}; Fig. 3: {f}"
    assert len(e["per_point"]) == len(TABLE2_T), report       # the whole of Table 2 was compared
    assert 0.05 <= e["mean"] <= 0.09, report
    assert e["mean_abs"] <= 0.085, report
    assert f["mean_abs"] <= 0.10, report
    # the lead builds up while the experiment's column is released (T < 1.2) and then holds: the later
    # speed is the experiment's within 10 % (measured: dZ/dT 1.32 vs 1.25 between T = 1.19 and 3.33)
    t = np.asarray(r["T"])
    z = np.interp([1.19, 3.33], t, r["Z_particles"])
    speed_sim = (z[1] - z[0]) / (3.33 - 1.19)
    speed_ref = (TABLE2_Z[-1] - TABLE2_Z[2]) / (TABLE2_T[-1] - TABLE2_T[2])
    assert abs(speed_sim / speed_ref - 1) <= 0.10, (speed_sim, speed_ref)


def test_front_is_converged_in_resolution(fronts):
    """16 and 32 cells across the column give the same front: mean |ΔZ|/Z ≤ 1 % (measured 0.4 %), so the
    lead over the experiment is no discretisation error."""
    a, b = fronts[16], fronts[32]
    assert a["T"] == b["T"]
    rel = np.abs(np.asarray(a["Z_particles"]) / np.asarray(b["Z_particles"]) - 1)
    assert float(rel.mean()) <= 0.01, rel


def test_third_party_clock_delay_protocol(fronts):
    """ENTROPY's protocol (their level-set front on the floor row, their clock delay of 0.25 in T; see
    bench/dambreak_bench.py delayed_errors): mean |e| ≤ 3 % (measured 2.2 %). Reported beside the main figure,
    not instead of it: the delay is a third party's reading of the experiment's clock, unverified here."""
    r = fronts[32]
    d = delayed_errors(r["T"], r["Z_levelset"], 0.25)
    assert d["mean_abs"] <= 0.03, d
    assert math.isfinite(d["mean"])


def test_nearest_face_scatter_averages_the_particles_nearest_each_face(capsys):
    """The bench's ``--nearest-scatter`` hypothesis (PhiFlow's transfer): 2D, 2×2 cells of 1 m; two particles
    nearest the x-face (1, 0) average there, a face no particle is nearest holds 0 with weight 0."""
    from sim.grid import Grid

    x = torch.tensor([[0.9, 0.4], [1.2, 0.6], [0.1, 1.7]])
    v = torch.tensor([[1.0, 0.0], [3.0, 0.0], [-2.0, 5.0]])
    (ux, uy), (wx, wy) = nearest_face_p2g(Grid((2, 2), 1.0), x, v)
    assert ux.shape == (3, 2) and uy.shape == (2, 3)
    assert ux[1, 0] == 2.0 and wx[1, 0] == 2 and ux[0, 1] == -2.0 and wx[2, 1] == 0 and ux[2, 1] == 0
    assert uy[0, 2] == 5.0 and wy.sum() == 3
    with pytest.raises(SystemExit) as e:
        main(["--phiflow-cfl", "0"])
    assert e.value.code == 2 and "--phiflow-cfl" in capsys.readouterr().err.strip().splitlines()[-1]
