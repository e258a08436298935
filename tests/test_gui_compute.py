"""The editor's solver process (gui.compute): the same solve as in process, superseded solves, errors, a
solver that died."""
import copy

import numpy as np
import pytest

from gui import actions as act
from gui import state as S
from gui.compute import Compute, SolveFailed
from liquidctl.camera import default_camera, project
from liquidctl.simulate import simulate
from sim.scene import load_scene


@pytest.fixture(scope="module")
def tank(tmp_path_factory):
    out = tmp_path_factory.mktemp("compute") / "tank"
    simulate(load_scene("tank2d").with_resolution(24).with_frames(3), out)
    return out


@pytest.fixture
def compute(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")        # the child's torch threads, as the test's (one_thread)
    c = Compute()
    yield c
    c.close()


def stroke(tank) -> S.PendingEdit:
    p = act.project(tank)
    st = S.EditorState(work_dir=str(tank.parent))
    S.load_sequence(st, str(tank), p.dim, p.size, p.seq.frames_written, 30.0, True)
    st.frame = 2
    cam = default_camera(2, st.size, 400, 300)
    world = np.array([[0.3, 0.5, 0.0], [0.5, 0.56, 0.0], [0.7, 0.5, 0.0]])
    px = project(cam, world)
    pts = act.pixels_to_world(cam, px, st.dim, st.size)
    S.set_tool(st, "free_surface")
    assert S.begin_edit(st, px[0], pts[0], cam.to_json())
    for q, w in zip(px[1:], pts[1:]):
        S.extend_edit(st, q, w)
    assert S.finish_edit(st)
    return copy.deepcopy(st.edit)


def test_a_solve_in_the_solver_process_equals_one_in_process(tank, compute, one_thread):
    e = stroke(tank)
    token = (e.id, e.revision)
    info = compute.prepare(str(tank), 2)
    assert info["frame"] == 2 and info["particles"] > info["preview"] > 0
    assert compute.prepare(str(tank), 2) is None                        # kept: not preprocessed again
    compute.latest(token)
    previews = []
    out, info, view = compute.solve(token, str(tank), 3, e, lambda pts, rep, ms: previews.append((pts, rep, ms)))
    assert info is None and previews and previews[-1][1]["status"] != "solving"
    p = act.project(tank)
    prep = act.prepare(p.model, p.frame_x(2))
    here = act.solve(p.model, prep, act.finalize_edit(e, p.model, prep.frame, 3))
    assert out.solution["theta"] == here.solution["theta"]
    assert out.report["iterations"] == here.report["iterations"]
    assert out.x is None and np.array_equal(view.x, here.x.astype(np.float32))        # the frame comes meshed
    assert view.mesh is not None and np.array_equal(view.mesh[0], act.frame_view(p.model, here.x).mesh[0])


def test_a_solve_on_a_design_grid_is_the_clis_edit(tank, compute, one_thread):
    """With ``design_resolution`` the child prepares the frame on the coarser grid (its design set is the
    preview) and solves there: the θ ``liquidctl edit`` solves from the edit's JSON, and the frame its
    replay of the solution writes, bit for bit."""
    import torch

    from liquidctl.edit import apply_edit
    from liquidctl.session import parse_session

    e = stroke(tank)
    e.params["design_resolution"] = 12
    token = (e.id, e.revision)
    info = compute.prepare(str(tank), 2, 12)
    assert info["preview"] < info["particles"] / 3                     # one particle per fine cell of 4
    compute.latest(token)
    out, _, view = compute.solve(token, str(tank), 3, e)
    assert out.obj["params"]["design_resolution"] == 12 and out.solution is not None
    p = act.project(tank)
    x = torch.from_numpy(p.frame_x(2))
    unsolved = {k: v for k, v in out.obj.items() if k != "solution"}
    for obj, replayed in ((unsolved, False), (out.obj, True)):
        edit = parse_session({"version": 1, "edits": [obj]}, "s", p.model, 3).edits[0]
        x_new, _, solution = apply_edit(p.model, x, edit)
        assert solution["theta"] == out.solution["theta"]
        if replayed:
            assert np.array_equal(view.x, x_new.numpy().astype(np.float32))


# a dam-break column and the 2.5-cell layer spreading from it (tests/test_picking.py's), with a stroke
# drawn over the layer: the default opening takes the layer out of the main body
THIN_SCENE = """dim = 3
size = [2.0, 1.0, 1.0]
resolution = 32
fps = 30
frames = 1
[[liquid]]
box = { min = [0.0, 0.0, 0.0], max = [0.5, 0.45, 1.0] }
[[liquid]]
box = { min = [0.5, 0.0, 0.0], max = [2.0, 0.15625, 1.0] }
"""


def test_the_editors_opening_is_the_edits_open_cells(tmp_path, compute, one_thread):
    """The panel's open_cells reaches the solver process's preprocessing: a stroke on a thin layer is
    refused with the default opening (the message names open_cells) and solves at open_cells = 1, the
    θ ``liquidctl edit`` solves from the edit's JSON (which carries it)."""
    import torch

    from liquidctl.camera import Camera
    from liquidctl.edit import apply_edit
    from liquidctl.session import parse_session

    (tmp_path / "thin.toml").write_text(THIN_SCENE)
    seq = tmp_path / "thin"
    simulate(load_scene(str(tmp_path / "thin.toml")), seq)
    p = act.project(seq)
    cam = Camera((1.0, 0.8, 3.0), (1.0, 0.2, 0.5), (0, 1, 0), 45.0, 640, 400)
    s = np.linspace(0, 1, 12)
    world = np.stack([1.0 + 0.5 * s, 0.15625 + 0.25 * np.sin(np.pi * s), np.full_like(s, 0.5)], 1)
    px = project(cam, world)

    def drawn(open_cells) -> S.PendingEdit:
        st = S.EditorState(work_dir=str(tmp_path))
        S.load_sequence(st, str(seq), p.dim, p.size, p.seq.frames_written, 30.0, True)
        st.frame = 0
        if open_cells is not None:
            assert not S.set_param(st, "open_cells", open_cells)          # no edit yet: nothing to re-solve
        S.set_tool(st, "free_surface")
        pts = act.pixels_to_world(cam, px, 3, st.size)
        assert S.begin_edit(st, px[0], pts[0], cam.to_json())
        for q, w in zip(px[1:], pts[1:]):
            S.extend_edit(st, q, w)
        assert S.finish_edit(st)
        e = copy.deepcopy(st.edit)
        e.params["max_iter"] = 30
        return e

    e = drawn(None)
    compute.latest((e.id, e.revision))
    with pytest.raises(SolveFailed) as err:
        compute.solve((e.id, e.revision), str(seq), 1, e)
    assert err.value.kind == "input" and "open_cells" in str(err.value) and "opening" in str(err.value)
    e = drawn(1.0)
    compute.latest((e.id, e.revision))
    out, _, _ = compute.solve((e.id, e.revision), str(seq), 1, e)
    assert out.obj["params"]["open_cells"] == 1.0 and out.solution is not None
    edit = parse_session({"version": 1, "edits": [{k: v for k, v in out.obj.items() if k != "solution"}]},
                         "s", p.model, 1).edits[0]
    _, _, solution = apply_edit(p.model, torch.from_numpy(p.frame_x(0)), edit)
    assert solution["theta"] == out.solution["theta"]


def test_a_design_grid_the_opening_empties_says_so(tank, compute):
    """On a 6-cell design grid the default opening (3 of its cells, half the tank) leaves no main body: the
    solve fails and its status says why and what to change, as ``liquidctl edit``'s report does."""
    e = stroke(tank)
    e.params["design_resolution"] = 6
    compute.latest((e.id, e.revision))
    out, _, view = compute.solve((e.id, e.revision), str(tank), 3, e)
    assert out.solution is None and view is None
    assert out.report["status"].startswith("failed: frame 2 has no free_surface to edit")
    assert "lower params.open_cells or raise params.design_resolution" in out.report["status"]


def test_a_superseded_solve_answers_none_and_the_next_one_runs(tank, compute):
    e = stroke(tank)
    compute.latest(("another edit", 1))
    assert compute.solve((e.id, e.revision), str(tank), 3, e) == (None, None, None)
    compute.latest((e.id, e.revision))
    out, _, _ = compute.solve((e.id, e.revision), str(tank), 3, e)
    assert out.solution is not None


def test_bad_edits_are_refused_and_a_dead_solver_is_started_again(tank, compute):
    e = stroke(tank)
    e.points = [[5.0, 5.0], [6.0, 6.0]]                              # outside the 1 m domain
    compute.latest((e.id, e.revision))
    with pytest.raises(SolveFailed) as err:
        compute.solve((e.id, e.revision), str(tank), 3, e)
    assert err.value.kind == "input" and str(err.value).startswith("points:")         # the user's to fix
    first = compute.proc
    first.kill()
    first.wait(10)
    assert compute.prepare(str(tank), 1)["frame"] == 1 and compute.proc is not first
