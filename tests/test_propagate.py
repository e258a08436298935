"""Sequence generation (§5): blended window, guided re-simulation, resume, sessions."""
import json

import numpy as np
import pytest
import torch

from liquidctl.edit import edit_sequence, sequence_model
from liquidctl.guided import levelset
from liquidctl.propagate import fade
from liquidctl.session import load_session
from liquidctl.simulate import simulate
from sim.levelset import volume
from sim.pressure import harmonic_extension
from sim.scene import load_scene
from sim.sequence import Sequence
from test_cli import cli

BUMP = [[0.35, 0.41], [0.42, 0.5], [0.5, 0.55], [0.58, 0.5], [0.65, 0.41]]


def test_fade_curve():
    for s in (0.0, 1.0, 2.0, 3.0):
        assert fade(0.0, s) == 0.0 and abs(fade(1.0, s) - 1.0) < 1e-12
        assert abs((fade(1.0, s) - fade(1 - 1e-6, s)) / 1e-6 - s) < 1e-4
        t = np.linspace(0, 1, 101)
        assert np.all(np.diff([fade(x, s) for x in t]) >= -1e-12)
    assert fade(0.9, 3.0) < fade(0.9, 0.5)          # a steeper end: less deformation early, more late


def test_harmonic_extension_reproduces_harmonic_fields():
    n = 20
    i = torch.arange(n, dtype=torch.float64)
    X, Y = torch.meshgrid(i, i, indexing="ij")
    exact = 2 * X - 0.5 * Y + 0.1 * (X * X - Y * Y)
    known = torch.zeros(n, n, dtype=torch.bool)
    known[0] = known[-1] = known[:, 0] = known[:, -1] = True
    f, it = harmonic_extension(torch.stack([exact, -exact]) * known, known, torch.ones_like(known),
                               torch.zeros_like(known), tol=1e-11, max_iter=200)
    assert torch.allclose(f[0], exact, atol=1e-7) and torch.allclose(f[1], -exact, atol=1e-7) and it < 60


@pytest.fixture(scope="module")
def tank_seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("p") / "tank"
    simulate(load_scene("tank2d").with_frames(26), out)
    return out


def session(tmp_path, edits, name="s.json"):
    p = tmp_path / name
    p.write_text(json.dumps({"version": 1, "edits": edits}))
    return p


def frame_x(seq, k):
    return torch.from_numpy(Sequence.open(seq).read_frame(k)["x"])


@pytest.fixture(scope="module")
def full_edit(tank_seq, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("e")
    s = session(tmp, [{"frame": 18, "kind": "stroke", "target": "free_surface", "points": BUMP,
                       "params": {"window": 10}}])
    rc, out, err = cli("edit", tank_seq, s, "--out", tmp / "full")
    assert rc == 0, err
    rc, _, err = cli("edit", tank_seq, s, "--out", tmp / "preview", "--no-resimulate")
    assert rc == 0, err
    return tmp


def test_window_blends_smoothly_and_leaves_earlier_frames(tank_seq, full_edit):
    prev = full_edit / "preview"
    for k in range(0, 9):                                          # frames up to K − w are the parent's
        assert (prev / "frames" / f"{k:06d}.npz").read_bytes() == (tank_seq / "frames" / f"{k:06d}.npz").read_bytes()
    disp = [float((frame_x(prev, k) - frame_x(tank_seq, k)).norm(dim=1).max()) for k in range(8, 19)]
    assert disp[0] == 0 and all(b >= a for a, b in zip(disp, disp[1:])), disp
    jumps = np.diff(disp)
    assert max(jumps) < 0.4 * disp[-1]                             # no pop: the growth is spread out
    for k in range(19, 26):                                        # preview leaves frames after K alone
        assert (prev / "frames" / f"{k:06d}.npz").read_bytes() == (tank_seq / "frames" / f"{k:06d}.npz").read_bytes()


def test_guided_resimulation_reaches_the_keyframe_and_the_edit_persists(tank_seq, full_edit):
    rep = json.loads((full_edit / "full" / "report.json").read_text())["edits"][0]
    assert rep["guided_distance_to_keyframe"] < 1.5 < rep["parent_distance_to_keyframe"] + 1.5
    assert rep["guided_distance_to_keyframe"] < rep["parent_distance_to_keyframe"]
    seq = Sequence.open(full_edit / "full", require_complete=True)
    scene, model = sequence_model(seq)
    h = scene.dx

    def height_at_centre(x):
        band = (x[:, 0] - 0.5).abs() < 1.5 * h
        return float(x[band][:, 1].max())

    for k in (18, 21):                                             # still raised a few frames later
        assert height_at_centre(frame_x(full_edit / "full", k)) > height_at_centre(frame_x(tank_seq, k)) + 2 * h
    v_parent = volume(levelset(model, frame_x(tank_seq, 25)), h)
    v_edit = volume(levelset(model, frame_x(full_edit / "full", 25)), h)
    assert abs(v_edit / v_parent - 1) < 0.03


def test_resimulated_frames_record_their_own_stats(tank_seq, full_edit):
    """The edited sequence's manifest gives each frame it re-simulated its own sub-steps, pressure
    iterations and time (the guided window 8 < j <= 18 and the resumed 18 < j <= 25), the parent's
    elsewhere: a resumed frame's record is what advancing frame j - 1 of the edit again takes."""
    from liquidctl.simulate import state_from_frame
    from sim.flip import advance_to

    parent, edited = Sequence.open(tank_seq), Sequence.open(full_edit / "full", require_complete=True)
    _, model = sequence_model(edited)
    mine, theirs = edited.manifest["stats"], parent.manifest["stats"]
    assert mine[:9] == theirs[:9]
    for j in range(9, 26):
        assert set(mine[j]) == {"seconds", "substeps", "pressure_iterations", "particles"}
        assert mine[j]["seconds"] != theirs[j]["seconds"], j
    for j in range(19, 26):
        _, infos = advance_to(state_from_frame(edited.read_frame(j - 1), (j - 1) / 30.0), model, j / 30.0)
        assert mine[j]["substeps"] == len(infos) and \
            mine[j]["pressure_iterations"] == [s.projection.iterations for s in infos], j


def test_a_parent_whose_stats_stop_short_still_gets_the_resimulated_frames_records(tmp_path):
    """liquidctl.edit.Frames: a frame re-simulated past the end of the parent's stats list (allowed for a
    hand-made sequence) gets its own record there, the frames between none; a warped frame past it none."""
    from liquidctl.edit import Frames
    from sim.sequence import Sequence

    x, v = np.zeros((3, 2), np.float32), np.zeros((3, 2), np.float32)
    m = {"frames": 6, "scene": {"dim": 2}, "stats": [{"particles": 3}, {"particles": 3}]}
    parent = Sequence.create(tmp_path / "p", m)
    for k in range(6):
        parent.write_frame(k, x, v)
    new = Sequence.create(tmp_path / "n", dict(m, stats=[]))
    frames = Frames(parent, new)
    frames.write(1, torch.from_numpy(x), torch.from_numpy(v))              # warped: its parent's, kept current
    frames.write(3, torch.from_numpy(x), torch.from_numpy(v))              # warped, past the list: none
    own = {"seconds": 0.5, "substeps": 2, "pressure_iterations": [4, 5], "particles": 3}
    frames.write(4, torch.from_numpy(x), torch.from_numpy(v), stats=own)
    assert new.manifest["stats"] == [{"particles": 3}, {"particles": 3}, None, None, own]


def test_two_edits_replay_identically_in_any_order(tank_seq, tmp_path):
    edits = [{"frame": 12, "kind": "drag", "from": [0.2, 0.38], "to": [0.22, 0.45], "params": {"window": 6}},
             {"frame": 20, "kind": "stroke", "target": "free_surface", "points": BUMP, "params": {"window": 6}}]
    s = session(tmp_path, edits)
    rc, _, err = cli("edit", tank_seq, s, "--out", tmp_path / "a")
    assert rc == 0, err
    rc, _, err = cli("edit", tank_seq, tmp_path / "a" / "session.json", "--out", tmp_path / "b")
    assert rc == 0, err
    for k in range(26):
        assert (tmp_path / "a" / "frames" / f"{k:06d}.npz").read_bytes() == \
               (tmp_path / "b" / "frames" / f"{k:06d}.npz").read_bytes(), k
    rc, _, err = cli("edit", tank_seq, session(tmp_path, edits[::-1], "rev.json"), "--out", tmp_path / "c")
    assert rc == 0, err                                 # applied sorted by frame: the same frames
    for k in range(26):
        assert (tmp_path / "a" / "frames" / f"{k:06d}.npz").read_bytes() == \
               (tmp_path / "c" / "frames" / f"{k:06d}.npz").read_bytes(), k
    saved = json.loads((tmp_path / "c" / "session.json").read_text())["edits"]
    assert [e["frame"] for e in saved] == [20, 12]      # the session keeps the order the user wrote
    bad = [{**edits[0], "params": {"window": 30}}]
    rc, _, err = cli("edit", tank_seq, session(tmp_path, bad, "win.json"), "--out", tmp_path / "d")
    assert rc == 2 and "edits[0].params.window" in err
    rc, _, err = cli("edit", tmp_path / "nowhere", s, "--out", tmp_path / "e")
    assert rc == 2 and "nowhere" in err


def test_interrupted_edit_leaves_nothing_that_looks_complete(tank_seq, tmp_path):
    seq = Sequence.open(tank_seq)
    _, model = sequence_model(seq)
    s = load_session(session(tmp_path, [{"frame": 18, "kind": "stroke", "target": "free_surface",
                                         "points": BUMP, "params": {"window": 6}}]), model, 26)

    def boom(stage, j):
        if stage == "resimulate" and j == 22:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        edit_sequence(seq, s, tmp_path / "out", "full", progress=boom)
    assert not (tmp_path / "out").exists()
    assert not list(tmp_path.glob(".out.partial-*"))
    edit_sequence(seq, s, tmp_path / "out", "full")               # and a rerun completes
    assert Sequence.open(tmp_path / "out", require_complete=True).frames_written == 26


def test_planned_frames_counts_what_each_mode_writes(tank_seq, tmp_path):
    """The edit progress bar's total: 1 keyframe, the window, or the window plus the resumed frames."""
    from liquidctl.edit import planned_frames

    seq = Sequence.open(tank_seq)
    _, model = sequence_model(seq)
    s = load_session(session(tmp_path, [{"frame": 18, "kind": "stroke", "target": "free_surface",
                                         "points": BUMP, "params": {"window": 6}}]), model, 26)
    assert [planned_frames(s, 26, m) for m in ("keyframe", "preview", "full")] == [1, 6, 6 + 7]
    counted = []
    edit_sequence(seq, s, tmp_path / "out", "full",
                  progress=lambda stage, j: counted.append(stage) if stage != "edit" else None)
    assert len(counted) == planned_frames(s, 26, "full")
