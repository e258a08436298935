"""The Open3D editor (gui/): its state and actions without a window, then the real window under Xvfb.

The window tests start their own Xvfb, open ``python -m gui SEQ --session S``
on a tiny tank, drive it with xdotool (keys, mouse drags) and check what it
did through the saved session, the sequences it wrote, screenshots
(``import -window``) and the JSON-lines trace it writes when
LIQUIDCTL_GUI_TRACE is set. Timings are printed (run with ``-s``), not
asserted. With LIQUIDCTL_GUI_DOCS=1 the screenshots are copied to docs/gui_*.png.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gui import actions as act
from gui import state as S
from gui.driver import Window, have_display_tools, start_xvfb
from liquidctl.camera import Camera, default_camera, project
from liquidctl.render import BACKGROUND_RGB
from liquidctl.simulate import simulate
from sim.scene import load_scene
from sim.sequence import Sequence

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


@pytest.fixture(scope="module")
def tank(tmp_path_factory):
    out = tmp_path_factory.mktemp("gui") / "tank"
    simulate(load_scene("tank2d").with_resolution(24).with_frames(3), out)
    return out


def loaded_state(tank) -> S.EditorState:
    p = act.project(tank)
    st = S.EditorState(work_dir=str(tank.parent))
    S.load_sequence(st, str(tank), p.dim, p.size, p.seq.frames_written, 30.0, True)
    return st


def draw(st, cam, world_pts, tool="free_surface"):
    """Draw a stroke through world points (2D) as the mouse would: pixels via project, points via the GUI."""
    S.set_tool(st, tool)
    px = project(cam, np.c_[np.asarray(world_pts, float), np.zeros(len(world_pts))])
    pts = act.pixels_to_world(cam, px, st.dim, st.size)
    assert S.begin_edit(st, px[0], pts[0], cam.to_json())
    for p, w in zip(px[1:], pts[1:]):
        S.extend_edit(st, p, w)
    return S.finish_edit(st)


# ============================================================================ state, no window
def test_tools_and_bad_input_leave_state_untouched(tank):
    st = S.EditorState()
    before = (st.tool, st.edit, st.frame)
    assert not S.begin_edit(S.EditorState(tool="free_surface"), (1, 1), (0.1, 0.1), None)
    assert not S.toggle_play(st) and "No sequence" in st.status
    assert not S.can_solve(st) and "Nothing to solve" in st.status
    assert not S.set_tool(st, "lasso") and (st.tool, st.edit, st.frame) == before
    st = loaded_state(tank)
    assert S.set_tool(st, "free_surface") and st.tool == "free_surface"
    # a click without movement is no stroke: refused, nothing left behind
    assert S.begin_edit(st, (10, 10), (0.2, 0.5), None)
    assert not S.finish_edit(st) and st.edit is None and "too short" in st.status
    # a stroke replaced by a bad one comes back
    cam = default_camera(2, st.size, 400, 300)
    assert draw(st, cam, [[0.3, 0.5], [0.5, 0.55]])
    good = st.edit
    assert S.begin_edit(st, (5, 5), (0.1, 0.1), None) and st.edit is not good
    assert not S.finish_edit(st) and st.edit is good
    assert not S.can_accept(st) and "Solve" in st.status


def test_params_undo_redo_and_session_order(tank):
    st = loaded_state(tank)
    cam = default_camera(2, st.size, 400, 300)
    assert draw(st, cam, [[0.3, 0.5], [0.5, 0.55], [0.7, 0.5]])
    e = st.edit
    rev = e.revision
    assert S.set_param(st, "f0", 0.8) and e.params["f0"] == 0.8 and e.revision == rev + 1
    assert not S.set_param(st, "f0", 0.8)                               # unchanged: no re-solve
    assert S.set_param(st, "n_bases", 7.6) and e.params["n_bases"] == 8
    S.set_param(st, "w_r", 99.0)
    assert st.params["w_r"] == S._SPEC["w_r"].hi                         # clamped to the slider range
    assert not S.set_param(st, "f0", float("nan")) and st.params["f0"] == 0.8
    assert S.param_overrides({**S.default_params(), "window": 30, "f0": 0.8}, 2) == {"window": 2, "f0": 0.8}
    assert S.param_overrides(S.default_params(), 0) == {}
    # undo: the edit in progress first, then accepted edits; redo brings them back in order
    S.solve_finished(st, e.id, e.revision, {"theta": [[0.0]], "report": {}}, {"iterations": 3}, None, None,
                     {"frame": 2, "kind": "stroke"})
    assert e.solved and S.session_edits(st) == [{"frame": 2, "kind": "stroke"}]
    st.accepted.append(S.AcceptedEdit({"frame": 1, "kind": "drag"}, "/seq/a"))
    assert st.sequence == "/seq/a" and st.parent_sequence == str(tank)
    assert S.undo(st) and st.edit is None and st.sequence == "/seq/a"
    assert S.undo(st) and st.accepted == [] and st.sequence == str(tank)
    assert not S.undo(st) and "Nothing to undo" in st.status
    assert S.redo(st) and st.sequence == "/seq/a"
    assert S.redo(st) and st.edit is e and not S.redo(st)
    # an edit before an accepted edit's frame is accepted too: the session again on the root, in history order
    st.accepted[-1].edit["frame"] = 2
    e.frame = 1
    assert S.can_accept(st) and S.session_edits(st)[-1] is e.session_edit
    assert act.accept_plan(str(tank), st.sequence, [a.edit for a in st.accepted], {"frame": 1}) == \
        (str(tank), [st.accepted[-1].edit])
    assert act.accept_plan(str(tank), st.sequence, [a.edit for a in st.accepted], {"frame": 2}) == (st.sequence, [])
    # stale solve results are ignored
    assert not S.solve_preview(st, e.id, e.revision - 1, np.zeros((1, 2)), {})


def test_camera_and_pixel_mapping_match_the_renderer():
    cam = Camera((1.7, 1.4, 2.6), (0.5, 0.4, 0.45), (0, 1, 0), 40.0, 640, 360)
    world = np.array([[0.2, 0.3, 0.5], [0.9, 0.1, 0.2], [0.5, 0.5, 0.5]])
    px = project(cam, world)
    o, d = act.pixel_rays(cam, px)
    back = o + ((world - o) * d).sum(1, keepdims=True) * d                 # closest point on each ray
    assert np.allclose(back, world, atol=1e-9)
    on_plane = act.pixels_to_world(cam, px, 3, (1.0, 1.0, 1.0))
    assert np.allclose(project(cam, on_plane), px, atol=1e-6)
    assert np.allclose((on_plane - 0.5) @ cam.basis()[2], 0, atol=1e-9)   # the plane through the centre
    cam2 = default_camera(2, (2.0, 1.0), 500, 300)
    xy = np.array([[0.3, 0.2], [1.7, 0.9]])
    assert np.allclose(act.pixels_to_world(cam2, project(cam2, np.c_[xy, [0, 0]]), 2, (2.0, 1.0)), xy)
    # the SceneWidget's matrices (OpenGL camera-to-world, projection) back to a Camera
    right, up, fwd = cam.basis()
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = right, up, -fwd, cam.eye
    P = np.zeros((4, 4))
    P[1, 1] = 1 / np.tan(np.radians(cam.fov_deg) / 2)
    P[0, 0] = P[1, 1] * cam.height / cam.width
    got = act.camera_from_view(M, P, cam.width, cam.height, cam.target)
    assert np.allclose(project(got, world), px, atol=1e-6)


def test_solve_save_accept_and_replay_match_liquidctl_edit(tank, tmp_path):
    st = loaded_state(tank)
    st.frame = 2
    p = act.project(tank)
    cam = default_camera(2, st.size, 400, 300)
    assert draw(st, cam, [[0.3, 0.5], [0.5, 0.56], [0.7, 0.5]])
    e = st.edit
    prep = act.prepare(p.model, p.frame_x(2))
    fin = act.finalize_edit(e, p.model, prep.frame, st.n_frames)
    assert fin.obj["kind"] == "stroke" and len(fin.obj["points"]) == len(e.points)
    previews = []
    out = act.solve(p.model, prep, fin, on_preview=lambda pts, rep: previews.append(pts))
    assert out.solution is not None and out.report["objective_after"] < out.report["objective_before"]
    assert previews and previews[0].shape == tuple(prep.preview.shape)
    assert out.x.shape == prep.x.shape and np.abs(out.x - prep.x.numpy()).max() > 0.01
    S.solve_finished(st, e.id, e.revision, out.solution, out.report, None, None, out.obj)
    path = act.save_session(tmp_path / "s.json", S.session_edits(st), p.model, st.n_frames)
    saved = json.loads(path.read_text())["edits"][0]
    assert saved["solution"]["theta"] == out.solution["theta"]
    # accepting = liquidctl edit of that one edit; replaying the saved file gives the same frames
    S.accept_started(st, 1)
    _, rep = act.accept(str(tank), out.obj, st.n_frames, tmp_path / "ed", "keyframe")
    assert rep["status"] == "replayed"
    ed = Sequence.open(tmp_path / "ed")
    assert np.array_equal(ed.read_frame(2)["x"], out.x.astype(np.float32))
    edits = act.read_session(path, tank)
    act.apply_edits(tank, edits, tmp_path / "again", "keyframe")
    assert np.array_equal(Sequence.open(tmp_path / "again").read_frame(2)["x"], ed.read_frame(2)["x"])
    # bad input: messages, no exceptions escaping as tracebacks
    with pytest.raises(act.GuiInputError, match="outside the domain|nothing to save"):
        act.save_session(tmp_path / "bad.json", [dict(out.obj, points=[[5.0, 5.0], [6.0, 6.0]])], p.model, 3)
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(act.GuiInputError, match="malformed JSON"):
        act.read_session(tmp_path / "junk.json", tank)
    with pytest.raises(ValueError, match="not a liquidctl sequence|no such|unknown scene"):
        act.classify(str(tmp_path))


def test_a_session_made_out_of_frame_order_replays_as_liquidctl_edit(tank, tmp_path):
    """A session whose second edit lies before the first one's frame (the window's history after an
    out-of-order accept): the window's replay accepts the first on the root, then the whole session again
    on the root, and its last sequence is `liquidctl edit`'s, bit for bit."""
    from liquidctl.cli import main as cli

    edits = [{"frame": 2, "kind": "stroke", "target": "free_surface", "points": [[0.3, 0.5], [0.5, 0.56], [0.7, 0.5]]},
             {"frame": 1, "kind": "drag", "from": [0.5, 0.3], "to": [0.5, 0.45]}]
    path = tmp_path / "s.json"
    path.write_text(json.dumps(act.session_object(edits)))
    seen = []
    done = list(act.replay_session(tank, act.read_session(path, tank), tmp_path / "work",
                                   lambda i, d, t, stage: seen.append(i)))
    assert [o["frame"] for o, _, _ in done] == [2, 1] and sorted(set(seen)) == [0, 1]
    assert "reapplied" not in done[0][2]
    assert done[1][2]["reapplied"] == [{"frame": 2, "resolved_on_new_frames": True}]
    assert Sequence.open(done[1][1]).manifest["parent"] == str(Path(tank).resolve())
    assert cli(["edit", str(tank), str(path), "--out", str(tmp_path / "cli")]) == 0
    for k in range(3):
        a, b = Sequence.open(tmp_path / "cli").read_frame(k), Sequence.open(done[1][1]).read_frame(k)
        assert np.array_equal(a["x"], b["x"]) and np.array_equal(a["v"], b["v"])


def test_a_running_solve_shows_previews_and_stops_when_superseded(tank, monkeypatch):
    """Previews while LM runs (from its first accepted step), then the final one; a stale solve stops."""
    st = loaded_state(tank)
    st.frame = 2
    p = act.project(tank)
    assert draw(st, default_camera(2, st.size, 400, 300), [[0.3, 0.5], [0.5, 0.56], [0.7, 0.5]])
    prep = act.prepare(p.model, p.frame_x(2))
    fin = act.finalize_edit(st.edit, p.model, prep.frame, st.n_frames)
    monkeypatch.setattr(act, "PREVIEW_EVERY_S", 0.0)              # every accepted step draws
    shown = []
    out = act.solve(p.model, prep, fin, on_preview=lambda pts, rep: shown.append((pts, rep)))
    running = [rep for _, rep in shown if rep["status"] == "solving"]
    assert [r["iterations"] for r in running] == list(range(1, out.report["iterations"] + 1))
    assert shown[-1][1]["status"] == out.report["status"] and len(shown) == len(running) + 1
    assert np.abs(shown[0][0] - prep.preview.numpy()).max() > 0       # the first step already moved liquid
    # the last step is the result: the running previews take V in float32 and PREVIEW_WARP_STEPS RK4
    # steps (of the edit's 10), the final one in float64: 4 steps leave 1.4e-3 cells here
    assert np.abs(shown[-2][0] - shown[-1][0]).max() < 5e-3 * p.model.grid.dx
    monkeypatch.setattr(act, "PREVIEW_WARP_STEPS", fin.edit.params.warp_steps)
    same_steps = []
    act.solve(p.model, prep, fin, on_preview=lambda pts, rep: same_steps.append(pts))
    assert np.abs(same_steps[-2] - same_steps[-1]).max() < 1e-5 * p.model.grid.dx     # float32 alone
    calls = []
    assert act.solve(p.model, prep, fin, on_preview=lambda pts, rep: calls.append(rep),
                     stale=lambda: len(calls) >= 1) is None
    assert len(calls) == 1                                            # stopped at the next step


#: a surface stroke on frame 1 of the 6-frame tank of the out-of-order tests (window 1)
STROKE_AT_1 = {"frame": 1, "kind": "stroke", "target": "free_surface", "points": [[0.3, 0.5], [0.5, 0.56], [0.7, 0.5]],
               "params": {"window": 1}}


def replay_as_the_window(tmp_path, edits):
    """A 6-frame 2D tank and ``edits`` accepted one by one as the window accepts them: (root, the replay's
    (edit JSON, sequence, report) per edit), once the last accept's frames are checked to be those of
    `liquidctl edit ROOT session.json`, bit for bit."""
    from liquidctl.cli import main as cli

    root = tmp_path / "tank6"
    simulate(load_scene("tank2d").with_resolution(24).with_frames(6), root)
    path = tmp_path / "s.json"
    path.write_text(json.dumps(act.session_object(edits)))
    done = list(act.replay_session(root, act.read_session(path, root), tmp_path / "work"))
    assert cli(["edit", str(root), str(path), "--out", str(tmp_path / "cli")]) == 0
    ours, theirs = Sequence.open(done[-1][1]), Sequence.open(tmp_path / "cli")
    assert ours.frames_written == theirs.frames_written == 6
    for k in range(6):
        a, b = theirs.read_frame(k), ours.read_frame(k)
        assert np.array_equal(a["x"], b["x"]) and np.array_equal(a["v"], b["v"])
    return root, done


def with_params(obj, **kw):
    """A solved edit JSON with other parameters (an edit is applied with its solution's parameters)."""
    return dict(obj, solution=dict(obj["solution"], params=dict(obj["solution"]["params"], **kw)))


def test_an_out_of_order_accept_reuses_the_frames_shown(tmp_path):
    """An edit before an accepted edit's frame, when the later edit's window starts after it: only the later
    edit is re-applied, on the frames shown (the earlier edit's frames are taken as they are), and the
    frames are `liquidctl edit ROOT session.json`'s, bit for bit. Where it cannot be the same (a restore,
    a later edit's window reaching back to K, another mode) the session goes again on the root."""
    w1 = {"window": 1}
    root, done = replay_as_the_window(tmp_path, [
        STROKE_AT_1,
        {"frame": 4, "kind": "drag", "from": [0.5, 0.3], "to": [0.6, 0.4], "params": w1},
        {"frame": 2, "kind": "drag", "from": [0.3, 0.3], "to": [0.3, 0.45], "params": w1}])
    assert [o["frame"] for o, _, _ in done] == [1, 4, 2]
    assert Sequence.open(done[2][1]).manifest["parent"] == str(Path(done[1][1]).resolve())     # on the frames shown
    assert done[2][2]["reapplied"] == [{"frame": 4, "resolved_on_new_frames": True}]          # the first one is not
    history = [o for o, _, _ in done[:2]]
    shown, new = str(done[1][1]), done[2][0]
    assert act.accept_plan(str(root), shown, history, new) == (shown, [history[1]])

    reaching = [history[0], with_params(history[1], window=3)]           # it writes frames 2 on
    restoring = [with_params(history[0], restore=1), history[1]]
    for hist, obj, mode in [(reaching, new, "full"), (restoring, new, "full"),
                            (history, with_params(new, restore=2), "full"), (history, new, "preview")]:
        assert act.accept_plan(str(root), shown, hist, obj, mode) == (str(root), hist)
    assert act.accept_plan(str(root), shown, history, new, reuse=False) == (str(root), history)  # still simulating
    # the first edit accepted in the preview mode: the root's run re-simulates what its frames do not hold
    first, _ = act.accept(str(root), history[0], None, tmp_path / "pv", "preview")
    second, _ = act.accept(str(tmp_path / "pv"), history[1], None, tmp_path / "pv2", "full")
    assert act.accept_plan(str(root), str(tmp_path / "pv2"), [first, second], new) == (str(root), [first, second])


@pytest.mark.parametrize("tol, resolved", [(0.5, False), (0.1, True)])
def test_an_out_of_order_accept_goes_on_the_earlier_edits_frames(tmp_path, tol, resolved):
    """An edit before an accepted edit's frame K that restores, while the later edit's blend window reaches
    back before K: it goes on the sequence of the accepted edits at or before K (the later one re-applied),
    not on the root, and gives `liquidctl edit ROOT session.json`'s frames bit for bit, whether its restore
    splices back before the later keyframe (``tol`` 0.5: that edit is replayed) or not (0.1: it is solved
    again on the re-simulated frame). Not when that earlier edit restores, or was accepted after the later
    one (then no first accepted edit is at or before K)."""
    root, done = replay_as_the_window(tmp_path, [
        STROKE_AT_1,
        {"frame": 4, "kind": "drag", "from": [0.5, 0.3], "to": [0.6, 0.4], "params": {"window": 3}},
        {"frame": 2, "kind": "drag", "from": [0.3, 0.45], "to": [0.3, 0.7],
         "params": {"window": 2, "restore": 2, "restore_tol": tol}}])
    assert Sequence.open(done[2][1]).manifest["parent"] == str(Path(done[0][1]).resolve())   # the first edit's frames
    assert (done[2][2]["restore"]["splice"] is None) == resolved
    assert done[2][2]["reapplied"] == [{"frame": 4, "resolved_on_new_frames": resolved}]
    history, seqs, new = [o for o, _, _ in done[:2]], [str(o) for _, o, _ in done[:2]], done[2][0]
    assert act.accept_plan(str(root), seqs[1], history, new, sequences=seqs) == (seqs[0], [history[1]])
    first = with_params(history[0], restore=1)
    assert act.accept_plan(str(root), seqs[1], [first, history[1]], new, sequences=seqs) == \
        (str(root), [first, history[1]])
    swapped = [history[1], history[0]]                     # frame 4 accepted first: no sequence of frame 1 alone
    assert act.accept_plan(str(root), seqs[1], swapped, new, sequences=seqs) == (str(root), swapped)


def test_an_out_of_order_accept_after_an_interleaved_history(tmp_path):
    """Accepted at frames 1, 4, 2, then an edit at 3 that restores: the run on the root applies frame 1's edit
    first and nothing else before it, so the new edit goes on that edit's sequence with the edits at 4 and 2
    re-applied, and the frames are `liquidctl edit ROOT session.json`'s bit for bit."""
    root, done = replay_as_the_window(tmp_path, [
        STROKE_AT_1,
        {"frame": 4, "kind": "drag", "from": [0.5, 0.3], "to": [0.6, 0.4], "params": {"window": 3}},
        {"frame": 2, "kind": "drag", "from": [0.7, 0.45], "to": [0.7, 0.6], "params": {"window": 1}},
        {"frame": 3, "kind": "drag", "from": [0.3, 0.45], "to": [0.3, 0.7], "params": {"window": 2, "restore": 2}}])
    first = str(Path(done[0][1]).resolve())
    assert Sequence.open(done[2][1]).manifest["parent"] == first and \
        [r["frame"] for r in done[2][2]["reapplied"]] == [4]
    assert Sequence.open(done[3][1]).manifest["parent"] == first and \
        [r["frame"] for r in done[3][2]["reapplied"]] == [2, 4]          # in the order they ran
    # had frame 2's edit been accepted first, the root's run would apply frame 1's edit before it: no first
    # few accepted edits are what that run applies first, so the session goes on the root (the decision only)
    history, seqs = [o for o, _, _ in done[:3]], [str(o) for _, o, _ in done[:3]]
    reordered = [history[2], history[1], history[0]]
    assert act.accept_plan(str(root), seqs[2], reordered, done[3][0], sequences=seqs) == (str(root), reordered)


def test_work_dirs_never_reuse_user_paths(tmp_path):
    s = tmp_path / "my.json"
    a = act.make_work_dir(str(s))
    b = act.make_work_dir(str(s))
    assert a != b and a.parent == tmp_path and a.name.startswith("my.gui") and b.exists()
    (a / "edit-001").mkdir()
    assert act.new_out(a, "edit").name == "edit-002"


@pytest.mark.parametrize("resolution, design", [(12, 0), (24, 12)])
def test_3d_strokes_are_lifted_onto_the_liquid(tmp_path, resolution, design):
    """On the sequence's grid, and on a design grid half as fine (the frame prepared there: the
    control points in its cells, near its surface)."""
    lift = act.lift_module()
    if lift is None:
        pytest.skip("liquidctl.lift not available")
    seq = tmp_path / "t3"
    simulate(load_scene("tank3d").with_resolution(resolution).with_frames(1), seq)
    p = act.project(seq)
    cam = default_camera(3, p.size, 320, 240)
    prep = act.prepare(p.model, p.frame_x(0), design_resolution=design)
    grid = (prep.design or p.model).grid
    assert max(grid.shape) == (design or resolution)
    # a stroke along the surface's front edge, drawn a little above it
    world = np.array([[0.25, 0.45, 0.9], [0.5, 0.47, 0.9], [0.75, 0.45, 0.9]])
    px = project(cam, world)
    e = S.PendingEdit("stroke", "free_surface", 0, cam.to_json(),
                      pixels=px.tolist(), points=act.pixels_to_world(cam, px, 3, p.size).tolist(),
                      params=dict(S.default_params(), design_resolution=design))
    fin = act.finalize_edit(e, p.model, prep.frame, 1, design=prep.design)
    assert fin.controls[0].points.shape[1] == 3 and fin.lifted is not None
    cells = fin.lifted / grid.dx
    d = lift.sample_trilinear(prep.frame.distance["free_surface"], cells)
    print(f"\n3D stroke: lifted control points {np.median(d):.2f} cells (median) from the free surface")
    assert np.median(d) < 1.5
    edit = act.check_edit(fin.obj, p.model, 1)                          # what the session will hold
    assert edit.kind == "stroke" and ("pixels" in fin.obj or len(fin.obj["points"][0]) == 3)


def test_timeline_strip_colours_each_frame():
    """The strip under the slider: frame i on columns [i·W/n, (i+1)·W/n); stale frames, accepted and pending
    keyframes in their colours; a keyframe narrower than MIN_MARK_PX columns is widened inside the strip."""
    from gui import timeline as T

    st = S.EditorState()
    assert (T.strip(T.marks(st), 50, 3) == T.EMPTY).all()               # nothing loaded
    st.root, st.n_frames = "/seq", 10
    img = T.strip(T.marks(st), 100, 4)
    assert img.shape == (4, 100, 3) and img.dtype == np.uint8 and (img == T.WRITTEN).all()
    st.stale_from = 6
    st.accepted = [S.AcceptedEdit({"frame": 3, "kind": "drag"}, "/e1")]
    st.edit = S.PendingEdit("drag", None, 8, None)
    row = T.strip(T.marks(st), 100, 1)[0]
    colour = lambda c: np.flatnonzero((row == c).all(-1)).tolist()
    assert colour(T.ACCEPTED) == list(range(30, 40)) and colour(T.PENDING) == list(range(80, 90))
    assert colour(T.STALE) == list(range(60, 80)) + list(range(90, 100))
    assert colour(T.WRITTEN) == list(range(0, 30)) + list(range(40, 60))
    st.stale_from, st.edit, st.n_frames = None, None, 1000                 # many frames per column
    st.accepted = [S.AcceptedEdit({"frame": k, "kind": "drag"}, f"/e{k}") for k in (0, 500, 999)]
    row = T.strip(T.marks(st), 100, 1)[0]
    assert colour(T.ACCEPTED) == [0, 1, 2, 48, 49, 50, 97, 98, 99]
    st.accepted.append(S.AcceptedEdit({"frame": 1200, "kind": "drag"}, "/e"))   # past the frames shown
    assert T.marks(st)[2] == (0, 500, 999)


def test_lod_surface_is_coarse_and_close():
    """The level-of-detail surface the window draws while it moves: far fewer triangles, every vertex
    within one clustering cube of the full surface (a sphere of radius 0.3 m); only large 3D surfaces
    get one."""
    import open3d as o3d

    from gui import scene_view as sv

    m = o3d.geometry.TriangleMesh.create_sphere(0.3, 120)
    V, T = np.asarray(m.vertices) + 0.5, np.asarray(m.triangles)
    h = np.median(np.linalg.norm(V[T[:, 0]] - V[T[:, 1]], axis=1))
    v, t = sv.lod_mesh((V, T))
    assert len(T) > sv.LOD_MIN_TRIANGLES and len(t) < len(T) / 5 and len(t) > 100
    assert np.abs(np.linalg.norm(v - 0.5, axis=1) - 0.3).max() < sv.LOD_CELLS * h
    assert np.allclose(v.min(0), V.min(0), atol=sv.LOD_CELLS * h) and np.allclose(v.max(0), V.max(0),
                                                                                   atol=sv.LOD_CELLS * h)
    view = act.FrameView(V[:10], (V, T))
    mats = [mat for _, mat in sv.frame_geometry(view, 3, (1.0, 1.0, 1.0), True, False)]
    assert mats == ["water", "water_lod"]
    small = act.FrameView(V[:10], (V, T[:1000]))
    assert [mat for _, mat in sv.frame_geometry(small, 3, (1.0, 1.0, 1.0), True, False)] == ["water"]


class _FakeScene:
    """Open3D's scene calls that gui.display makes, recorded: name → [geometry, shown]."""

    def __init__(self):
        self.geoms, self.added = {}, []

    def has_geometry(self, name):
        return name in self.geoms

    def add_geometry(self, name, geom, mat):
        self.geoms[name] = [geom, True]
        self.added.append(name)

    def remove_geometry(self, name):
        del self.geoms[name]

    def show_geometry(self, name, on):
        self.geoms[name][1] = on


def test_a_full_surface_is_handed_to_the_scene_only_once_it_is_shown():
    """While the coarse surface is shown (playing, moving, a job), the full one of each new frame is kept
    back: adding it cost the UI thread tens of milliseconds a frame only to stay hidden. It is added when
    the view turns to full detail; a layer replaced before that drops it."""
    from types import SimpleNamespace

    from gui.display import Display

    d = Display()
    sc = _FakeScene()
    d.scene = SimpleNamespace(scene=sc, force_redraw=lambda: None)
    d.state = SimpleNamespace(busy=None, edit=None, simulating=None, playing=True)
    d.solver = SimpleNamespace(running=None)
    d.shown, d._layer_names, d._lod_names, d._deferred = {}, {}, {}, {}
    d._mats = {"water": "W", "water_lod": "L"}
    d._coarse, d._moving_until = True, 0.0
    d.touch = d.trace = lambda *a, **k: None
    d._set_layer("liquid", 1, lambda: [("full1", "water"), ("lod1", "water_lod")])
    assert sc.added == ["liquid:1"] and sc.geoms["liquid:1"] == ["lod1", True]
    d._set_layer("liquid", 2, lambda: [("full2", "water"), ("lod2", "water_lod")])    # the next frame
    assert sc.added == ["liquid:1", "liquid:1"] and set(d._deferred) == {"liquid:0"}
    assert d._deferred["liquid:0"][0] == "full2"
    d.state.playing = False
    d._set_detail(1.0)
    assert sc.geoms == {"liquid:0": ["full2", True], "liquid:1": ["lod2", False]} and not d._deferred
    d._set_layer("liquid", 3, lambda: [("full3", "water"), ("lod3", "water_lod")])    # still: both, full shown
    assert sc.geoms == {"liquid:0": ["full3", True], "liquid:1": ["lod3", False]}


def editor_parts() -> dict[str, dict[str, set[str]]]:
    """The classes gui.app.Editor is assembled from, read with ``ast`` (no Open3D imported): class name →
    {"methods": names it defines, "calls": names it calls on self, "sets": names it assigns on self}."""
    import ast

    def read(mod: str) -> ast.Module:
        return ast.parse((ROOT / "gui" / f"{mod}.py").read_text())

    app = read("app")
    where = {a.asname or a.name: n.module for n in app.body if isinstance(n, ast.ImportFrom) and n.level
             for a in n.names}
    editor = next(n for n in app.body if isinstance(n, ast.ClassDef) and n.name == "Editor")
    classes = [editor] + [next(n for n in read(where[b.id]).body if isinstance(n, ast.ClassDef) and n.name == b.id)
                          for b in editor.bases]
    parts = {}
    for c in classes:
        attrs = [n for n in ast.walk(c) if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name)
                 and n.value.id == "self"]
        calls = {n.func.attr for n in ast.walk(c) if isinstance(n, ast.Call) and n.func in attrs}
        parts[c.name] = {"methods": {f.name for f in c.body if isinstance(f, ast.FunctionDef)}, "calls": calls,
                         "sets": {a.attr for a in attrs if isinstance(a.ctx, ast.Store)}}
    return parts


def test_editor_parts_neither_shadow_nor_miss_a_method():
    """Each mixin of the Editor (gui/app.py's table) defines its own methods: no name twice (the bases'
    order would then decide which runs), and every method one of them calls on ``self`` is defined by one
    of them or is an attribute the Editor sets (trace, window, workers)."""
    parts = editor_parts()
    assert {"Loop", "Display", "CameraControl", "Frames", "Input", "Commands", "Playback", "Files", "Dialogs",
            "Jobs"} <= set(parts)
    seen: dict[str, str] = {}
    for cls, p in parts.items():
        for m in p["methods"] - {"__init__"}:
            assert m not in seen, f"{m} is defined by both {seen[m]} and {cls}"
            seen[m] = cls
    defined = set(seen) | set().union(*(p["sets"] for p in parts.values()))
    called = set().union(*(p["calls"] for p in parts.values()))
    assert called - defined == set()
    assert {"apply_state", "touch", "post", "request_solve", "_dialog_tick", "_play_tick"} <= called


# ============================================================================ the real window
def _have_display_tools() -> bool:
    import importlib.util

    return have_display_tools() and importlib.util.find_spec("open3d") is not None


needs_x = pytest.mark.skipif(not _have_display_tools(), reason="needs Xvfb, xdotool and imagemagick")


@pytest.fixture(scope="module")
def _xserver():
    """The module's Xvfb (started by the first window test); stopped at the module's end."""
    server = {"proc": None, "display": None}
    yield server
    if server["proc"] is not None:
        server["proc"].terminate()
        server["proc"].wait(10)


@pytest.fixture
def xvfb(_xserver):
    """A display for one window test: the module's Xvfb, started again if it has died or stopped taking
    clients (seen once in a fresh-clone run: an editor then found no display and ran windowless)."""
    from gui.xdisplay import reachable

    proc = _xserver["proc"]
    if proc is None or proc.poll() is not None or reachable(_xserver["display"], patience_s=5.0) is False:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(10)
        started = start_xvfb()
        if started is None:
            pytest.skip("Xvfb did not start")
        _xserver["proc"], _xserver["display"] = started
    return _xserver["display"]


@pytest.fixture
def windows():
    """Editors started by a test; any still running at its end (a failed test) are killed."""
    started = []
    yield started
    for w in started:
        w.kill()


def world_to_window(win: Window, cam: Camera, pts) -> list:
    vx, vy = win.layout["view"][:2]
    px = project(cam, np.c_[np.asarray(pts, float), np.zeros(len(pts))])
    return [(int(round(vx + u)), int(round(vy + v))) for u, v in px]


def polyline_through(targets, steps=5):
    t = np.asarray(targets, float)
    out = [t[0]]
    for a, b in zip(t[:-1], t[1:]):
        out += [a + (b - a) * s for s in np.linspace(0, 1, steps + 1)[1:]]
    return np.array(out)


def changed(a, b, cam, win, box, threshold=40) -> float:
    """Fraction of the pixels inside a world box (x0, y0, x1, y1) that differ between two shots."""
    (x0, y0), (x1, y1) = world_to_window(win, cam, [box[:2], box[2:]])
    sub = np.abs(a[y1:y0, x0:x1].astype(int) - b[y1:y0, x0:x1].astype(int)).sum(-1)
    return float((sub > threshold).mean())


def keep(shots: dict) -> None:
    if os.environ.get("LIQUIDCTL_GUI_DOCS"):
        for name, path in shots.items():                     # 256 colours: a fifth of the bytes
            subprocess.run(["convert", str(path), "-colors", "256", f"PNG8:{ROOT / 'docs' / f'gui_{name}.png'}"],
                           check=True)


@needs_x
def test_window_stroke_drag_undo_accept_and_close(tank, tmp_path, xvfb, windows):
    session = tmp_path / "session.json"
    win = Window(xvfb, [tank, "--session", session], tmp_path)
    windows.append(win)
    _, _, vw, vh = win.layout["view"]
    cam = default_camera(2, (1.0, 1.0), vw, vh)                   # the editor opens on this view
    view = win.wait("view", new=False)
    assert np.allclose(view["camera"]["eye"], cam.eye, atol=1e-5) and view["camera"]["width"] == vw
    win.key("End")
    loaded = win.wait("frame_loaded", lambda e: e["frame"] == 2)
    tools = win.wait("tools", lambda e: e["dim"] == 2, new=False)
    assert "patch" not in tools["offered"] and "free_surface" in tools["offered"]   # no mesh patches in 2D
    shots = {}
    bg = np.round(np.asarray(BACKGROUND_RGB) * 255)
    (x0, y0), (x1, y1) = world_to_window(win, cam, [(0.05, 0.02), (0.25, 0.1)])
    before = win.shot(tmp_path / "before.png", after=loaded)       # once the loaded frame is on the screen
    assert (np.abs(before[y1:y0, x0:x1] - bg).sum(-1) > 60).mean() > 0.9, "no liquid where the tank's bottom is"

    # S, a stroke above the surface (y ≈ 0.40), Enter → a solved edit; Ctrl+S writes it
    targets = [[0.3, 0.5], [0.5, 0.57], [0.7, 0.5]]
    win.key("s")
    expected = polyline_through(targets)
    win.drag(world_to_window(win, cam, expected))
    done = win.wait("stroke_done")
    assert done["ok"] and done["kind"] == "stroke"
    win.key("Return")
    first = win.wait("preview")
    solved = win.wait("solved")
    assert solved["ok"], solved
    stroked = win.shot(tmp_path / "stroke.png")
    shots["stroke"] = tmp_path / "stroke.png"
    win.key("ctrl+s")
    win.wait("saved")
    edit = json.loads(session.read_text())["edits"][0]
    assert edit["kind"] == "stroke" and edit["target"] == "free_surface" and edit["frame"] == 2
    assert edit["solution"]["theta"] and edit["solution"]["report"]["objective_after"] < \
        edit["solution"]["report"]["objective_before"]
    pts = np.asarray(edit["points"])
    px_m = 1.0 / cam.focal_px * np.linalg.norm(np.subtract(cam.eye, cam.target))   # metres per pixel
    seg = [(a, b) for a, b in zip(expected[:-1], expected[1:])]

    def dist(p):
        return min(np.linalg.norm(p - (a + np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1) * (b - a)))
                   for a, b in seg)
    assert max(dist(p) for p in pts) < 1.5 * px_m                     # every point where the mouse went
    assert np.linalg.norm(pts[0] - targets[0]) < 1.5 * px_m and np.linalg.norm(pts[-1] - targets[-1]) < 1.5 * px_m
    # the screenshot: the surface rose under the stroke, the air far above and the deep liquid did not change
    under = changed(before, stroked, cam, win, (0.4, 0.42, 0.6, 0.49))
    far = changed(before, stroked, cam, win, (0.05, 0.85, 0.95, 0.97))
    deep = changed(before, stroked, cam, win, (0.05, 0.02, 0.25, 0.1), threshold=120)
    print(f"\nstroke: changed under {under:.2f}, far above {far:.3f}, deep {deep:.3f}")
    assert under > 0.3 and far < 0.01 and deep < 0.2

    # A: blend + re-simulate into a new sequence; the session autosaves
    win.key("a")
    acc = win.wait("accepted")
    win.wait("autosaved")
    out = Path(acc["sequence"])
    assert Sequence.open(out).manifest["parent"] == str(tank.resolve())
    assert json.loads(session.read_text())["edits"][0]["solution"]["theta"] == edit["solution"]["theta"]
    # the window goes on to the new sequence: its frame is read (on the loader thread) and shown
    shown = win.wait("frame_loaded", lambda e: e["sequence"] == acc["sequence"] and e["frame"] == 2, new=False)
    accepted = win.shot(tmp_path / "accepted.png", after=max(shown, win.last, key=lambda e: e["rev"]))
    shots["accepted"] = tmp_path / "accepted.png"
    win.key("g")
    assert win.wait("toggled", lambda e: e["name"] == "ghost")["value"]
    win.shot(tmp_path / "ghost.png")
    shots["ghost"] = tmp_path / "ghost.png"
    win.key("g")
    assert not win.wait("toggled", lambda e: e["name"] == "ghost")["value"]

    # D: drag liquid up; Ctrl+Z restores the frame; Ctrl+Z again undoes the accepted edit; redo
    win.key("d")
    win.drag(world_to_window(win, cam, polyline_through([[0.5, 0.3], [0.5, 0.5]], 4)))
    assert win.wait("stroke_done")["kind"] == "drag"
    assert win.wait("solved")["ok"]
    dragged = win.shot(tmp_path / "drag.png")
    shots["drag"] = tmp_path / "drag.png"
    win.key("ctrl+z")
    win.wait("undo")
    undone = win.shot()
    moved = changed(accepted, dragged, cam, win, (0.35, 0.3, 0.65, 0.55))
    back = changed(accepted, undone, cam, win, (0.0, 0.0, 1.0, 1.0))
    print(f"drag: changed {moved:.2f}; after Ctrl+Z {back:.4f} of the view differs from before the drag")
    assert moved > 0.05 and back < 0.005
    win.key("ctrl+z")
    win.wait("undo")
    assert changed(before, win.shot(), cam, win, (0.0, 0.0, 1.0, 1.0)) < 0.005
    win.key("ctrl+shift+z")
    win.wait("redo")
    assert changed(accepted, win.shot(), cam, win, (0.0, 0.0, 1.0, 1.0)) < 0.005

    # D on frame 1, before the accepted stroke's frame: A applies the session again on the root (the stroke,
    # whose frame the drag re-simulates, is solved again there)
    win.key("Left")
    win.wait("frame_loaded", lambda e: e["frame"] == 1)
    win.key("d")
    win.drag(world_to_window(win, cam, polyline_through([[0.5, 0.3], [0.5, 0.45]], 4)))
    assert win.wait("stroke_done")["kind"] == "drag"
    assert win.wait("solved")["ok"]
    win.key("a")
    acc2 = win.wait("accepted")
    win.wait("autosaved")
    assert acc2["report"]["reapplied"] == [{"frame": 2, "resolved_on_new_frames": True}], acc2["report"]
    assert [e["frame"] for e in json.loads(session.read_text())["edits"]] == [2, 1]      # the history's order
    assert Sequence.open(acc2["sequence"]).manifest["parent"] == str(tank.resolve())

    # the saved session replays with `liquidctl edit` to the very frames the window accepted
    from liquidctl.cli import main as cli

    assert cli(["edit", str(tank), str(session), "--out", str(tmp_path / "replayed")]) == 0
    for k in range(3):
        assert np.array_equal(Sequence.open(tmp_path / "replayed").read_frame(k)["x"],
                              Sequence.open(acc2["sequence"]).read_frame(k)["x"])

    # playback: a few frames shown, then paused
    win.key("space")
    assert win.wait("play")["playing"]
    for _ in range(4):
        win.wait("play_frame")
    win.key("space")
    assert not win.wait("play")["playing"]
    plays = [e["interval_ms"] for e in win.events() if e["event"] == "play_frame"]

    # resizing keeps the layout: view, side panel and timeline tile the window
    win.xdo("windowsize", win.wid, "1000", "640")
    lay = win.wait("layout", lambda e: e["window"][2] == 1000)
    x, _, w, h = lay["window"]
    v, p, b = lay["view"], lay["panel"], lay["bar"]
    assert v[0] == x and v[2] + p[2] == w and p[0] == v[0] + v[2] and v[3] + b[3] == h and b[1] == v[1] + v[3]
    assert min(v[2], v[3], p[2], b[3]) > 50

    # closing while a solve runs exits cleanly
    win.key("s")
    cam = Camera(**win.wait("view", lambda e: e["frame"][2] == v[2], new=False)["camera"])
    win.layout = lay
    win.drag(world_to_window(win, cam, polyline_through([[0.2, 0.55], [0.45, 0.6]], 4)))
    win.key("ctrl+q")                                              # the solve starts on release
    assert win.close() == 0
    err = win.err_path.read_text()
    assert "Traceback" not in err and "Fatal" not in err and "Segmentation" not in err
    evs = win.events()
    closing = [e for e in evs if e["event"] == "closing"][-1]
    summary = [e for e in evs if e["event"] == "summary"][-1]
    assert summary["workers_stopped"] and evs[-1]["event"] == "exit"
    if not closing["solving"]:
        import warnings

        warnings.warn("the solve had already finished when the window closed", stacklevel=1)

    keep(shots)
    st = summary["stalls"]
    print(f"mouse release -> first preview drawn: {first['since_release_ms']:.0f} ms "
          f"(solve {solved['report']['solve_ms']:.0f} ms, {solved['report']['iterations']} iterations, "
          f"{first['points']} preview particles); release -> full frame warped: {solved['since_release_ms']:.0f} ms")
    if plays:
        print(f"playback: {len(plays)} frames, frame time median {np.median(plays):.0f} ms, max {max(plays):.0f} ms")
    print(f"longest UI stall while a solve/accept ran: {st['max_busy_ms']:.0f} ms "
          f"({st['count_over_100ms_busy']} ticks over 100 ms of {st['busy_ticks']}); "
          f"longest main-thread callback {st.get('max_callback_ms', 0):.0f} ms; "
          f"shutdown with a solve running {summary['shutdown_ms']:.0f} ms")


@needs_x
def test_window_simulates_a_scene_first(tmp_path, xvfb, windows):
    scene = tmp_path / "tiny.toml"
    scene.write_text((ROOT / "sim" / "scenes" / "tank2d.toml").read_text()
                     .replace("resolution = 32", "resolution = 16").replace("frames = 60", "frames = 3"))
    win = Window(xvfb, [scene], tmp_path, "scene")
    windows.append(win)
    started = win.wait("simulate_started", new=False)
    assert win.wait("status", lambda e: "Simulating" in e["text"], new=False)
    done = win.wait("simulated")
    out = Path(started["out"])
    assert Sequence.open(out, require_complete=True).frames_written == 3
    assert out.parent == Path(win.wait("started", new=False)["work_dir"])      # never the user's files
    win.close_button()                                                         # the window manager's close
    assert win.close() == 0
    print(f"\nsimulated in the window: {done['ms']:.0f} ms, longest UI stall meanwhile "
          f"{done['stalls']['max_busy_ms']:.0f} ms")


@needs_x
def test_window_draws_moving_solids_at_each_frames_pose(tmp_path, xvfb, windows):
    """A box translating at 0.3 m/s (issue 10): the window draws it where it is in the frame shown — at
    frame 6 (0.2 s) 0.06 m right of frame 0's (2D solids are drawn cell by cell, 1/32 m here)."""
    from sim.scene import parse_scene

    scene = parse_scene({"dim": 2, "size": [1.0, 1.0], "resolution": 32, "fps": 30, "frames": 7,
                         "liquid": [{"box": {"min": [0.0, 0.0], "max": [0.3, 0.3]}}],
                         "solid": [{"box": {"min": [0.5, 0.4], "max": [0.7, 0.6]},
                                    "motion": {"translate": {"velocity": [0.3, 0.0]}}}]}, "moving.toml")
    seq = simulate(scene, tmp_path / "moving")
    win = Window(xvfb, [seq.path], tmp_path, "moving")
    windows.append(win)
    _, _, vw, vh = win.layout["view"]
    cam = default_camera(2, (1.0, 1.0), vw, vh)
    first = win.wait("frame_loaded", lambda e: e["frame"] == 0, new=False)
    at0 = win.shot(tmp_path / "moving0.png", after=first)
    win.key("End")
    at6 = win.shot(tmp_path / "moving6.png", after=win.wait("frame_loaded", lambda e: e["frame"] == 6))
    bg = np.round(np.asarray(BACKGROUND_RGB) * 255)
    (x0, y0), (x1, y1) = world_to_window(win, cam, [(0.505, 0.42), (0.545, 0.58)])
    assert (np.abs(at0[y1:y0, x0:x1] - bg).sum(-1) > 60).mean() > 0.9, "no solid where frame 0 has the box"
    left = changed(at0, at6, cam, win, (0.505, 0.42, 0.545, 0.58))      # the box's left edge moved off
    right = changed(at0, at6, cam, win, (0.715, 0.42, 0.745, 0.58))     # and its right edge on
    middle = changed(at0, at6, cam, win, (0.58, 0.42, 0.68, 0.58))      # inside the box at both poses
    print(f"\nmoving solid: changed at the left edge {left:.2f}, right edge {right:.2f}, middle {middle:.3f}")
    assert left > 0.9 and right > 0.9 and middle < 0.05
    win.key("ctrl+q")
    assert win.close() == 0
    assert "Traceback" not in win.err_path.read_text()


@needs_x
def test_window_velocity_arrow_accept_and_undo(tank, tmp_path, xvfb, windows):
    """V: a region brushed with Shift+drag and an arrow dragged over the liquid of frame 1 become a velocity
    edit (checked on release, drawn as the arrow and its region); A re-simulates the frames after it and
    autosaves the session."""
    session = tmp_path / "session.json"
    win = Window(xvfb, [tank, "--session", session], tmp_path, "velocity")
    windows.append(win)
    _, _, vw, vh = win.layout["view"]
    cam = default_camera(2, (1.0, 1.0), vw, vh)
    win.key("Right")
    loaded = win.wait("frame_loaded", lambda e: e["frame"] == 1)
    before = win.shot(after=loaded)
    win.key("v")
    assert win.wait("tool", lambda e: e["tool"] == "velocity")["ok"]
    # Shift+drag brushes the region first (along the liquid under its surface), then the arrow is drawn
    win.drag(world_to_window(win, cam, polyline_through([[0.35, 0.3], [0.65, 0.3]], 6)), modifier="shift")
    brushed = win.wait("stroke_done")
    assert brushed["ok"] and brushed["kind"] == "velocity" and len(brushed["region_pixels"]) >= 4
    a, b = [0.5, 0.3], [0.6, 0.48]                    # from inside the liquid (its top at y ≈ 0.40) up and right
    win.drag(world_to_window(win, cam, polyline_through([a, b], 4)))
    done = win.wait("stroke_done")
    assert done["ok"] and done["kind"] == "velocity" and done["region_pixels"] == brushed["region_pixels"]
    solved = win.wait("solved")                       # checked on release: the divergence-free change
    rep = solved["report"]
    assert solved["ok"] and rep["achieved_fraction"] > 0.9 and rep["region_particles"] > 0
    assert rep["region_points"] == len(brushed["region_pixels"])
    px_m = 1.0 / cam.focal_px * np.linalg.norm(np.subtract(cam.eye, cam.target))
    assert np.allclose(rep["target"], np.subtract(b, a) * S.ARROW_GAIN, atol=S.ARROW_GAIN * 2 * px_m)
    drawn = win.shot(tmp_path / "velocity.png")
    # the arrow over the air above the surface is drawn; the liquid, not moved at K, looks as it did
    arrow_px = changed(before, drawn, cam, win, (0.56, 0.42, 0.62, 0.49))
    deep = changed(before, drawn, cam, win, (0.05, 0.02, 0.3, 0.1))
    print(f"\nvelocity arrow: changed along the arrow {arrow_px:.2f}, deep liquid {deep:.3f}; "
          f"release -> checked {solved['since_release_ms']:.0f} ms, {rep['rounds']} rounds")
    assert arrow_px > 0.02 and deep < 0.01
    keep({"velocity": tmp_path / "velocity.png"})

    win.key("a")
    acc = win.wait("accepted")
    win.wait("autosaved")
    edit = json.loads(session.read_text())["edits"][0]
    assert edit["kind"] == "velocity" and edit["frame"] == 1 and "solution" not in edit
    assert set(edit) <= {"frame", "kind", "region", "velocity", "params"}
    assert set(edit.get("params", {})) <= set(S.VELOCITY_PARAMS)
    assert edit["velocity"] == pytest.approx(rep["target"]) and len(edit["region"]) == rep["region_points"]
    out, parent = Sequence.open(acc["sequence"]), Sequence.open(tank)
    assert np.array_equal(out.read_frame(1)["x"], parent.read_frame(1)["x"])       # positions at K kept
    moved = np.abs(out.read_frame(2)["x"] - parent.read_frame(2)["x"]).max() / act.project(tank).model.grid.dx
    print(f"accepted: frame 2 up to {moved:.2f} cells from the parent, {acc['ms']:.0f} ms")
    assert moved > 0.1
    win.key("ctrl+z")
    assert win.wait("undo")["ok"]
    win.key("ctrl+q")
    assert win.close() == 0
    err = win.err_path.read_text()
    assert "Traceback" not in err and "Fatal" not in err


def assert_strip(win, path, after, what) -> None:
    """The timeline strip on the screen once the state of trace event ``after`` is drawn is gui.timeline's
    image of ``what`` (frames, stale_from, accepted keyframes, pending keyframe), pixel for pixel along its
    middle row. The strip follows the slider a draw after a layout, in a revision of its own."""
    from gui import timeline as T

    img = win.shot(path, after=after)
    moved = win.strip
    if moved["rev"] > after["rev"]:
        img = win.shot(path, after=moved)
    x, y, w, h = moved["frame"]
    shown = img[y + h // 2, x:x + w].astype(int)
    want = T.strip(what, w, 1)[0].astype(int)
    bad = np.flatnonzero(np.abs(shown - want).max(-1) > 3)
    assert len(bad) == 0, f"strip columns {bad[:5]}… show {shown[bad[:3]].tolist()}, not {want[bad[:3]].tolist()}"


@needs_x
def test_window_edits_while_it_simulates(tmp_path, xvfb, windows):
    """``liquidctl gui SCENE``: while the scene simulates, a drag on frame K of the frames written is solved
    and accepted; the accept stops the simulation (its sequence stays valid, W frames), writes the edit's
    frames up to K, and the simulation resumes on the edited sequence from K to the scene's last frame.
    The simulation is held at W frames (the trace's ``.sim-hold`` file) so that it is still running
    whatever the machine's speed."""
    F, W, K = 14, 6, 3
    scene = tmp_path / "tiny.toml"
    scene.write_text((ROOT / "sim" / "scenes" / "tank2d.toml").read_text()
                     .replace("resolution = 32", "resolution = 16").replace("frames = 60", f"frames = {F}"))
    session = tmp_path / "session.json"
    (tmp_path / "simulating.trace.jsonl.sim-hold").write_text(str(W))
    win = Window(xvfb, [scene, "--session", session], tmp_path, "simulating")
    windows.append(win)
    root = Path(win.wait("simulate_started", new=False)["out"])
    win.wait("simulate_held", lambda e: e["frames"] == W, new=False)
    _, _, vw, vh = win.layout["view"]
    cam = default_camera(2, (1.0, 1.0), vw, vh)
    win.key("Home", *["Right"] * K)
    win.wait("frame_loaded", lambda e: e["frame"] == K and e["sequence"] == str(root), new=False)
    win.key("d")
    win.drag(world_to_window(win, cam, polyline_through([[0.5, 0.3], [0.5, 0.5]], 4)))
    done = win.wait("stroke_done")
    assert done["ok"] and done["kind"] == "drag", done
    assert win.wait("solved")["ok"]
    accept_hold = tmp_path / "simulating.trace.jsonl.accept-hold"   # the accept waits while it exists
    accept_hold.touch()
    win.key("a")
    started = win.wait("accept_started")
    assert started["simulating"] and started["frame"] == K and started["stale_from"] == K + 1
    assert started["until"] == K + 1                               # the frames after K: the simulation's
    # the timeline's strip while the accept runs: frames after K stale, K the edit in progress
    assert_strip(win, tmp_path / "accepting.png", win.wait("accept_held"), (W, K + 1, (), K))
    accept_hold.unlink()
    (tmp_path / "simulating.trace.jsonl.sim-hold").unlink()        # the resumed simulation runs to the end
    stopped = win.wait("simulate_stopped", lambda e: e["out"] == str(root), new=False)
    acc = win.wait("accepted")
    out = Path(acc["sequence"])
    assert acc["frames"] == K + 1 and acc["report"]["changed_frames"] == [1, K]
    resumed = win.wait("simulate_started", lambda e: e["resume"] and e["out"] == str(out))
    assert resumed["start"] == K + 1
    end = win.wait("simulated", lambda e: e["out"] == str(out))
    assert_strip(win, tmp_path / "simulated.png", end, (F, None, (K,), None))         # K accepted
    win.key("ctrl+q")
    assert win.close() == 0
    err = win.err_path.read_text()
    assert "Traceback" not in err and "Fatal" not in err

    parent, edited = Sequence.open(root), Sequence.open(out, require_complete=True)
    assert parent.frames_written == W and not parent.manifest["complete"]      # stopped cleanly at the hold
    assert edited.frames_written == F and edited.manifest["parent"] == str(root.resolve())
    edit = json.loads(session.read_text())["edits"][0]
    assert edit["kind"] == "drag" and edit["frame"] == K
    # frame 0 is before the edit's window (w = 50 reaches it: frames 1 … K-1 are blended), frame K moved up
    assert np.array_equal(edited.read_frame(0)["x"], parent.read_frame(0)["x"])
    dx = act.project(root).model.grid.dx
    lift = np.abs(edited.read_frame(K)["x"] - parent.read_frame(K)["x"]).max() / dx
    assert lift > 0.5
    # the same frames as `liquidctl edit` of the saved edit on the stopped sequence, then resumed
    act.accept(str(root), edit, None, tmp_path / "ref", "full")
    act.simulate_scene(load_scene(str(scene)), tmp_path / "ref", resume=True)
    ref = Sequence.open(tmp_path / "ref", require_complete=True)
    for k in range(F):
        assert np.array_equal(edited.read_frame(k)["x"], ref.read_frame(k)["x"]), k
    print(f"\nedit while simulating: frame {K} lifted up to {lift:.1f} cells; accept {acc['ms']:.0f} ms "
          f"(simulation stopped at {W} frames, {stopped['ms']:.0f} ms run), resumed {F - K - 1} frames in "
          f"{end['ms']:.0f} ms; longest UI stall {end['stalls']['max_busy_ms']:.0f} ms")


def test_bad_targets_exit_2_with_one_line(tmp_path, tank):
    for target in (tmp_path, tmp_path / "nope.toml", "no-such-scene", tank):      # the last: no display
        r = subprocess.run([PY, "-m", "gui", str(target)], check=False, cwd=ROOT, capture_output=True,
                           text=True, env=dict(os.environ, DISPLAY=""), timeout=120)
        assert r.returncode == 2, r.stderr
        lines = [ln for ln in r.stderr.splitlines() if ln.startswith("liquidctl gui: error")]
        assert len(lines) == 1 and "Traceback" not in r.stderr
    # a display that no X server serves: one line, not a windowless editor waiting for ever
    r = subprocess.run([PY, "-m", "gui", str(tank)], check=False, cwd=ROOT, capture_output=True, text=True,
                       env=dict(os.environ, DISPLAY=":4093"), timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("liquidctl gui: error")]
    assert r.returncode == 2 and len(lines) == 1 and "cannot open the display" in lines[0], r.stderr


def _dome_obj(path: Path, width=0.3, height=0.12, n=7) -> Path:
    """A dome mesh in metres (footprint width × width, ``height`` tall), centred on the origin."""
    s = np.linspace(-1, 1, n)
    X, Z = np.meshgrid(s, s, indexing="ij")
    Y = np.cos(np.pi / 2 * np.clip(np.hypot(X, Z), 0, 1)) ** 2
    V = np.stack([X * width / 2, Y * height, Z * width / 2], -1).reshape(-1, 3)
    F = [[i * n + j, (i + 1) * n + j, i * n + j + 1] for i in range(n - 1) for j in range(n - 1)] + \
        [[i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1] for i in range(n - 1) for j in range(n - 1)]
    path.write_text("".join(f"v {a:.6f} {b:.6f} {c:.6f}\n" for a, b, c in V)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in F))
    return path


def test_patch_placement_state():
    V = np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0], [0, 0, 4]], float)
    pl = S.Placement("/m.obj", V, np.array([[0, 1, 2], [0, 2, 3]]), np.array([0.5, 0.4, 0.5]), scale=0.1)
    w = pl.world()
    assert np.allclose(0.5 * (w.min(0) + w.max(0)), [0.5, 0.4, 0.5])           # the box centre goes to position
    assert np.allclose(np.ptp(w, axis=0), [0.2, 0.1, 0.4])
    T = pl.transform()
    assert np.allclose(np.c_[V, np.ones(4)] @ T.T, np.c_[w, np.ones(4)])
    R = S.rotation_from_euler([10, -35, 60])
    assert np.allclose(R @ R.T, np.eye(3)) and np.allclose(S.euler_from_rotation(R), [10, -35, 60])
    assert np.allclose(S.axis_rotation([0, 0, 1], 90) @ [1, 0, 0], [0, 1, 0])
    assert S.fit_scale(V * 0.05, (1, 1, 1), 0.05) == 1.0                      # already in scene metres
    assert np.isclose(np.linalg.norm(np.ptp(V, axis=0)) * S.fit_scale(V, (1, 1, 1), 0.05), 0.25)
    # the panel fields: rotation and position edits keep the other fields; bad values are refused
    st = S.EditorState(root="/seq", dim=3, size=(1.0, 1.0, 1.0), n_frames=2)
    assert S.begin_patch(st, pl, None) and S.patch_edit(st) is st.edit and st.edit.kind == "patch"
    rev = st.edit.revision
    assert S.set_patch_field(st, "rz", 30) and np.isclose(pl.fields()["rz"], 30) and st.edit.revision == rev + 1
    assert S.set_patch_field(st, "y", 0.55) and np.isclose(pl.position[1], 0.55) and np.isclose(pl.fields()["rz"], 30)
    assert not S.set_patch_field(st, "scale", -1) and pl.scale == 0.1
    assert not S.set_patch_field(st, "x", "left") and "not a number" in st.status
    obj = act.edit_object(st.edit, st.size)
    assert obj["kind"] == "patch" and np.allclose(obj["transform"], pl.transform(), atol=1e-8)
    st2 = S.EditorState(root="/seq", dim=2, size=(1.0, 1.0), n_frames=2)
    assert not S.begin_patch(st2, pl, None) and "3D" in st2.status
    assert not S.set_tool(st2, "patch") and st2.tool == "camera"


@needs_x
def test_window_patch_tool_and_open_dialog(tmp_path, xvfb, windows):
    seq = tmp_path / "t3"
    simulate(load_scene("tank3d").with_resolution(16).with_frames(3), seq)
    dome = _dome_obj(tmp_path / "dome.obj")
    (tmp_path / "junk.obj").write_text("not a mesh\n")
    session = tmp_path / "s.json"
    win = Window(xvfb, [seq, "--session", session], tmp_path, "patch")
    windows.append(win)
    win.wait("view", new=False)
    win.key("End")
    win.wait("frame_loaded", lambda e: e["frame"] == 2)
    before = win.shot(tmp_path / "p_before.png")

    def dialog_open(name):
        """Click into the dialog's (empty) path field, type ``name`` (relative to the sequence's folder),
        press Enter."""
        x, y, w, h = win.wait("dialog")["text"]
        win.click(x + w // 2, y + h // 2)
        win.type(name)
        win.press("Return")
        return win.wait("dialog_done")

    # Esc closes the dialog, and with no dialog it does not close the window (it cancels a job)
    win.key("p")
    win.wait("dialog")
    win.key("Escape")
    win.wait("dialog_closed")
    win.key("Escape")
    win.wait("key", lambda e: e["key"] == "ESCAPE" and e["dialog"] is None)
    assert win.wait("close_request")["escape"]                  # Open3D asks to close on Esc; it was the key
    assert win.proc.poll() is None and not [e for e in win.events() if e["event"] == "closing"]
    # P with a file that is not a mesh: a message, nothing changes
    win.key("p")
    assert dialog_open("junk.obj")["path"].endswith("junk.obj")
    assert "cannot read it as a mesh" in win.wait("status", lambda e: "Patch not loaded" in e["text"])["text"]
    # P, dome.obj: placed on the surface under the view's centre, solved
    win.key("p")
    dialog_open("dome.obj")
    loaded = win.wait("patch_loaded")
    assert loaded["path"] == str(dome.resolve()) and loaded["scale"] == 1.0
    assert abs(loaded["position"][1] - 0.4) < 2 / 16                          # the tank's surface, y = 0.4 m
    first = win.wait("solved")
    assert first["ok"], first
    # drag moves it up in the view plane; Shift+drag turns it; each re-solves
    view = win.wait("view", new=False)
    cam = Camera(**view["camera"])
    vx, vy = win.layout["view"][:2]
    u, v = project(cam, np.array([loaded["position"]]))[0]
    start = (int(vx + u), int(vy + v))
    win.drag([start] + [(start[0], start[1] - k) for k in range(5, 31, 5)])
    moved = win.wait("patch_placed", lambda e: e["how"] == "move")
    dy = np.asarray(moved["transform"])[1, 3] - np.asarray(loaded["transform"])[1, 3]
    px_m = np.linalg.norm(np.subtract(cam.eye, loaded["position"])) / cam.focal_px
    assert 20 * px_m < dy < 40 * px_m, (dy, px_m)                             # ~30 pixels up, in metres
    assert win.wait("solved", lambda e: e["revision"] == moved["revision"])["ok"]
    win.drag([start] + [(start[0] + k, start[1]) for k in range(10, 61, 10)], modifier="shift")
    turned = win.wait("patch_placed", lambda e: e["how"] == "rotate")
    R = np.asarray(turned["transform"])[:3, :3]
    assert not np.allclose(R, np.eye(3), atol=0.1) and np.allclose(R @ R.T, np.eye(3), atol=1e-6)
    solved = win.wait("solved", lambda e: e["revision"] == turned["revision"])
    assert solved["ok"]
    shot = win.shot(tmp_path / "patch.png")
    vx, vy, vw, vh = win.layout["view"]
    diff = np.abs(shot.astype(int) - before.astype(int)).sum(-1) > 40
    rows, cols = np.nonzero(diff[vy:vy + vh, vx:vx + vw])
    print(f"\npatch: {loaded['vertices']} file vertices; solve after load {first['report']['solve_ms']:.0f} ms, "
          f"after the turn {solved['report']['solve_ms']:.0f} ms; changed pixels {len(rows)}")
    assert len(rows) > 200 and abs(np.median(cols) - (start[0] - vx)) < 0.25 * vw      # around the patch
    # Ctrl+S: the session holds the patch as placed; liquidctl edit replays it to the same keyframe
    win.key("ctrl+s")
    win.wait("saved")
    edit = json.loads(session.read_text())["edits"][0]
    assert edit["kind"] == "patch" and edit["mesh"] == str(dome.resolve())
    assert np.allclose(edit["transform"], turned["transform"], atol=1e-8) and edit["solution"]["theta"]
    win.key("a")
    acc = win.wait("accepted")
    from liquidctl.cli import main as cli

    assert cli(["edit", str(seq), str(session), "--out", str(tmp_path / "replayed")]) == 0
    assert np.array_equal(Sequence.open(tmp_path / "replayed").read_frame(2)["x"],
                          Sequence.open(acc["sequence"]).read_frame(2)["x"])
    # Ctrl+O: a missing file is refused; the saved session replays into the window
    win.key("ctrl+o")
    dialog_open("nothere.json")
    assert "no such file" in win.wait("status", lambda e: "Not opened" in e["text"])["text"]
    win.key("ctrl+o")
    dialog_open("s.json")
    assert win.wait("busy_ended", lambda e: e["why"] == "replayed")
    keep({"patch": tmp_path / "patch.png"})
    win.key("ctrl+q")
    assert win.close() == 0
    assert "Traceback" not in win.err_path.read_text()


def test_display_check_keeps_asking_for_its_patience():
    """The editor asks for its display for a while before saying it is not there (a starved Xvfb can
    refuse a connection for a moment): an unserved display is False only after the patience."""
    from gui.xdisplay import reachable

    t0 = time.monotonic()
    got = reachable(":4093", patience_s=0.4)
    if got is None:
        pytest.skip("no libX11 to ask")
    assert got is False and time.monotonic() - t0 >= 0.4
