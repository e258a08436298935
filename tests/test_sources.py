"""Liquid sources and sinks (sim/sources.py, scene ``[[source]]`` / ``[[sink]]``) and particle ids:
inflow rate, outflow, start/end, determinism, ids unique and never reused on disk, resume."""
import numpy as np
import pytest
import torch

from liquidctl.simulate import simulate
from sim.flip import advance_to
from sim.scene import parse_scene, seed_particles
from sim.sequence import Sequence, SequenceError


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


def scene2d(**kw):
    raw = {"dim": 2, "size": [1.0, 1.0], "resolution": 32, "fps": 30, "frames": 4,
           "liquid": [{"box": {"min": [0.0, 0.0], "max": [1.0, 0.1]}}]}
    raw.update(kw)
    return parse_scene(raw, "test")


def slope(t, y):
    return float(np.polyfit(np.asarray(t), np.asarray(y, dtype=np.float64), 1)[0])


@pytest.mark.parametrize("gravity", [[0.0, 0.0], [0.0, -9.81]])
def test_inflow_rate_is_speed_times_area(gravity):
    """A source 4 cells high pouring sideways at 1 m/s: the liquid volume (particles / ppc · dx²)
    grows at |v|·area = 0.125 m²/s, within 10 % (the first frames fill the source itself)."""
    sc = scene2d(gravity=gravity, source=[{"box": {"min": [0.0, 0.5], "max": [0.0625, 0.625]}, "velocity": [1.0, 0.0]}])
    model, s = sc.model(), seed_particles(sc)
    cell = sc.dx ** 2 / sc.particles_per_cell
    t, vol = [], []
    for i in range(1, 16):
        s, _ = advance_to(s, model, i / sc.fps)
        t.append(s.t)
        vol.append(s.x.shape[0] * cell)
    assert slope(t, vol) == pytest.approx(1.0 * 0.125, rel=0.10)


def test_inflow_rate_3d_and_velocity_of_the_jet():
    raw = {"dim": 3, "size": [1.0, 1.0, 1.0], "resolution": 12, "fps": 30, "frames": 4, "gravity": [0.0, 0.0, 0.0],
           "liquid": [{"box": {"min": [0.0, 0.0, 0.0], "max": [1.0, 0.1, 1.0]}}],
           "source": [{"box": {"min": [0.0, 0.5, 0.25], "max": [1 / 6, 0.75, 0.75]}, "velocity": [1.5, 0.0, 0.0]}]}
    sc = parse_scene(raw, "test")
    model, s = sc.model(), seed_particles(sc)
    t, vol = [], []
    for i in range(1, 10):
        s, _ = advance_to(s, model, i / sc.fps)
        t.append(s.t)
        vol.append(s.x.shape[0] * sc.dx ** 3 / sc.particles_per_cell)
    assert slope(t, vol) == pytest.approx(1.5 * 0.25 * 0.5, rel=0.10)
    jet = (s.x[:, 1] > 0.5) & (s.x[:, 1] < 0.75) & (s.x[:, 0] > 0.2) & (s.x[:, 0] < 0.3)
    assert jet.any() and torch.allclose(s.v[jet].mean(0), torch.tensor([1.5, 0.0, 0.0]), atol=0.05)


def test_carry_moves_the_source_particles_at_its_velocity_and_leaves_the_others_and_solid_bound_ones():
    """sim.sources.carry: a particle inside an active source at the sub-step's start ends at x_old + v·dt with
    the source's velocity, exactly; one outside, or one the move would put into a solid, keeps its advected
    position and velocity; the caller's tensors are the ones returned."""
    from sim.sources import carry

    sc = scene2d(source=[{"box": {"min": [0.1, 0.5], "max": [0.3, 0.7]}, "velocity": [0.5, -1.0]}],
                 solid=[{"box": {"min": [0.31, 0.0], "max": [0.5, 1.0]}}])
    model = sc.model()
    x_old = torch.tensor([[0.2, 0.6], [0.299, 0.6], [0.6, 0.6], [0.05, 0.6]])
    x_adv, v_adv = x_old + 0.01, torch.full((4, 2), 7.0)
    want_x, want_v = x_adv.clone(), v_adv.clone()
    dt = 0.02
    x, v = carry(model.at(0.0), x_old, x_adv, v_adv, dt)
    want_x[0] = x_old[0] + dt * torch.tensor([0.5, -1.0])       # inside, moved at the source's velocity
    want_v[0] = torch.tensor([0.5, -1.0])
    # the second is inside too, but x + v·dt = 0.309 lands within the margin of the solid at x ≥ 0.31:
    # advected as it was
    assert x is x_adv and v is v_adv and torch.equal(x, want_x) and torch.equal(v, want_v)


def test_source_runs_only_between_start_and_end_and_is_full_at_frame_0():
    box = {"min": [0.4, 0.5], "max": [0.6, 0.6]}
    sc = scene2d(gravity=[0.0, 0.0], source=[{"box": box, "velocity": [0.0, -0.5], "start": 0.1, "end": 0.2}])
    model, s = sc.model(), seed_particles(sc)
    n0 = s.x.shape[0]
    counts = []
    for i in range(1, 10):
        s, _ = advance_to(s, model, i / sc.fps)
        counts.append(s.x.shape[0])
    assert counts[1] == n0                             # t = 2/30 < start: nothing yet
    assert counts[5] > n0 and counts[-1] == counts[6]  # poured in [0.1, 0.2), then stops
    cells = {"min": [14 / 32, 0.5], "max": [20 / 32, 0.625]}            # 6 x 4 cells
    now = scene2d(gravity=[0.0, 0.0], source=[{"box": cells, "velocity": [0.0, -0.5]}])
    s0 = seed_particles(now)
    inside = now.sources[0].sdf(s0.x) < 0
    # filled like the seeding, particles_per_cell in every cell, but for the row of sub-cells
    # about to leave through its lower face (6 cells x 2 sub-cells)
    assert 24 * 4 - 12 <= int(inside.sum()) <= 24 * 4
    assert (s0.v[inside] == torch.tensor([0.0, -0.5])).all()


def test_emission_is_deterministic_from_the_scene_seed():
    src = [{"sphere": {"center": [0.5, 0.6], "radius": 0.08}, "velocity": [0.3, -1.0]}]
    runs = []
    for seed in (0, 0, 5):
        sc = scene2d(source=src, seed=seed)
        model, s = sc.model(), seed_particles(sc)
        for i in range(1, 4):
            s, _ = advance_to(s, model, i / sc.fps)
        runs.append(s)
    assert torch.equal(runs[0].x, runs[1].x) and torch.equal(runs[0].id, runs[1].id)
    assert runs[0].x.shape != runs[2].x.shape or not torch.equal(runs[0].x, runs[2].x)


def test_sink_removes_what_enters_it_and_only_that():
    sink = {"box": {"min": [0.75, 0.0], "max": [1.0, 0.1]}}
    sc = scene2d(liquid=[{"box": {"min": [0.0, 0.0], "max": [0.5, 0.5]}}], sink=[sink])
    model, s = sc.model(), seed_particles(sc)
    assert s.id is not None and torch.equal(s.id, torch.arange(s.x.shape[0]))
    counts, prev = [s.x.shape[0]], s
    for i in range(1, 16):
        s, _ = advance_to(s, model, i / sc.fps)
        assert not bool((sc.sinks[0].sdf(s.x) < 0).any())
        assert bool(torch.isin(s.id, prev.id).all())                     # no new particles, survivors kept
        gone = ~torch.isin(prev.id, s.id)
        # what left was near the sink at the previous frame (it flowed in; nothing vanished elsewhere)
        assert bool((prev.x[gone][:, 0] > 0.5).all())
        counts.append(s.x.shape[0])
        prev = s
    assert counts == sorted(counts, reverse=True) and counts[-1] < counts[0] * 0.97


def test_ids_on_disk_unique_never_reused_and_resume_is_identical(tmp_path):
    raw = {"dim": 2, "size": [1.0, 1.0], "resolution": 16, "fps": 30, "frames": 8,
           "liquid": [{"box": {"min": [0.0, 0.0], "max": [1.0, 0.15]}}],
           "source": [{"box": {"min": [0.0, 0.6], "max": [0.125, 0.75]}, "velocity": [1.0, 0.0]}],
           "sink": [{"box": {"min": [0.8, 0.0], "max": [1.0, 0.1]}}]}
    sc = parse_scene(raw, "test")
    seq = simulate(sc, tmp_path / "full")
    seen, removed, last_next = set(), set(), 0
    prev = None
    for k in range(sc.frames):
        f = seq.read_frame(k)
        ids = f["id"]
        assert ids.dtype == np.int64 and len(np.unique(ids)) == len(ids) == len(f["x"])
        assert not (set(ids.tolist()) & removed)                         # never reused
        assert int(f["next_id"]) >= last_next and (len(ids) == 0 or int(f["next_id"]) > ids.max())
        if prev is not None:
            born = np.setdiff1d(ids, prev["id"])
            assert (born >= int(prev["next_id"])).all()                  # new ids are new numbers
            removed |= set(np.setdiff1d(prev["id"], ids).tolist())
            # matched by id, a particle moves at most its speed times the frame time (plus a cell)
            common, ia, ib = np.intersect1d(prev["id"], ids, return_indices=True)
            step = np.linalg.norm(f["x"][ib] - prev["x"][ia], axis=1)
            speed = np.maximum(np.linalg.norm(f["v"][ib], axis=1), np.linalg.norm(prev["v"][ia], axis=1))
            assert (step <= 2 * speed / sc.fps + sc.dx).all()
        seen |= set(ids.tolist())
        last_next, prev = int(f["next_id"]), f
    assert removed and len(seen) > len(seq.read_frame(0)["id"])         # both emitted and drained

    class Stop(Exception):
        pass

    def stop_at_4(i, stats):
        if i == 4:
            raise Stop

    with pytest.raises(Stop):
        simulate(sc, tmp_path / "part", progress=stop_at_4)
    simulate(sc, tmp_path / "part", resume=True)
    for k in range(sc.frames):
        assert (tmp_path / "full" / "frames" / f"{k:06d}.npz").read_bytes() == \
               (tmp_path / "part" / "frames" / f"{k:06d}.npz").read_bytes()


@pytest.mark.parametrize("case", ["int32", "duplicate", "length", "next_id"])
def test_frames_with_bad_ids_are_refused(tmp_path, case):
    raw = {"dim": 2, "size": [1.0, 1.0], "resolution": 8, "fps": 30, "frames": 2,
           "liquid": [{"box": {"min": [0.0, 0.0], "max": [1.0, 0.3]}}],
           "sink": [{"box": {"min": [0.9, 0.0], "max": [1.0, 0.1]}}]}
    simulate(parse_scene(raw, "test"), tmp_path / "s")
    path = tmp_path / "s" / "frames" / "000001.npz"
    f = dict(np.load(path))
    if case == "int32":
        f["id"] = f["id"].astype(np.int32)
    elif case == "duplicate":
        f["id"][1] = f["id"][0]
    elif case == "length":
        f["id"] = f["id"][:-1]
    else:
        f["next_id"] = np.int64(f["id"].max())
    np.savez(path, **f)
    with pytest.raises(SequenceError, match="next_id" if case == "next_id" else "id"):
        Sequence.open(tmp_path / "s").read_frame(1)


def test_a_scene_may_start_empty_and_fill_from_a_source():
    raw = {"dim": 2, "size": [1.0, 1.0], "resolution": 16, "fps": 30, "frames": 4,
           "source": [{"box": {"min": [0.4, 0.75], "max": [0.6, 0.875]}, "velocity": [0.0, -1.0]}]}
    sc = parse_scene(raw, "test")
    model, s = sc.model(), seed_particles(sc)
    assert s.x.shape[0] > 0 and torch.equal(s.id, torch.arange(s.x.shape[0]))
    for i in range(1, 6):
        s, _ = advance_to(s, model, i / sc.fps)
    assert float(s.x[:, 1].min()) < 0.75 - 2 * sc.dx           # the jet has left the source …
    assert float(s.v[:, 1].min()) < -1.2                       # … and gravity speeds it up beyond the inflow
