"""Restore after the keyframe (issue 13 §1): the re-simulated liquid is pulled back to the parent's frames
over K+1 … K+r and spliced back into them, so a session's edits can be made in any order."""
import json

import numpy as np
import pytest
import torch

from liquidctl.edit import edit_sequence, planned_frames, sequence_model
from liquidctl.guided import (RESTORE_TOL, RESTORE_VELOCITY_TOL, levelset, restore_distance, restore_strength,
                              restore_window)
from liquidctl.session import parse_session
from liquidctl.simulate import simulate
from sim.flip import State, advance_to
from sim.scene import load_scene
from sim.sequence import Sequence

N = 20                       # frames of the parent
DRAG_A = {"frame": 3, "kind": "drag", "from": [0.5, 0.38], "to": [0.5, 0.5]}      # lifts the tank's surface
# a surface stroke: its solve depends on the frame's liquid (a drag's does not: its controls are its two points)
STROKE_B = {"frame": 15, "kind": "stroke", "target": "free_surface",
            "points": [[0.12, 0.41], [0.2, 0.46], [0.28, 0.48], [0.36, 0.46], [0.44, 0.41]]}


@pytest.fixture(scope="module")
def tank(tmp_path_factory, one_thread):
    """A tank of water at rest (24² cells): without restore a drag leaves it sloshing for good."""
    tmp = tmp_path_factory.mktemp("restore")
    seq = simulate(load_scene("tank2d").with_resolution(24).with_frames(N), tmp / "parent")
    _, model = sequence_model(seq)
    return tmp, seq, model


def reader(seq):
    def read(k):
        f = seq.read_frame(k)
        return torch.from_numpy(f["x"]), torch.from_numpy(f["v"])
    return read


def session(model, *edits):
    return parse_session({"version": 1, "edits": [dict(e) for e in edits]}, "test", model, N)


def with_params(edit, **params):
    return {**edit, "params": {**edit.get("params", {}), **params}}


def test_restore_strength_is_a_smoothstep_ramp():
    K, r = 10, 8
    lam = [restore_strength(j, K, r) for j in range(K + 1, K + r + 1)]
    assert all(0 < a < b for a, b in zip(lam, lam[1:]))                       # fades in
    assert lam[-1] == 1.0 and restore_strength(K + r // 2, K, r) == pytest.approx(0.5)
    assert restore_strength(K + 1, K, r) == pytest.approx(3 / 64 - 2 / 512)   # F(t) = 3t² − 2t³
    assert restore_strength(K + r + 3, K, r) == 1.0


def block(model, lo, hi):
    """Particles filling the box [lo, hi] (cells) at 2 × 2 a cell, at rest: (x (N, 2) m, v (N, 2) m/s)."""
    h = model.grid.dx
    g = torch.arange(2 * lo, 2 * hi, dtype=torch.float32) * (h / 2) + h / 4
    x = torch.cartesian_prod(g, g)
    x = x[((x >= lo * h) & (x <= hi * h)).all(1)]
    return x, torch.zeros_like(x)


def test_restore_distance_is_zero_on_the_parent_and_measures_a_shift(tank):
    """A block of liquid against itself: 0 and 0. Moved up one cell: its top and bottom are a cell away
    (the largest offset is 1), its sides not (the mean is under 1), the velocities agree; moving a cell a
    frame faster reads a velocity difference of 1."""
    _, seq, model = tank
    h, fps = model.grid.dx, float(seq.manifest["fps"])
    x, v = block(model, 6, 14)
    phi = levelset(model, x)
    same = restore_distance(model, State(x, v, 0.0), phi, x, v, fps)
    assert same == {"surface_max": 0.0, "surface_mean": 0.0, "velocity_rms": 0.0}
    lifted = restore_distance(model, State(x + torch.tensor([0.0, h]), v, 0.0), phi, x, v, fps)
    assert lifted["surface_max"] == pytest.approx(1.0, abs=0.1) and 0.3 < lifted["surface_mean"] < 0.9, lifted
    assert lifted["velocity_rms"] == 0.0
    fast = restore_distance(model, State(x, v + torch.tensor([h * fps, 0.0]), 0.0), phi, x, v, fps)
    assert fast["velocity_rms"] == pytest.approx(1.0, rel=1e-5) and fast["surface_max"] == 0.0


def test_restore_converges_to_the_parent(tank):
    """From an edited keyframe, r = 8 frames of restore bring the liquid within the splice tolerance of
    the parent at K + r + 1 (one unguided frame later); without restore it is still sloshing there."""
    tmp, seq, model = tank
    fps = float(seq.manifest["fps"])
    read = reader(seq)
    K, r = DRAG_A["frame"], 8
    edit_sequence(seq, session(model, DRAG_A), tmp / "key", "keyframe")
    x_key = torch.from_numpy(Sequence.open(tmp / "key").read_frame(K)["x"])
    start = State(x_key, read(K)[1], K / fps)
    restored, rep = restore_window(model, start, read, K, r, N - 1, fps, read(K), splice=False)
    assert len(rep["surface_max"]) == r and rep["splice"] is None and rep["strength"][-1] == 1.0
    restored, _ = advance_to(restored, model, (K + r + 1) / fps)
    free, _ = advance_to(start, model, (K + r + 1) / fps)
    xp, vp = read(K + r + 1)
    phi = levelset(model, xp)
    got = restore_distance(model, restored, phi, xp, vp, fps)
    ref = restore_distance(model, free, phi, xp, vp, fps)
    assert got["surface_max"] <= RESTORE_TOL and got["velocity_rms"] <= RESTORE_VELOCITY_TOL, got
    assert got["surface_max"] < 0.5 * ref["surface_max"] and got["surface_mean"] < 0.5 * ref["surface_mean"], (got, ref)


def frames_of(path):
    s = Sequence.open(path, require_complete=True)
    return [s.read_frame(k) for k in range(s.frames_written)]


def same_frames(a, b):
    return all(np.array_equal(fa["x"], fb["x"]) and np.array_equal(fa["v"], fb["v"]) for fa, fb in zip(a, b))


@pytest.fixture(scope="module")
def restored_a(tank):
    """Edit A with restore, applied in full: its report and frames."""
    tmp, seq, model = tank
    counted = []
    rep = edit_sequence(seq, session(model, with_params(DRAG_A, window=2, restore=8)), tmp / "a", "full",
                        progress=lambda stage, j: counted.append(stage) if stage != "edit" else None)
    return rep["edits"][0], frames_of(tmp / "a"), counted


def test_restore_splices_back_into_the_parent(tank, restored_a):
    """The edit changes frames up to the splice and none after it: from there on the output is the parent."""
    tmp, seq, model = tank
    rep, frames, counted = restored_a
    rr = rep["restore"]
    s = rr["splice"]
    assert s is not None and DRAG_A["frame"] < s <= DRAG_A["frame"] + 8, rr
    assert rr["surface_max"][-1] <= RESTORE_TOL and rr["velocity_rms"][-1] <= RESTORE_VELOCITY_TOL
    assert max(rr["surface_max"]) > RESTORE_TOL                  # the edit did move the liquid after K
    assert rep["changed_frames"] == [DRAG_A["frame"] - 1, s - 1] and rep["resolved_on_new_frames"] is False
    # progress: the guided window's 2 frames and the restored frames before the splice; the bar's total
    # plans for the whole restore window
    assert counted == ["guided"] * 2 + ["restore"] * (s - DRAG_A["frame"] - 1)
    assert planned_frames(session(model, with_params(DRAG_A, window=2, restore=8)), N, "full") == 2 + 8
    for k in range(s, N):                                        # the parent's own files, bit for bit
        assert (tmp / "a" / "frames" / f"{k:06d}.npz").read_bytes() == (seq.path / "frames" / f"{k:06d}.npz").read_bytes()
    for k in range(DRAG_A["frame"], s):
        assert not np.array_equal(frames[k]["x"], seq.read_frame(k)["x"])
    # the guided and the restored frames record their own stats, the spliced ones keep the parent's
    mine = json.loads((tmp / "a" / "manifest.json").read_text())["stats"]
    theirs = seq.manifest["stats"]
    assert all(mine[k]["seconds"] != theirs[k]["seconds"] for k in range(DRAG_A["frame"] - 1, s)), mine
    assert mine[s:] == theirs[s:N]


def test_restore_tolerance_is_a_parameter(tank, restored_a):
    """``restore_tol`` sets how close the surface must come before the splice (the velocity tolerance
    scales with it): a looser one splices no later, a tighter one no earlier, and the report says which."""
    tmp, seq, model = tank
    s = restored_a[0]["restore"]["splice"]
    rr = restored_a[0]["restore"]
    assert rr["tolerance_cells"] == RESTORE_TOL and rr["velocity_tolerance_cells_per_frame"] == RESTORE_VELOCITY_TOL
    loose = edit_sequence(seq, session(model, with_params(DRAG_A, window=2, restore=8, restore_tol=2.0)),
                          tmp / "loose", "full")["edits"][0]["restore"]
    tight = edit_sequence(seq, session(model, with_params(DRAG_A, window=2, restore=8, restore_tol=0.05)),
                          tmp / "tight", "full")["edits"][0]["restore"]
    assert loose["tolerance_cells"] == 2.0 and loose["velocity_tolerance_cells_per_frame"] == pytest.approx(0.4)
    assert loose["splice"] is not None and loose["splice"] <= s
    assert tight["splice"] is None or tight["splice"] >= s
    assert loose["splice"] < s or tight["splice"] != s, (loose["splice"], s, tight["splice"])   # it acts
    k = loose["splice"] - DRAG_A["frame"] - 1                     # the frame it spliced at was within 2 cells
    assert loose["surface_max"][k] <= 2.0 and loose["velocity_rms"][k] <= 0.4


def test_edits_out_of_frame_order_equal_edits_in_order(tank, restored_a):
    """The user strokes frame 15 first (solved on the parent's frame 15), then drags frame 3: with restore the
    frame-3 edit hands frame 15 back unchanged, so replaying the first edit's stored solution gives the
    frames of making the two edits in frame order. Without restore the frame-3 edit re-simulates frame 15,
    so the stroke made before it is solved again there: the same frames as in frame order, bit for bit."""
    tmp, seq, model = tank
    a, b = with_params(DRAG_A, window=2, restore=8), with_params(STROKE_B, window=2, restore=3)
    assert restored_a[0]["restore"]["splice"] <= STROKE_B["frame"] - 2        # the windows do not overlap
    edit_sequence(seq, session(model, b), tmp / "b-first", "keyframe")
    b_solved = json.loads((tmp / "b-first" / "session.json").read_text())["edits"][0]
    history = edit_sequence(seq, session(model, b_solved, a), tmp / "history", "full")["edits"]
    in_order = edit_sequence(seq, session(model, a, b), tmp / "in-order", "full")["edits"]
    assert [r["edit"] for r in history] == [1, 0] and history[1]["status"] == "replayed"
    assert not any(r["resolved_on_new_frames"] for r in history + in_order)
    assert same_frames(frames_of(tmp / "history"), frames_of(tmp / "in-order"))
    # without restore frame 15 is re-simulated by the frame-3 edit: the stored solution, made on the parent's
    # frame 15, is not replayed there (it would deform a liquid it was not made for) but solved again
    a0, b0 = with_params(DRAG_A, window=2), with_params(STROKE_B, window=2)
    edit_sequence(seq, session(model, b0), tmp / "b0-first", "keyframe")
    b0_solved = json.loads((tmp / "b0-first" / "session.json").read_text())["edits"][0]
    history0 = edit_sequence(seq, session(model, b0_solved, a0), tmp / "history0", "full")["edits"]
    in_order0 = edit_sequence(seq, session(model, a0, b0), tmp / "in-order0", "full")["edits"]
    assert [r["resolved_on_new_frames"] for r in history0] == [False, True]
    assert not any(r["resolved_on_new_frames"] for r in in_order0)
    assert same_frames(frames_of(tmp / "history0"), frames_of(tmp / "in-order0"))
    # replaying the stale solution instead (what the rule prevents) gives other frames
    edit_sequence(seq, session(model, a0), tmp / "a0", "full")
    stale = edit_sequence(Sequence.open(tmp / "a0"), session(model, b0_solved), tmp / "stale", "full")["edits"]
    assert stale[0]["status"] == "replayed"
    assert not same_frames(frames_of(tmp / "stale"), frames_of(tmp / "in-order0"))


def test_an_edit_inside_a_restore_window_is_resolved_on_the_new_frames(tank, restored_a):
    """Frame 4 lies in A's restore window: an edit made there on the parent's frame is solved again on
    the frame A left, from the same world-space controls, and the report says so."""
    tmp, seq, model = tank
    inside = {**STROKE_B, "frame": 4, "params": {"window": 1}}
    assert 4 < restored_a[0]["restore"]["splice"]
    edit_sequence(seq, session(model, inside), tmp / "inside-first", "keyframe")
    solved = json.loads((tmp / "inside-first" / "session.json").read_text())["edits"][0]
    rep = edit_sequence(seq, session(model, solved, with_params(DRAG_A, window=2, restore=8)), tmp / "both",
                        "full")["edits"]
    assert [r["edit"] for r in rep] == [1, 0]
    assert rep[1]["resolved_on_new_frames"] is True and rep[1]["status"] != "replayed"
    assert rep[0]["resolved_on_new_frames"] is False
    saved = json.loads((tmp / "both" / "session.json").read_text())["edits"][0]
    assert saved["solution"]["theta"] != solved["solution"]["theta"]       # the new frame's solution is stored


def test_restore_zero_is_the_default_and_resimulates_to_the_end(tank):
    """``restore`` 0 (explicit or left out) is the edit without restore: the same frames, every frame after
    the keyframe re-simulated, no restore report."""
    tmp, seq, model = tank
    e = with_params(DRAG_A, window=2)
    r_default = edit_sequence(seq, session(model, e), tmp / "r-default", "full")["edits"][0]
    edit_sequence(seq, session(model, with_params(e, restore=0)), tmp / "r-zero", "full")
    assert same_frames(frames_of(tmp / "r-default"), frames_of(tmp / "r-zero"))
    assert "restore" not in r_default and r_default["changed_frames"] == [DRAG_A["frame"] - 1, N - 1]
    last = frames_of(tmp / "r-default")[N - 1]
    assert not np.array_equal(last["x"], seq.read_frame(N - 1)["x"])


def test_no_splice_while_other_particles_are_alive(tmp_path):
    """With a source and a sink the id rule of the splice holds it back: here the surfaces do come within
    the tolerance, but the run's sink drained other particles than the input's, so splicing would make
    ids vanish and come back. The rest is re-simulated instead, and every written frame is valid."""
    scene = tmp_path / "s.toml"
    scene.write_text("dim = 2\nsize = [1.0, 1.0]\nresolution = 24\nfps = 30\nframes = 10\n"
                     "[[liquid]]\nbox = { min = [0.0, 0.0], max = [1.0, 0.4] }\n"
                     "[[source]]\nbox = { min = [0.05, 0.7], max = [0.15, 0.8] }\nvelocity = [1.0, 0.0]\n"
                     "[[sink]]\nbox = { min = [0.9, 0.0], max = [1.0, 0.1] }\n")
    seq = simulate(load_scene(scene), tmp_path / "parent")
    _, model = sequence_model(seq)
    e = {"frame": 4, "kind": "drag", "from": [0.5, 0.38], "to": [0.5, 0.48], "params": {"window": 2, "restore": 5}}
    s = parse_session({"version": 1, "edits": [e]}, "test", model, 10, 30.0)
    rep = edit_sequence(seq, s, tmp_path / "out", "full")["edits"][0]
    rr = rep["restore"]
    assert rr["splice"] is None and rep["changed_frames"] == [3, 9]
    assert rr["surface_max"][-1] <= RESTORE_TOL and rr["velocity_rms"][-1] <= RESTORE_VELOCITY_TOL, rr
    out = Sequence.open(tmp_path / "out", require_complete=True)
    last, parent_last = out.read_frame(9), seq.read_frame(9)        # read_frame checks ids unique, next_id
    assert set(last["id"].tolist()) != set(parent_last["id"].tolist())


def test_cli_edit_says_where_it_restored_and_what_it_re_solved(tank, tmp_path):
    from test_cli import cli

    _, seq, model = tank
    inside = {**STROKE_B, "frame": 4, "params": {"window": 1}}
    sess = tmp_path / "s.json"
    sess.write_text(json.dumps({"version": 1, "edits": [inside, with_params(DRAG_A, window=2, restore=8)]}))
    rc, out, err = cli("edit", seq.path, sess, "--out", tmp_path / "o")
    assert rc == 0, err
    lines = out.splitlines()
    assert "restored to the parent from frame" in next(l for l in lines if l.startswith("edit 1 "))
    assert "re-solved on the frame an edit applied before it re-simulated" in next(l for l in lines if l.startswith("edit 0 "))
