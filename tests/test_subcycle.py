"""Sub-steps set by all but the fastest few particles (``cfl_exempt``, sim/flip.py): which speed sets the
sub-step, the exempt particles' sub-cycled advection against the exact answer, a splashing jet, and how far
the velocity is extrapolated for a large cfl."""
import math
from dataclasses import replace

import pytest
import torch

from sim.flip import MAX_SUBCYCLES, Params, _speed, advance_to, advect
from sim.scene import parse_scene, seed_particles


def test_the_k_fastest_particles_do_not_set_the_speed_down_to_a_third_of_the_fastest():
    sc = parse_scene({"dim": 2, "size": [1.0, 1.0], "resolution": 16, "fps": 30, "frames": 2,
                      "liquid": [{"box": {"min": [0.0, 0.0], "max": [1.0, 0.5]}}]}, "t")
    model, s = sc.model(), seed_particles(sc)
    v = torch.zeros_like(s.v)
    v[:5, 0] = torch.tensor([9.0, -8.0, 7.0, 2.0, 1.5])       # speed is the largest |component|
    v[5, 1] = 2.5
    s.v = v
    assert _speed(model, s) == 9.0                              # cfl_exempt 0: the fastest
    model.params.cfl_exempt = 2
    assert _speed(model, s) == 7.0                              # the third fastest
    model.params.cfl_exempt = 3
    assert _speed(model, s) == 3.0                              # 2.5, but not under 9 / MAX_SUBCYCLES
    assert MAX_SUBCYCLES == 3
    s.v[7, 0] = math.nan
    assert not math.isfinite(_speed(model, s))                  # the caller's instability check still sees it


def test_exempt_particles_advect_in_cycles_of_the_midpoint_rule_exactly():
    """Solid-body rotation u = ω(−(y − c), x − c) is linear, so the MAC field's interpolation is exact: a
    particle whose speed would carry it over 2 cells in dt moves as n = 3 midpoint steps of dt/3,
    (I + hA + h²A²/2)³ about the centre; a slow one as one step of dt (float64, to rounding)."""
    from sim.grid import Grid
    from sim.flip import Model
    from sim.solids import Solids

    n, dx, omega = 32, 1.0 / 32, 4.0
    grid = Grid((n, n), dx)
    model = Model(grid, Solids([], grid.size), Params(gravity=(0.0, 0.0), cfl_exempt=1), torch.device("cpu"),
                  torch.float64)
    u = []
    for a in range(2):
        fc = grid.face_centers(a, "cpu", torch.float64)
        u.append(omega * (-(fc[..., 1] - 0.5) if a == 0 else fc[..., 0] - 0.5))
    x = torch.tensor([[0.5, 0.52], [0.5, 0.75]], dtype=torch.float64)    # 0.02 m and 0.25 m from the centre
    dt = 2.2 * dx / (omega * 0.25)                                         # the far one: 2.2 cells
    A = torch.tensor([[0.0, -omega], [omega, 0.0]], dtype=torch.float64)
    I = torch.eye(2, dtype=torch.float64)

    def midpoint(h):
        return I + h * A + 0.5 * h * h * A @ A

    x_new, _ = advect(model, u, x, torch.zeros_like(x), dt)
    want_far = torch.linalg.matrix_power(midpoint(dt / 3), 3) @ (x[1] - 0.5) + 0.5
    want_near = midpoint(dt) @ (x[0] - 0.5) + 0.5
    assert torch.allclose(x_new[1], want_far, atol=1e-12) and torch.allclose(x_new[0], want_near, atol=1e-12)
    # the sub-cycles are closer to the circle than one step of dt would be
    r = lambda p: float((p - 0.5).norm())
    one_step = midpoint(dt) @ (x[1] - 0.5) + 0.5
    assert abs(r(x_new[1]) - 0.25) < abs(r(one_step) - 0.25) / 4


def jet(**extra):
    raw = {"dim": 2, "size": [1.0, 1.0], "resolution": 48, "fps": 30, "frames": 20, "gravity": [0.0, -9.81],
           "solid": [{"box": {"min": [0.7, 0.0], "max": [0.75, 0.3]}}],
           "source": [{"box": {"min": [0.45, 0.8], "max": [0.55, 0.85]}, "velocity": [0.0, -4.0]}]}
    raw.update(extra)
    return parse_scene(raw, "jet")


def test_a_jet_splashing_on_the_floor_takes_fewer_sub_steps_and_stays_out_of_solids():
    """A jet falls 0.8 m onto the floor, its splash thrown against a wall: with the 16 fastest particles
    exempt it takes fewer sub-steps, no particle enters the solid or leaves the domain, and the same liquid
    flows in (particle counts within 2 %)."""
    runs = {}
    for k in (0, 16):
        sc = jet(cfl_exempt=k)
        model, s = sc.model(), seed_particles(sc)
        steps = 0
        for i in range(1, 19):
            s, infos = advance_to(s, model, i / sc.fps)
            steps += len(infos)
            assert float(model.solids.sdf(s.x).min()) > 0, (k, i)
        runs[k] = (steps, s.x.shape[0])
    assert runs[16][0] < 0.9 * runs[0][0], runs
    assert runs[16][1] == pytest.approx(runs[0][1], rel=0.02), runs


def test_sub_cycled_steps_on_the_window_are_the_whole_grid_s(monkeypatch):
    """The sub-cycles stay inside the window's wider margin: the frames of the splashing jet with the window
    (a third of the grid) and without are the same arrays (frames 6–8, as the jet lands, where some
    particles are sub-cycled)."""
    import sim.flip as flip
    from sim import window
    from test_window import with_and_without_window

    cycled = []
    original = flip._subcycle

    def counting(model, u, x, u_at_x, x_new, dt, origin):
        cycled.append(int((u_at_x.abs().amax(1) * dt > model.params.cfl * model.grid.dx).sum()))
        original(model, u, x, u_at_x, x_new, dt, origin)

    monkeypatch.setattr(flip, "_subcycle", counting)
    sc = jet(cfl_exempt=16, size=[2.0, 1.0], resolution=96)          # room beside it for a window
    model, s0 = sc.model(), seed_particles(sc)
    s0, _ = advance_to(s0, model, 5 / sc.fps)
    p = model.params
    assert window.liquid_window(model.grid, s0.x, window.margin_cells(p.layers(), flip._reach(p))) is not None
    runs = with_and_without_window(model, s0, [i / sc.fps for i in range(6, 9)])
    assert sum(cycled) > 0
    for a, b in zip(*runs):
        assert torch.equal(a.x, b.x) and torch.equal(a.v, b.v) and torch.equal(a.id, b.id)


def test_a_sub_cycled_particle_reads_the_extrapolated_field_and_lags_where_it_ends():
    """A uniform flow c in a block of fluid cells, extrapolated as a sub-step does: a particle leaving the
    block straight out along x at 2.9 cells in dt (three cycles) ends exactly dt·c on; one leaving its
    corner diagonally at (2.9, 2.9) cells reads the slower field past the three layers' reach in its
    last cycles and lags behind the flow, never past it."""
    import sim.flip as flip
    from sim.extrapolate import extrapolate_faces
    from sim.grid import Grid
    from sim.flip import Model
    from sim.solids import Solids

    n, dx, c = 32, 1.0 / 32, 2.0
    grid = Grid((n, n), dx)
    model = Model(grid, Solids([], grid.size), Params(gravity=(0.0, 0.0), cfl_exempt=1), torch.device("cpu"),
                  torch.float64)
    fluid = torch.zeros(n, n, dtype=torch.bool)
    fluid[8:16, 8:16] = True
    touching = flip._faces_touching(fluid)
    dt = 2.9 * dx / c
    for direction, start in (((1.0, 0.0), (15.9, 12.0)), ((1.0, 1.0), (15.9, 15.9))):
        u = [torch.where(t, torch.full(t.shape, c * direction[a], dtype=torch.float64), torch.zeros(t.shape, dtype=torch.float64))
             for a, t in enumerate(touching)]
        u = extrapolate_faces(u, touching, model.params.layers())
        x = torch.tensor([start], dtype=torch.float64) * dx
        moved = (advect(model, u, x, torch.zeros_like(x), dt)[0] - x) / dx                # cells
        want = torch.tensor([direction], dtype=torch.float64) * 2.9
        if direction[1] == 0.0:
            assert torch.allclose(moved, want, atol=1e-9), moved
        else:
            assert torch.allclose(moved[0, 0], moved[0, 1]) and 1.0 < float(moved[0, 0]) < 2.9, moved


def test_sub_cycles_end_out_of_the_solids_each_so_a_fast_particle_does_not_tunnel_through_a_plate():
    """A uniform flow c along x carries a particle 2.9 cells in dt towards a plate two cells thick. In one
    step it would end 0.6 cells short of the plate's far face and the push-out would take it there, through
    the plate; in three cycles, each pushed out, it stays on the near side."""
    from sim.grid import Grid
    from sim.flip import Model
    from sim.solids import Shape, Solids

    n, dx, c = 32, 1.0 / 32, 2.0
    grid = Grid((n, n), dx)
    plate = Shape("box", {"min": [0.55, 0.0], "max": [0.55 + 2 * dx, 1.0]})
    x = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
    dt = 2.9 * dx / c
    u = [torch.full(grid.face_shape(0), c, dtype=torch.float64), torch.zeros(grid.face_shape(1), dtype=torch.float64)]
    ends = {}
    for k in (0, 1):
        model = Model(grid, Solids([plate], grid.size), Params(gravity=(0.0, 0.0), cfl_exempt=k), torch.device("cpu"),
                      torch.float64)
        ends[k] = float(advect(model, u, x, torch.zeros_like(x), dt)[0][0, 0])
    assert ends[0] > 0.55 + 2 * dx and ends[1] < 0.55, ends


def thrown_block(cfl: float, layers: int | None = None) -> float:
    """A block of liquid thrown diagonally at 3 m/s per axis in zero gravity for 0.1 s at ``cfl``: the
    slowest particle's mean move per axis over the 0.3 m it should go."""
    raw = dict(dim=2, size=[1.5, 1.5], resolution=96, fps=30, frames=3, gravity=[0.0, 0.0], particles_per_cell=4,
               cfl=cfl, liquid=[dict(box=dict(min=[0.2, 0.2], max=[0.4, 0.4]))])
    scene = parse_scene(raw, "thrown.toml")
    model = scene.model()
    model = replace(model, params=replace(model.params, extrapolate_layers=layers))
    s = seed_particles(scene)
    s = replace(s, v=torch.full_like(s.v, 3.0))
    end, _ = advance_to(s, model, 0.1)
    return float((end.x - s.x).mean(1).min()) / 0.3


def test_the_velocity_reaches_as_far_as_a_large_cfl_s_midpoints_read():
    # at cfl 1 the extrapolation keeps its 3 layers; at cfl 8 a particle's midpoint reads 4 cells ahead on
    # each axis, past 3 layers, where the field is 0: the block's leading particles lagged by half
    assert Params().layers() == Params(cfl=0.5).layers() == 3 and Params(cfl=8.0).layers() == 10
    assert Params(cfl=8.0, extrapolate_layers=5).layers() == 5
    assert thrown_block(8.0) > 0.99
    assert thrown_block(8.0, layers=3) < 0.6
