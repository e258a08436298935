"""The editor's velocity arrow (tool V) and restore control (issue 13 §1, §3), without a window.

The window's own velocity test is in tests/test_gui.py (it drags the arrow with xdotool); here the
state and the actions behind it are driven directly: the arrow becomes a session ``velocity`` edit
with only the params that kind takes, its check computes the divergence-free change, and accepting
it is ``liquidctl edit`` of the saved session, frame for frame.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from gui import actions as act
from gui import state as S
from liquidctl.camera import default_camera, project
from liquidctl.simulate import simulate
from sim.scene import load_scene
from sim.sequence import Sequence


@pytest.fixture(scope="module")
def tank(tmp_path_factory, one_thread):
    out = tmp_path_factory.mktemp("gvel") / "tank"
    simulate(load_scene("tank2d").with_resolution(24).with_frames(4), out)
    return out


def loaded(tank) -> S.EditorState:
    p = act.project(tank)
    st = S.EditorState(work_dir=str(tank.parent))
    S.load_sequence(st, str(tank), p.dim, p.size, p.seq.frames_written, 30.0, True)
    return st


def arrow(st, cam, a, b, tool="velocity", steps=4):
    """Drag from world point a to b (2D) as the mouse does: pixels through ``project``, points through the GUI."""
    S.set_tool(st, tool)
    w = np.linspace(a, b, steps + 1)
    px = project(cam, np.c_[w, np.zeros(len(w))])
    pts = act.pixels_to_world(cam, px, st.dim, st.size)
    assert S.begin_edit(st, px[0], pts[0], cam.to_json())
    for p, q in zip(px[1:], pts[1:]):
        S.extend_edit(st, p, q)
    return S.finish_edit(st)


def test_params_are_filtered_by_edit_kind():
    params = {**S.default_params(), "radius": 4.0, "restore": 2, "f0": 0.8, "window": 30}
    assert S.param_overrides(params, 5, "velocity") == {"radius": 4.0, "restore": 2}
    assert S.param_overrides(params, 5, "stroke") == {"restore": 2, "f0": 0.8, "window": 5}
    assert S.param_overrides(params, 5, "drag") == S.param_overrides(params, 5, "patch")
    assert "radius" not in S.param_overrides(params, 5, "drag")
    assert S.param_overrides(S.default_params(), 5, "velocity") == {}
    assert [t for t, k in S.TOOLS.items() if k == "V"] == ["velocity"] and len(set(S.TOOLS.values())) == len(S.TOOLS)


def test_velocity_arrow_becomes_a_session_edit_checked_and_accepted(tank, tmp_path):
    st = loaded(tank)
    st.frame = 1
    p = act.project(tank)
    cam = default_camera(2, st.size, 400, 300)
    # too short: dropped with a message, nothing left behind
    S.set_tool(st, "velocity")
    assert S.begin_edit(st, (50, 50), (0.2, 0.2), cam.to_json())
    assert not S.finish_edit(st) and st.edit is None and "Velocity arrow too short" in st.status
    S.set_param(st, "f0", 0.8)                                   # a solve param: not on a velocity edit
    S.set_param(st, "radius", 4.0)
    a, b = np.array([0.5, 0.3]), np.array([0.6, 0.45])           # from inside the liquid (top at y = 0.4)
    assert arrow(st, cam, a, b) and st.edit.kind == "velocity" and st.edit.target is None
    e = st.edit
    x, v = p.frame_xv(1)
    prep = act.prepare(p.model, x, v=v)
    fin = act.finalize_edit(e, p.model, prep.frame, st.n_frames, fps=30.0)
    obj = fin.obj
    assert set(obj) == {"frame", "kind", "region", "velocity", "params"} and obj["params"] == {"radius": 4.0}
    px_m = 1.0 / cam.focal_px * np.linalg.norm(np.subtract(cam.eye, cam.target))    # metres per pixel
    assert np.allclose(obj["region"], [a], atol=px_m)
    # the target is the world arrow times the gain: (b − a)·5 = (0.5, 0.75) m/s
    assert np.allclose(obj["velocity"], (b - a) * S.ARROW_GAIN, atol=S.ARROW_GAIN * 2 * px_m)
    assert np.allclose(fin.arrow[1] - fin.arrow[0], np.asarray(obj["velocity"]) / S.ARROW_GAIN, atol=1e-6)
    out = act.solve(p.model, prep, fin)
    rep = out.report
    print(f"\nvelocity check: {S.describe_report(rep)}")
    assert out.x is None and rep["achieved_fraction"] > 0.95 and rep["region_particles"] > 0
    assert rep["target"] == pytest.approx(obj["velocity"])
    S.solve_finished(st, e.id, e.revision, out.solution, rep, None, out.lifted, out.obj)
    assert e.solved and "solution" not in e.session_edit and "% reached" in st.status
    # restore: an accept-time parameter, set after the check: no new check, the session JSON takes it
    rev = e.revision
    assert not S.set_param(st, "restore", 1) and e.revision == rev and e.solved
    assert e.session_edit["params"] == {"radius": 4.0, "restore": 1}
    # a solve param changed now is not the velocity edit's: nothing to redo
    assert not S.set_param(st, "w_r", 0.2) and e.revision == rev
    assert S.set_param(st, "radius", 3.5) and e.revision == rev + 1 and not e.solved
    S.set_param(st, "restore", 2)
    fin = act.finalize_edit(e, p.model, prep.frame, st.n_frames, fps=30.0)       # what the solve job sees
    S.set_param(st, "restore", 1)                                                # changed while it runs
    out = act.solve(p.model, prep, fin)
    assert fin.obj["params"] == {"radius": 3.5, "restore": 2}
    S.solve_finished(st, e.id, e.revision, out.solution, out.report, None, out.lifted, out.obj)
    assert e.solved and e.session_edit["params"] == {"radius": 3.5, "restore": 1}

    session = act.save_session(tmp_path / "s.json", S.session_edits(st), p.model, st.n_frames)
    saved = json.loads(session.read_text())["edits"]
    assert saved == [e.session_edit]
    edit = act.check_edit(e.session_edit, p.model, st.n_frames)
    assert act.progress_total(edit, st.n_frames, "full") == 1 + 1              # restore 1 frame, then the edit
    assert act.progress_total(act.check_edit(dict(e.session_edit, params={}), p.model, 4), 4, "full") == 2 + 1
    assert S.can_accept(st)
    S.accept_started(st, 2)
    acc_obj, acc_rep = act.accept(str(tank), e.session_edit, st.n_frames, tmp_path / "acc", "full")
    S.accept_finished(st, S.AcceptedEdit(acc_obj, str(tmp_path / "acc"), acc_rep))
    assert acc_rep["kind"] == "velocity" and acc_rep["changed_frames"][0] == 1
    print(f"velocity edit accepted with restore 1: {acc_rep['restore']}")
    assert acc_rep["restore"]["frames"] == 1                      # the CLI's restore path ran
    parent, new = Sequence.open(tank), Sequence.open(tmp_path / "acc")
    assert np.array_equal(new.read_frame(0)["x"], parent.read_frame(0)["x"])    # before K: the parent's
    assert np.array_equal(new.read_frame(1)["x"], parent.read_frame(1)["x"])    # at K: positions kept
    assert not np.array_equal(new.read_frame(1)["v"], parent.read_frame(1)["v"])
    # without restore the same arrow changes the frames after K for good
    _, rep0 = act.accept(str(tank), dict(e.session_edit, params={"radius": 3.5}),
                         st.n_frames, tmp_path / "acc0", "full")
    free = Sequence.open(tmp_path / "acc0")
    h = p.model.grid.dx
    moved = [np.abs(free.read_frame(k)["x"] - parent.read_frame(k)["x"]).max() / h for k in (2, 3)]
    back = [np.abs(new.read_frame(k)["x"] - parent.read_frame(k)["x"]).max() / h for k in (2, 3)]
    print(f"frames 2, 3 off the parent (cells, max): restore 0 {moved[0]:.2f}, {moved[1]:.2f}; "
          f"restore 1 {back[0]:.2f}, {back[1]:.2f}")
    assert "restore" not in rep0 and min(moved) > 0.1 and max(back) < min(moved)
    # replaying the saved session with `liquidctl edit` writes the very frames the editor accepted
    from liquidctl.cli import main as cli

    assert cli(["edit", str(tank), str(session), "--out", str(tmp_path / "replayed")]) == 0
    for k in range(4):
        assert np.array_equal(Sequence.open(tmp_path / "replayed").read_frame(k)["x"], new.read_frame(k)["x"])
    # undo switches back to the parent sequence, redo forward again
    assert st.sequence == str(tmp_path / "acc") and S.undo(st) and st.sequence == str(tank)
    assert S.redo(st) and st.sequence == str(tmp_path / "acc")


def test_velocity_region_without_liquid_is_refused(tank):
    st = loaded(tank)
    p = act.project(tank)
    cam = default_camera(2, st.size, 400, 300)
    assert arrow(st, cam, [0.5, 0.8], [0.6, 0.9])                # in the air above the tank
    x, v = p.frame_xv(0)
    prep = act.prepare(p.model, x, v=v)
    fin = act.finalize_edit(st.edit, p.model, prep.frame, st.n_frames)
    with pytest.raises(act.GuiInputError, match="region: no liquid"):
        act.solve(p.model, prep, fin)
    # faster than the domain per frame: refused by the session's own bound (1 m · 30 fps)
    e = S.PendingEdit("velocity", None, 0, None, pixels=[[0, 0], [1, 1]], points=[[0.0, 0.1], [1.0, 1.0]])
    e.params = dict(S.default_params())
    with pytest.raises(act.GuiInputError, match="velocity"):
        act.finalize_edit(e, p.model, prep.frame, st.n_frames, fps=1.0)


def test_restore_param_reaches_stroke_edits_without_resolving(tank):
    st = loaded(tank)
    st.frame = 2
    cam = default_camera(2, st.size, 400, 300)
    assert arrow(st, cam, [0.3, 0.5], [0.7, 0.55], tool="free_surface")
    e = st.edit
    S.solve_finished(st, e.id, e.revision, {"theta": [[0.0]], "report": {}}, {"iterations": 1}, None, None,
                     act.edit_object(e, st.size))
    rev = e.revision
    assert not S.set_param(st, "restore", 1) and e.solved and e.revision == rev
    assert e.session_edit["params"] == {"restore": 1}
    assert not S.set_param(st, "radius", 5.0) and e.revision == rev       # a velocity param: not a stroke's
    assert "radius" not in e.session_edit["params"]
    assert S.set_param(st, "f0", 0.8) and e.revision == rev + 1           # a solve param: solve again


@pytest.fixture(scope="module")
def tank3d(tmp_path_factory, one_thread):
    """A 12-cell 3D tank's frame 0, preprocessed, and a camera on it: (project, camera, prepared)."""
    seq = tmp_path_factory.mktemp("gvel3") / "t3"
    simulate(load_scene("tank3d").with_resolution(12).with_frames(1), seq)
    p = act.project(seq)
    x, v = p.frame_xv(0)
    return p, default_camera(3, p.size, 320, 240), act.prepare(p.model, x, v=v)


def test_3d_velocity_arrow_is_lifted_to_the_liquid(tank3d):
    p, cam, prep = tank3d
    start, end = project(cam, np.array([[0.5, 0.3, 0.9], [0.6, 0.45, 0.9]]))   # front face, below its top
    e = S.PendingEdit("velocity", None, 0, cam.to_json(), pixels=[start.tolist(), end.tolist()],
                      points=act.pixels_to_world(cam, [start, end], 3, p.size).tolist())
    fin = act.finalize_edit(e, p.model, prep.frame, 1, fps=30.0)
    assert fin.obj["region"] == [np.round(start, 3).tolist()] and fin.obj["camera"] == e.camera
    hit, tip = fin.arrow
    right, up, fwd = cam.basis()
    assert abs(np.dot(tip - hit, fwd)) < 1e-9                       # the arrow lies in the view plane
    assert np.allclose(project(cam, fin.arrow), [start, end], atol=1e-4)
    assert np.allclose(fin.obj["velocity"], (tip - hit) * S.ARROW_GAIN, atol=1e-5)
    # the press point lifted where `liquidctl edit` lifts the region's pixels
    from liquidctl.edit import velocity_region

    edit = act.check_edit(fin.obj, p.model, 1)
    assert np.allclose(velocity_region(edit, p.model, prep.x, 0, "t").numpy(), fin.lifted, atol=1e-5)
    out = act.solve(p.model, prep, fin)
    print(f"\n3D velocity check: {S.describe_report(out.report)}")
    # the window's check is the change `liquidctl edit` makes of the stored edit (near the front wall a
    # 12³ tank reaches only part of an oblique target: the report says how much)
    from liquidctl.edit import apply_velocity_edit

    _, rep = apply_velocity_edit(p.model, prep.x, prep.v, edit)
    assert out.report["region_particles"] == rep["region_particles"] > 0
    assert out.report["achieved_fraction"] == pytest.approx(rep["achieved_fraction"], abs=1e-3)
    assert out.report["achieved_fraction"] > 0.5
    # pressed where no liquid is (the sky above the tank): refused with a message
    sky = project(cam, np.array([[0.5, 0.95, 0.5]]))[0]
    e.pixels[0] = sky.tolist()
    with pytest.raises(act.GuiInputError, match="press on the liquid"):
        act.finalize_edit(e, p.model, prep.frame, 1)


def test_a_brushed_region_is_the_region_of_the_arrow_drawn_next(tank):
    """Shift+drag with V brushes a region (no solve: it has no arrow yet); the arrow drawn next on that
    frame takes it as its region (the session's polyline), a new arrow keeps it, another frame does not."""
    st = loaded(tank)
    st.frame = 1
    p = act.project(tank)
    cam = default_camera(2, st.size, 400, 300)
    S.set_tool(st, "velocity")
    line = np.linspace([0.3, 0.3], [0.7, 0.3], 9)                      # along the tank, under its surface
    px = project(cam, np.c_[line, np.zeros(len(line))])
    pts = act.pixels_to_world(cam, px, st.dim, st.size)
    assert S.begin_region(st, px[0], pts[0], cam.to_json())
    for a, b in zip(px[1:], pts[1:]):
        S.extend_edit(st, a, b)
    assert S.finish_edit(st) and st.edit.kind == "velocity" and not st.edit.has_arrow
    assert "drag the arrow" in st.status and len(st.edit.region_points) == 9
    assert not S.can_solve(st) and "drag the arrow" in st.status
    region = st.edit
    assert arrow(st, cam, [0.5, 0.2], [0.5, 0.3])                       # straight up: 0.5 m/s
    e = st.edit
    assert e is not region and e.has_arrow and e.region_points == region.region_points
    assert S.can_solve(st)
    x, v = p.frame_xv(1)
    prep = act.prepare(p.model, x, v=v)
    fin = act.finalize_edit(e, p.model, prep.frame, st.n_frames, fps=30.0)
    assert np.allclose(fin.obj["region"], line, atol=1e-3) and len(fin.lifted) == 9
    assert np.allclose(fin.obj["velocity"], [0.0, 0.5], atol=0.05)
    out = act.solve(p.model, prep, fin)
    dot = act.solve(p.model, prep, act.finalize_edit(S.PendingEdit(
        "velocity", None, 1, e.camera, pixels=e.pixels, points=e.points, params=e.params), p.model, prep.frame,
        st.n_frames, fps=30.0))
    print(f"\nbrushed region: {out.report['region_particles']} particles (the press point alone: "
          f"{dot.report['region_particles']})")
    assert out.report["region_points"] == 9 and out.report["region_particles"] > 2 * dot.report["region_particles"]
    assert out.report["achieved_fraction"] > 0.9
    # a second arrow on the same frame keeps the region
    assert arrow(st, cam, [0.4, 0.2], [0.45, 0.3]) and st.edit.region_points == region.region_points
    # on another frame an arrow has the press point as its region again
    st.frame = 2
    assert arrow(st, cam, [0.4, 0.2], [0.45, 0.3]) and st.edit.region_points == []


def test_3d_brushed_region_is_lifted_as_liquidctl_edit_lifts_it(tank3d):
    p, cam, prep = tank3d
    brush = project(cam, np.array([[0.3, 0.3, 0.9], [0.5, 0.3, 0.9], [0.7, 0.3, 0.9], [0.5, 0.95, 0.5]]))
    start, end = project(cam, np.array([[0.5, 0.1, 0.9], [0.5, 0.2, 0.9]]))
    e = S.PendingEdit("velocity", None, 0, cam.to_json(), pixels=[start.tolist(), end.tolist()],
                      points=act.pixels_to_world(cam, [start, end], 3, p.size).tolist(),
                      region_pixels=brush.tolist(), region_points=act.pixels_to_world(cam, brush, 3, p.size).tolist(),
                      region_camera=cam.to_json())
    fin = act.finalize_edit(e, p.model, prep.frame, 1, fps=30.0)
    assert fin.obj["camera"] == e.region_camera and len(fin.obj["region"]) == 4
    assert len(fin.lifted) == 3                              # the pixel in the sky above the tank is left out
    from liquidctl.edit import velocity_region

    edit = act.check_edit(fin.obj, p.model, 1)
    assert np.allclose(velocity_region(edit, p.model, prep.x, 0, "t").numpy(), fin.lifted, atol=1e-5)
    # the arrow lies in the view plane through the region's centroid, measured there
    a, b = fin.arrow
    fwd = cam.basis()[2]
    assert abs(np.dot(b - a, fwd)) < 1e-9 and abs(np.dot(a - fin.lifted.mean(0), fwd)) < 1e-9
    assert np.allclose(project(cam, fin.arrow), [start, end], atol=1e-4)
    e.region_pixels = [brush[3].tolist()]                    # only the sky: refused with a message
    with pytest.raises(act.GuiInputError, match="brush on the liquid"):
        act.finalize_edit(e, p.model, prep.frame, 1)
