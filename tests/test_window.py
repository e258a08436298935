"""A sub-step's grid work on the particles' window (sim/window.py): the whole grid's answer, bit for bit."""
import contextlib
import math

import numpy as np
import pytest
import torch

from sim import flip, native, window
from sim.flip import advance_to
from sim.grid import Grid
from sim.scene import load_scene, parse_scene, seed_particles
from sim.window import ALIGN, Window, liquid_window, margin_cells

# a tank five times as long as its liquid, with what every boundary can be: a paddle moving through the
# liquid, a source pouring into it, a static step on the floor, a sink at the left end
MOVING = {"dim": 3, "size": [1.6, 0.4, 0.3], "resolution": 64, "fps": 30, "frames": 4, "particles_per_cell": 8,
          "liquid": [{"box": {"min": [0.45, 0.0, 0.0], "max": [0.75, 0.15, 0.3]}}],
          "solid": [{"box": {"min": [0.55, 0.02, 0.05], "max": [0.58, 0.3, 0.25]},
                     "motion": {"oscillate": {"direction": [1.0, 0.0, 0.0], "amplitude": 0.04, "period": 0.5}}},
                    {"box": {"min": [0.75, 0.0, 0.0], "max": [0.85, 0.04, 0.3]}}],
          "source": [{"box": {"min": [0.65, 0.25, 0.1], "max": [0.7, 0.3, 0.2]}, "velocity": [0.0, -0.6, 0.0]}],
          "sink": [{"box": {"min": [0.0, 0.0, 0.0], "max": [0.1, 0.1, 0.3]}}]}


def test_window_is_the_particles_cells_and_margin_aligned_and_clamped():
    g = Grid((64, 40, 24), 0.1)
    x = torch.tensor([[2.05, 1.55, 0.05], [3.95, 2.01, 1.2]])      # cells (20, 15, 0) to (39, 20, 12)
    w = liquid_window(g, x, 3)
    # 20 − 3 = 17 → 16; 39 + 3 = 42 → 48; 15 − 3 = 12 → 8; 20 + 3 = 23 → 24; z from 0 (clamped), 15 → 16
    assert w == Window(g, (16, 8, 0), (48, 24, 16))
    assert w.shape == (32, 16, 16) and w.local == Grid((32, 16, 16), 0.1)
    assert w.faces(1) == (slice(16, 48), slice(8, 25), slice(0, 16))
    f = torch.arange(64 * 41 * 24).view(64, 41, 24)
    assert torch.equal(w.crop_faces([f, f, f])[1], f[16:48, 8:25, 0:16])
    assert ALIGN == 8
    assert liquid_window(g, x[:0], 3) is None                             # no particles
    assert liquid_window(g, torch.cat([x, torch.tensor([[float("nan"), 1.0, 1.0]])]), 3) is None
    assert liquid_window(g, torch.tensor([[0.0, 0.0, 0.0], [6.3, 3.9, 2.3]]), 3) is None     # the whole grid
    with window.disabled():
        assert liquid_window(g, x, 3) is None
    assert margin_cells(3, 1.0) == 9 and margin_cells(3, 1.5) == 11


def with_and_without_window(model, s0, times):
    """The states at ``times`` (s) advanced from s0 with the liquid's window and on the whole grid."""
    runs = []
    for off in (False, True):
        s, frames = s0, []
        with window.disabled() if off else contextlib.nullcontext():
            for t in times:
                s, _ = advance_to(s, model, t)
                frames.append(s)
        runs.append(frames)
    return runs


@pytest.mark.parametrize("name", ["dam3d", "waterfall", "moving"])
def test_sub_steps_on_the_window_are_the_whole_grid_s(name):
    """Frames with the window and without are the same arrays: no boundary, no source, no sink, no
    moving solid and no solver sees the window's edge."""
    sc = parse_scene(MOVING, "moving") if name == "moving" else load_scene(name, 40)   # not validated at 400 first
    model = sc.model()
    s0 = seed_particles(sc)
    w = liquid_window(model.grid, s0.x, margin_cells(3, sc.params.cfl))
    assert w is not None and (name == "dam3d" or max(w.lo) > 0)       # the window's origin shifted too
    runs = with_and_without_window(model, s0, [i / sc.fps for i in range(1, 4)])
    for a, b in zip(*runs):
        assert torch.equal(a.x, b.x) and torch.equal(a.v, b.v)
        assert (a.id is None and b.id is None) or torch.equal(a.id, b.id)
    if name == "moving":      # every boundary did its part
        assert runs[0][-1].x.shape[0] > s0.x.shape[0] and runs[0][-1].next_id > s0.x.shape[0]


def test_eager_sub_steps_on_the_window_agree_with_the_whole_grid(monkeypatch):
    """Without the compiled kernels (CUDA's path) the window's interpolation rescales its coordinates
    differently: the same to float rounding over a frame."""
    monkeypatch.setattr(native, "usable", lambda *t: False)
    sc = parse_scene(MOVING, "moving")
    model, s0 = sc.model(), seed_particles(sc)
    a, _ = advance_to(s0, model, 1 / sc.fps)
    with window.disabled():
        b, _ = advance_to(s0, model, 1 / sc.fps)
    assert a.x.shape == b.x.shape and torch.equal(a.id, b.id)
    assert float((a.x - b.x).abs().max()) < 1e-6 and float((a.v - b.v).abs().max()) < 1e-4     # m, m/s


def test_the_window_s_crops_are_kept_while_it_stays():
    sc = parse_scene(MOVING, "moving")
    model, s = sc.model(), seed_particles(sc)
    w = liquid_window(model.grid, s.x, 9)
    first = model.crop(w)
    assert all(a is b for a, b in zip(first[1], model.crop(w)[1]))
    other = Window(w.grid, w.lo, tuple(h - ALIGN for h in w.hi))
    assert model.crop(other)[0].shape == other.shape
    assert torch.equal(first[0], model.solid_cells[w.cells]) and first[2] is not None



def test_guided_sub_steps_on_the_window_are_the_whole_grid_s():
    """The ghost forces (§5.2) take the window too: a guided re-simulation toward frames with a lifted
    patch of liquid, on the moving tank with its source, comes out the same arrays with and without it."""
    from liquidctl.guided import resimulate_window

    sc = parse_scene(MOVING, "moving")
    model, s = sc.model(), seed_particles(sc)
    frames = {0: s}
    for j in range(1, 4):
        s, _ = advance_to(s, model, j / sc.fps)
        frames[j] = s
    h = sc.dx
    targets = {}
    for j in range(1, 4):
        x = frames[j].x.clone()
        patch = (x - torch.tensor([0.62, 0.14, 0.15])).norm(dim=1) < 3 * h
        x[patch, 1] += 1.5 * h
        targets[j] = x
    assert int(patch.sum()) > 20
    assert liquid_window(model.grid, frames[0].x, 9) is not None
    runs = []
    for off in (False, True):
        got = {}
        with window.disabled() if off else contextlib.nullcontext():
            resimulate_window(model, lambda j: (frames[j].x, frames[j].v), targets, 0, 3, sc.fps,
                              write=lambda j, st, _stats: got.__setitem__(j, st), read_ids=lambda j: (frames[j].id,
                                                                                               frames[j].next_id))
        runs.append(got)
    for j in range(1, 4):
        a, b = runs[0][j], runs[1][j]
        assert torch.equal(a.x, b.x) and torch.equal(a.v, b.v) and torch.equal(a.id, b.id)
    assert not torch.equal(runs[0][3].x[:frames[3].x.shape[0]], frames[3].x)     # the forces did act


def test_face_means_of_a_box_force_on_a_window_are_the_whole_grid_s():
    """guided.add_face_means: the box's cell force averaged onto faces, on the whole grid and on a
    window cutting the box, against the formula over every face of the zero-padded field."""
    from liquidctl.guided import add_face_means

    shape = (10, 8, 6)
    box = (slice(0, 4), slice(2, 7), slice(3, 6))                  # touches the walls x = 0 and z = 6
    f = torch.randn(4, 5, 3, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    full = torch.zeros(*shape, 3, dtype=torch.float64)
    full[box] = f
    want = []
    for a in range(3):
        n = shape[a]
        wa = torch.zeros([s + (a == b) for b, s in enumerate(shape)], dtype=torch.float64)
        fa = full[..., a]
        wa.narrow(a, 1, n - 1).add_(0.01 * (fa.narrow(a, 0, n - 1) + fa.narrow(a, 1, n - 1)) / 2)
        want.append(wa)
    got = [torch.zeros_like(w) for w in want]
    add_face_means(got, f, box, 0.01, shape)
    assert all(torch.equal(g, w) for g, w in zip(got, want))
    win = Window(Grid(shape, 1.0), (2, 0, 0), (10, 5, 6))         # cuts the box along x and y
    got = [torch.zeros(win.local.face_shape(a), dtype=torch.float64) for a in range(3)]
    add_face_means(got, f, box, 0.01, shape, win.lo)
    assert all(torch.equal(g, w[win.faces(a)]) for a, (g, w) in enumerate(zip(got, want)))
    far = Window(Grid(shape, 1.0), (4, 0, 0), (10, 8, 6))          # beside the box: its last x faces' halves
    got = [torch.zeros(far.local.face_shape(a), dtype=torch.float64) for a in range(3)]
    add_face_means(got, f, box, 0.01, shape, far.lo)
    assert all(torch.equal(g, w[far.faces(a)]) for a, (g, w) in enumerate(zip(got, want)))
    assert got[0][0].abs().sum() > 0 and got[1].abs().sum() == 0 == got[2].abs().sum()


@pytest.mark.parametrize("scale", [2, 3])
def test_guided_high_resolution_runs_on_the_window_are_the_whole_grid_s(tmp_path, scale, monkeypatch):
    """liquidctl highres's guide force takes the window, its bounds multiples of lcm(8, scale) so the
    low-pass filter pools the same blocks of fine faces: the same particles, bit for bit."""
    from liquidctl.highres import highres
    from liquidctl.simulate import simulate

    raw = {"dim": 2, "size": [3.0, 1.0], "resolution": 72, "fps": 30, "frames": 4,
           "liquid": [{"box": {"min": [1.3, 0.0], "max": [1.7, 0.4]}}]}
    simulate(parse_scene(dict(raw, gravity=[2.0, -9.81]), "tilted"), tmp_path / "g")     # a guide to follow
    seen = []

    def spy(*args):
        seen.append(liquid_window(*args))
        return seen[-1]

    monkeypatch.setattr(flip, "liquid_window", spy)
    ends = []
    for off in (False, True):
        with window.disabled() if off else contextlib.nullcontext():
            highres(tmp_path / "g", scale, tmp_path / f"h{off}", strength=30.0)
        with np.load(tmp_path / f"h{off}" / "checkpoint.npz") as z:
            ends.append((z["x"], z["v"]))
        if not off:                    # the guided sub-steps did take windows, aligned to the scale
            used = [w for w in seen if w is not None]
            assert len(used) == len(seen) > 0 and used[0].grid.shape == (72 * scale, 24 * scale)
            assert all(lo % math.lcm(8, scale) == 0 for w in used for lo in w.lo) and max(used[0].lo) > 0
    assert np.array_equal(ends[0][0], ends[1][0]) and np.array_equal(ends[0][1], ends[1][1])


def test_support_weight_on_the_points_box_is_the_whole_grid_s():
    """guided.support_weight (the edit's locality weight, every guided frame) on the points' cells and
    its dilations' reach: the whole grid's field, also for points on a wall and past it."""
    from liquidctl.guided import support_weight

    sc = parse_scene(MOVING, "moving")
    model = sc.model()
    pts = torch.tensor([[0.5, 0.1, 0.15], [0.52, 0.11, 0.16], [0.7, 0.0, 0.29], [0.6, 0.05, 0.31]])
    past = torch.tensor([[0.5, 0.1, 0.35], [0.52, -0.06, 0.37]])         # every point 2 to 3 cells past a wall
    assert liquid_window(model.grid, pts, 5, align=1) is not None
    for p in (pts, past):
        for margin, fade in ((2, 2), (0, 1), (3, 0)):
            got = support_weight(model, p, margin, fade)
            with window.disabled():
                want = support_weight(model, p, margin, fade)
            assert torch.equal(got, want) and float(got.sum()) > 0
    assert float(support_weight(model, pts[:0]).abs().sum()) == 0
