"""Moving solids (sim/motion.py, scene ``motion``): poses, rigid velocities, boundary faces, and the
liquid they move: a rotating paddle carries it round, an oscillating paddle makes waves, no particle
is ever inside a moving solid at its frame pose."""
import math

import pytest
import torch

from sim.flip import advance_to, inner_faces
from sim.motion import Motion
from sim.scene import load_scene, parse_scene, seed_particles
from sim.solids import Shape, Solids


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


def rot3(axis, omega, center=(0.3, 0.2, 0.1)):
    n = math.sqrt(sum(a * a for a in axis))
    return Motion("rotate", {"center": list(center), "axis": [a / n for a in axis], "omega": omega})


def test_pose_maps_body_to_world_and_back_exactly():
    g = torch.Generator().manual_seed(1)
    x3 = torch.rand(50, 3, generator=g, dtype=torch.float64)
    x2 = torch.rand(50, 2, generator=g, dtype=torch.float64)
    cases = [(rot3([1.0, 2.0, -0.5], 1.3), x3),
             (Motion("rotate", {"center": [0.5, 0.4], "omega": -2.0}), x2),
             (Motion("oscillate", {"direction": [0.6, 0.8], "amplitude": 0.1, "period": 0.7}), x2),
             (Motion("translate", {"velocity": [0.1, -0.2, 0.3]}), x3)]
    for m, x in cases:
        for t in (0.0, 0.37, 2.5):
            y = m.to_world(x, t)
            assert torch.allclose(m.to_body(y, t), x, atol=1e-12)
            # rigid: pairwise distances are kept
            assert torch.allclose(torch.cdist(y, y, compute_mode="donot_use_mm_for_euclid_dist"),
                                  torch.cdist(x, x, compute_mode="donot_use_mm_for_euclid_dist"), atol=1e-12)
    # t = 0 is the pose written in the scene
    for m, x in cases:
        assert torch.allclose(m.to_world(x, 0.0), x, atol=1e-15)


def test_offsets_and_rotations_have_their_closed_forms():
    osc = Motion("oscillate", {"direction": [0.0, 1.0], "amplitude": 0.05, "period": 2.0})
    assert osc.offset(0.5, 2) == pytest.approx([0.0, 0.05])         # A·sin(2π·(T/4)/T) = A
    assert osc.offset(1.0, 2) == pytest.approx([0.0, 0.0], abs=1e-15)
    tr = Motion("translate", {"velocity": [0.2, -0.1]})
    assert tr.offset(3.0, 2) == pytest.approx([0.6, -0.3])
    quarter = Motion("rotate", {"center": [0.0, 0.0], "omega": math.pi / 2})
    y = quarter.to_world(torch.tensor([[1.0, 0.0]], dtype=torch.float64), 1.0)
    assert torch.allclose(y, torch.tensor([[0.0, 1.0]], dtype=torch.float64), atol=1e-15)   # counter-clockwise
    cw = Motion("rotate", {"center": [0.0, 0.0], "omega": math.pi / 2, "axis": [0, 0, -1]})
    y = cw.to_world(torch.tensor([[1.0, 0.0]], dtype=torch.float64), 1.0)
    assert torch.allclose(y, torch.tensor([[0.0, -1.0]], dtype=torch.float64), atol=1e-15)
    z = rot3([0.0, 0.0, 1.0], math.pi / 2, center=(0.0, 0.0, 0.0))      # right-handed about +z
    y = z.to_world(torch.tensor([[1.0, 0.0, 0.5]], dtype=torch.float64), 1.0)
    assert torch.allclose(y, torch.tensor([[0.0, 1.0, 0.5]], dtype=torch.float64), atol=1e-15)


@pytest.mark.parametrize("motion", [rot3([1.0, 2.0, -0.5], 1.3),
                                    Motion("rotate", {"center": [0.5, 0.4], "omega": -2.0}),
                                    Motion("oscillate", {"direction": [0.6, 0.8], "amplitude": 0.1, "period": 0.7}),
                                    Motion("translate", {"velocity": [0.1, -0.2, 0.3]})])
def test_velocity_is_the_time_derivative_of_the_pose(motion):
    d = len(motion.params.get("center", motion.params.get("direction", motion.params.get("velocity"))))
    x = torch.rand(20, d, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    t, h = 0.41, 1e-6
    y = motion.to_world(x, t)
    fd = (motion.to_world(x, t + h) - motion.to_world(x, t - h)) / (2 * h)
    assert torch.allclose(motion.velocity(y, t), fd, atol=1e-7)
    assert motion.velocity(y, t).norm(dim=1).max() <= motion.max_speed([1.0] * d) + 1e-12


def test_moved_solid_distance_and_velocity():
    ball = Shape("sphere", {"center": [0.3, 0.5], "radius": 0.1})
    m = Motion("translate", {"velocity": [0.2, 0.0]})
    s = Solids([ball], (1.0, 1.0), motions=[m])
    assert s.moving and s.at(0.0) is s
    later = s.at(1.5)
    x = torch.rand(100, 2, generator=torch.Generator().manual_seed(3))
    moved = Shape("sphere", {"center": [0.6, 0.5], "radius": 0.1})
    assert torch.allclose(later.obstacles_sdf(x), moved.sdf(x), atol=1e-6)
    assert torch.allclose(later.velocity(x), torch.tensor([0.2, 0.0]).expand(100, 2))
    static = Solids([ball], (1.0, 1.0))
    assert not static.moving and static.at(3.0) is static and static.max_speed() == 0.0
    assert (static.velocity(x) == 0).all()


HEAD = {"dim": 2, "size": [1.0, 1.0], "resolution": 16, "fps": 30, "frames": 4}


def scene(solid, liquid=((0.0, 0.0), (1.0, 0.45)), **kw):
    raw = dict(HEAD, liquid=[{"box": {"min": list(liquid[0]), "max": list(liquid[1])}}], solid=[solid], **kw)
    return parse_scene(raw, "test")


def test_static_model_is_its_own_pose_and_moving_faces_carry_the_solid_velocity():
    static = scene({"box": {"min": [0.4, 0.5], "max": [0.6, 0.7]}}).model()
    assert not static.time_dependent and static.at(0.7) is static and static.face_velocity is None
    model = scene({"box": {"min": [0.4, 0.5], "max": [0.6, 0.7]},
                   "motion": {"translate": {"velocity": [0.5, -0.25]}}}).model()
    assert model.time_dependent
    posed = model.at(0.2)                          # the box has moved 0.1 m right, 0.05 m down
    h = model.grid.dx
    assert not posed.solid_cells[int(0.45 / h), int(0.6 / h)] and posed.solid_cells[int(0.65 / h), int(0.6 / h)]
    for a, (fv, closed) in enumerate(zip(posed.face_velocity, posed.closed_faces)):
        inner = inner_faces(closed, a)
        assert torch.allclose(fv[inner], torch.full_like(fv[inner], [0.5, -0.25][a]))   # u·n = u_s·n
        assert (fv[~inner] == 0).all()                                                    # walls, open faces
    assert posed.boundary_speed == pytest.approx(0.5)


def test_closed_faces_carry_the_velocity_of_the_nearest_solid_exactly():
    """The washer's static tub and turning drum: each closed face inside the domain has the velocity of
    the solid it lies deepest in at its centre, bit for bit as the solids give it (the model evaluates
    them on those faces only), and every other face none."""
    model = load_scene("washer", resolution=30).model().at(0.37)
    moving = 0
    for a, (fv, closed) in enumerate(zip(model.face_velocity, model.closed_faces)):
        inner = inner_faces(closed, a)
        centres = model.grid.face_centers(a, dtype=model.dtype)[inner]
        assert torch.equal(fv[inner], model.solids.velocity(centres)[:, a])
        assert (fv[~inner] == 0).all()
        moving += int((fv[inner] != 0).sum())
    assert moving > 0


def angular_momentum(x, v, c):
    rel = x - torch.tensor(c)
    return float((rel[:, 0] * v[:, 1] - rel[:, 1] * v[:, 0]).sum())


@pytest.mark.parametrize("omega", [4.0, -4.0])
def test_rotating_paddle_carries_the_liquid_round_and_never_holds_a_particle(omega):
    sc = scene({"box": {"min": [0.2, 0.42], "max": [0.8, 0.58]},
                "motion": {"rotate": {"center": [0.5, 0.5], "omega": omega}}}, liquid=((0.0, 0.0), (1.0, 0.5)))
    model, s = sc.model(), seed_particles(sc)
    n = s.x.shape[0]
    momenta = []
    for i in range(1, 9):
        s, _ = advance_to(s, model, i / sc.fps)
        assert float(model.at(s.t).solids.obstacles_sdf(s.x).min()) > 0            # out of it at the frame pose
        momenta.append(angular_momentum(s.x, s.v, [0.5, 0.5]))
    assert s.x.shape[0] == n
    assert all(math.copysign(1, L) == math.copysign(1, omega) for L in momenta), momenta
    assert abs(momenta[-1]) > 0.01 * n * abs(omega) * 0.2 ** 2                       # not a rounding residue


def surface_variance(x, lo, hi, h, ncols):
    """Variance (m²) of the liquid's top height over the columns between lo and hi (m)."""
    cols = (x[:, 0] / h).long().clamp(0, ncols - 1)
    top = torch.zeros(ncols).scatter_reduce(0, cols, x[:, 1], "amax", include_self=False)
    return float(top[int(lo / h):int(hi / h)].var())


def test_oscillating_paddle_raises_waves():
    raw = {"dim": 2, "size": [2.0, 0.5], "resolution": 64, "fps": 30, "frames": 4,
           "liquid": [{"box": {"min": [0.0, 0.0], "max": [2.0, 0.2]}}]}
    paddle = {"box": {"min": [0.1, 0.05], "max": [0.16, 0.45]}}
    out = {}
    for label, solid in (("still", paddle),
                         ("moving", dict(paddle, motion={"oscillate": {"direction": [1.0, 0.0], "amplitude": 0.05,
                                                                      "period": 0.6}}))):
        sc = parse_scene(dict(raw, solid=[solid]), "test")
        model, s = sc.model(), seed_particles(sc)
        var = [surface_variance(s.x, 0.25, 1.0, sc.dx, sc.shape[0])]
        for i in range(1, 19):
            s, _ = advance_to(s, model, i / sc.fps)
            assert float(model.at(s.t).solids.obstacles_sdf(s.x).min()) > 0
            var.append(surface_variance(s.x, 0.25, 1.0, sc.dx, sc.shape[0]))
        out[label] = var
    assert max(out["moving"]) > 4 * out["moving"][0]                # the surface height spreads as waves run
    assert max(out["moving"]) > 4 * max(out["still"])               # and not by itself


def test_3d_rotating_paddle_about_z_carries_the_liquid():
    raw = {"dim": 3, "size": [1.0, 1.0, 0.5], "resolution": 12, "fps": 30, "frames": 4,
           "liquid": [{"box": {"min": [0.0, 0.0, 0.0], "max": [1.0, 0.5, 0.5]}}],
           "solid": [{"box": {"min": [0.2, 0.42, 0.0], "max": [0.8, 0.58, 0.5]},
                      "motion": {"rotate": {"center": [0.5, 0.5, 0.25], "axis": [0.0, 0.0, 1.0], "omega": 4.0}}}]}
    sc = parse_scene(raw, "test")
    model, s = sc.model(), seed_particles(sc)
    for i in range(1, 5):
        s, _ = advance_to(s, model, i / sc.fps)
        assert float(model.at(s.t).solids.obstacles_sdf(s.x).min()) > 0
    assert angular_momentum(s.x[:, :2], s.v[:, :2], [0.5, 0.5]) > 0


@pytest.mark.parametrize("name", ["washer", "lighthouse", "waterfall", "tank3d"])
def test_push_out_of_the_near_particles_only_is_bit_for_bit_the_full_test(name):
    """Model.near_solids keeps every particle that may be within the margin (the cells' field and its
    Lipschitz bound): particles thrown anywhere in the domain, the solids at several poses, are pushed
    out exactly as when every particle's distance is evaluated (the washer's solids, 1-Lipschitz outside,
    leave most of them unevaluated)."""
    model = load_scene(name, 80).model()
    g = torch.Generator().manual_seed(2)
    lo, hi = model.margin, torch.tensor(model.grid.size, dtype=torch.float32) - model.margin
    x = lo + torch.rand(60_000, 3, generator=g) * (hi - lo)
    v = torch.randn(60_000, 3, generator=g)
    for t in (0.0, 0.37, 1.1):
        m = model.at(t)
        near = m.near_solids(x, m.margin)
        assert bool(near[m.solids.sdf(x) < m.margin].all())
        if name == "washer":                     # 1-Lipschitz outside: a shell about a cell thick is kept
            assert float(near.float().mean()) < 0.5
        x_safe = x.clone()
        a = m.solids.push_out(x, v, x_safe, m.margin, 0.5 * m.grid.dx)
        b = m.solids.push_out(x, v, x_safe, m.margin, 0.5 * m.grid.dx, candidates=near)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_cell_fields_kept_across_poses_are_those_evaluated_afresh():
    """The washer's static tub among its turning drum: the cells' field and the closed faces' velocity at
    each pose (the tub's part kept from the first pose) are bit for bit the CSG evaluated on the cell and
    face centres at that pose, with and without the walls; only two grids' fields are kept."""
    sc = load_scene("washer", resolution=30)
    model = sc.model()
    solids, g = model.solids, model.grid
    centres = g.cell_centers(dtype=torch.float32).reshape(-1, 3)
    for t in (0.0, 0.37, 0.81):
        posed = solids.at(t)
        assert torch.equal(posed.cells_sdf(g, None, torch.float32), posed.obstacles_sdf(centres))
        assert torch.equal(posed.cells_sdf(g, None, torch.float32, walls=True), posed.sdf(centres))
        for a, closed in enumerate(model.at(t).closed_faces):
            inner = inner_faces(closed, a)
            at_faces = g.face_centers(a, dtype=torch.float32)[inner]
            assert torch.equal(posed.face_velocity(g, a, inner, None, torch.float32),
                               posed.velocity(at_faces)[:, a])
    assert any(k in solids._cells[(g.shape, g.dx, torch.float32, torch.device("cpu"))] for k in (0, 1))
    # a pose evaluates its moving obstacle on the cells once, with and without the walls
    posed, calls = solids.at(0.9), []
    shape_sdf = posed._shape_sdf
    posed._shape_sdf = lambda i, x: calls.append(i) or shape_sdf(i, x)
    posed.cells_sdf(g, None, torch.float32)
    posed.cells_sdf(g, None, torch.float32, walls=True)
    assert sorted(calls) == [i for i, m in enumerate(solids.motions) if m is not None]
    bare = Solids([], (1.0, 1.0))                                          # no obstacles: the walls alone
    g2 = load_scene("tank2d").model().grid
    c2 = g2.cell_centers(dtype=torch.float32).reshape(-1, 2)
    assert torch.equal(bare.cells_sdf(g2, None, torch.float32, walls=True), bare.sdf(c2))
    for res in (36, 40, 30):
        grid = load_scene("washer", resolution=res).model().grid
        solids.at(0.5).cells_sdf(grid, None, torch.float32)
    assert len(solids._cells) == Solids.CELL_GRIDS


def test_a_static_scene_with_a_source_shares_its_boundary_until_the_source_stops():
    """Static solids and a source: poses at which the same sources run share one set of solid cells
    (not rebuilt on the whole grid each sub-step); once the source stops its cells open."""
    sc = scene({"box": {"min": [0.4, 0.5], "max": [0.6, 0.7]}},
               source=[{"box": {"min": [0.1, 0.75], "max": [0.3, 0.875]}, "velocity": [0.0, -0.5], "end": 0.3}])
    model = sc.model()
    early, late = model.at(0.1), model.at(0.35)
    assert early.solid_cells is model.solid_cells and early.face_velocity is model.face_velocity
    h = model.grid.dx
    src = (int(0.2 / h), int(0.8 / h))
    assert early.solid_cells[src] and not late.solid_cells[src] and late.solid_cells[int(0.5 / h), int(0.6 / h)]
    assert torch.equal(model.sources[0].cells(model.grid), early.solid_cells & ~late.solid_cells)


def test_the_lighthouse_wave_maker_leaves_no_water_behind_it():
    """The lighthouse's piston reaches back past the wall at every pose of its stroke: no cell between the
    wall and its face is ever open, so no water is trapped there and squeezed out (a paddle with water
    behind it shot jets up the wall at 10–38 m/s at the paper's grid, session 24)."""
    sc = load_scene("lighthouse", 64)
    model = sc.model()
    x = model.grid.cell_centers()
    behind = (x[..., 0] < 0.05 - 1e-6) & (x[..., 1] < 0.45)      # short of the face at its farthest back
    for t in [k * 1.5 / 8 for k in range(8)]:                    # a period of the stroke
        assert bool(model.at(t).solid_cells[behind].all()), t
    s = seed_particles(sc)
    assert float(s.x[:, 0].min()) > 0.05
