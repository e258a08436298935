"""Editing while the scene simulates (issue 13 §2), without a window.

The state machine of gui/state.py (edits allowed on written frames while the
simulation runs, accept the one modal job, stale frames, cancel, where the
simulation goes next), then the actions the window runs for it on real
frames: a simulation stopped part way (as the editor stops it for an
accept), the accept on the incomplete sequence, and the simulation resumed on
the edited sequence give the very frames of simulating to the end first and
then ``liquidctl edit`` of the same edit.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gui import actions as act
from gui import state as S
from liquidctl.camera import default_camera, project
from liquidctl.simulate import simulate
from sim.scene import load_scene
from sim.sequence import Sequence

N_FRAMES, STOP_AT, K = 10, 6, 2           # the scene's frames; where the simulation is stopped; the keyframe


@pytest.fixture(scope="module")
def scene():
    return load_scene("tank2d").with_resolution(16).with_frames(N_FRAMES)


@pytest.fixture(scope="module")
def partial(tmp_path_factory, scene, one_thread):
    """The scene simulated to STOP_AT frames and stopped there the way the editor stops it."""
    out = tmp_path_factory.mktemp("gsim") / "tank"
    with pytest.raises(act.Cancelled):
        act.simulate_scene(scene, out, cancelled=lambda: act.frames_written(out) >= STOP_AT)
    return out


def simulating_state(path, n_frames: int = STOP_AT) -> S.EditorState:
    p = act.project(path)
    st = S.EditorState(work_dir=str(path.parent))
    S.load_sequence(st, str(path), p.dim, p.size, n_frames, 30.0, False)
    st.simulate_wanted = True
    S.simulation_started(st, str(path), N_FRAMES)
    return st


def drag(st, cam, a, b, frame: int) -> bool:
    S.set_frame(st, frame)
    S.set_tool(st, "drag")
    w = np.linspace(a, b, 5)
    px = project(cam, np.c_[w, np.zeros(len(w))])
    pts = act.pixels_to_world(cam, px, st.dim, st.size)
    if not S.begin_edit(st, px[0], pts[0], cam.to_json()):
        return False
    for p, q in zip(px[1:], pts[1:]):
        S.extend_edit(st, p, q)
    return S.finish_edit(st)


def solved(st, path):
    """Solve the edit in progress as the solver worker does; its SolveOutcome."""
    p = act.project(path)
    e = st.edit
    x, v = p.frame_xv(e.frame)
    prep = act.prepare(p.model, x, v=v)
    fin = act.finalize_edit(e, p.model, prep.frame, st.n_frames)
    S.solve_started(st)
    out = act.solve(p.model, prep, fin)
    assert S.solve_finished(st, e.id, e.revision, out.solution, out.report, None, out.lifted, out.obj)
    return out


def test_edit_accept_cancel_and_stale_while_simulating(partial):
    st = simulating_state(partial)
    cam = default_camera(2, st.size, 400, 300)
    assert S.simulation_wanted(st) == str(partial) and not st.busy
    # the frames written can be played and edited while it simulates
    assert S.toggle_play(st) and st.playing
    assert drag(st, cam, [0.5, 0.3], [0.5, 0.45], K), st.status
    assert not st.playing and st.edit.frame == K and S.can_solve(st)
    st.edit.solution, st.edit.solved_revision, st.edit.session_edit = {"theta": [0.0]}, st.edit.revision, {}
    # frames keep streaming in; a sequence not shown is not counted
    assert S.simulation_progress(st, str(partial), STOP_AT + 1, N_FRAMES) and st.n_frames == STOP_AT + 1
    assert not S.simulation_progress(st, "/elsewhere", 9, N_FRAMES) and st.n_frames == STOP_AT + 1
    assert S.can_accept(st)
    # accept: the one modal state; the frames after K are stale until it ends; the simulation waits
    S.accept_started(st, 5)
    assert st.busy == "accept" and st.stale_from == K + 1
    assert [S.is_stale(st, i) for i in range(STOP_AT)] == [i > K for i in range(STOP_AT)]
    assert S.simulation_wanted(st) is None
    S.simulation_stopped(st, str(partial), "stopped")
    assert st.simulating is None and st.simulate_wanted
    assert not S.begin_edit(st, (1, 1), (0.5, 0.5), None) and "Busy (accept)" in st.status
    assert not S.can_accept(st) and not S.undo(st)
    # Esc cancels just the accept: the edit stays, and the simulation is wanted on the same sequence again
    assert S.cancel_target(st) == "accept" and st.simulate_wanted
    S.busy_ended(st, "Accept cancelled")
    assert st.stale_from is None and st.edit is not None and S.simulation_wanted(st) == str(partial)
    # accepted: the new sequence is shown, incomplete, and the simulation moves on to it
    S.simulation_started(st, str(partial), N_FRAMES, STOP_AT + 1)
    S.accept_started(st, 5)
    S.accept_finished(st, S.AcceptedEdit({"frame": K, "kind": "drag"}, "/work/edit-001"))
    S.shown_counts(st, STOP_AT + 1, False)
    assert st.stale_from is None and st.sequence == "/work/edit-001"
    assert S.simulation_wanted(st) == "/work/edit-001"          # so the one on the parent is stopped
    # undo shows the parent again: the simulation follows it
    assert S.undo(st) and S.simulation_wanted(st) == str(partial)
    # Esc with no accept running stops the simulation and no longer wants one
    assert S.cancel_target(st) == "simulate" and not st.simulate_wanted and S.simulation_wanted(st) is None
    S.simulation_stopped(st, str(partial), "stopped")
    assert S.cancel_target(st) is None
    # a complete sequence needs none; a failed simulation is not retried
    st.simulate_wanted = True
    S.shown_counts(st, N_FRAMES, True)
    assert S.simulation_wanted(st) is None
    S.shown_counts(st, STOP_AT, False)
    S.simulation_started(st, str(partial), N_FRAMES, STOP_AT)
    S.simulation_stopped(st, str(partial), "failed", "Simulation failed: boom")
    assert S.simulation_wanted(st) is None and st.status == "Simulation failed: boom"


def test_stale_marks_only_what_the_accept_mode_rewrites(partial):
    st = simulating_state(partial)
    assert drag(st, default_camera(2, st.size, 400, 300), [0.5, 0.3], [0.5, 0.45], K)
    for mode, stale in (("full", K + 1), ("preview", None), ("keyframe", None)):
        st.accept_mode = mode
        S.accept_started(st, 1)
        assert st.stale_from == stale, mode
        S.busy_ended(st, "cancelled")


def test_accept_on_a_stopped_simulation_then_resume_equals_edit_after_simulating(partial, scene, tmp_path):
    """The editor's path: simulation stopped at STOP_AT frames → accept of a drag at K on those frames
    (an incomplete edited sequence of STOP_AT frames) → simulation resumed on it to the end. Same frames
    as the scene simulated to the end and then ``liquidctl edit`` of that edit."""
    st = simulating_state(partial)
    assert drag(st, default_camera(2, st.size, 400, 300), [0.5, 0.3], [0.5, 0.45], K)
    out = solved(st, partial)
    assert out.solution is not None
    S.accept_started(st, 1)
    obj, rep = act.accept(str(partial), out.obj, None, tmp_path / "edit", "full")
    ed = Sequence.open(tmp_path / "edit")
    assert ed.frames_written == STOP_AT and not ed.manifest["complete"] and ed.manifest["frames"] == N_FRAMES
    assert rep["changed_frames"] == [rep["window"][0] + 1, STOP_AT - 1]
    parent = Sequence.open(partial)
    for k in range(rep["window"][0] + 1):
        assert np.array_equal(ed.read_frame(k)["x"], parent.read_frame(k)["x"])
    assert np.abs(ed.read_frame(K)["x"] - parent.read_frame(K)["x"]).max() > 0.1 * act.project(partial).model.grid.dx
    with pytest.raises(Exception, match="incomplete"):
        act.apply_edits(partial, [act.check_edit(obj, act.project(partial).model, STOP_AT)], tmp_path / "strict")
    act.simulate_scene(scene, tmp_path / "edit", resume=True)
    ed = Sequence.open(tmp_path / "edit", require_complete=True)
    assert ed.frames_written == N_FRAMES
    # the reference: simulate to the end, then edit
    simulate(scene, tmp_path / "full")
    act.accept(str(tmp_path / "full"), obj, None, tmp_path / "ref", "full")
    ref = Sequence.open(tmp_path / "ref", require_complete=True)
    full = Sequence.open(tmp_path / "full")
    for k in range(STOP_AT):                      # the stopped run's frames are the uninterrupted run's
        assert np.array_equal(full.read_frame(k)["x"], parent.read_frame(k)["x"])
    worst = max(float(np.abs(ed.read_frame(k)["x"] - ref.read_frame(k)["x"]).max()) for k in range(N_FRAMES))
    print(f"\nedit while simulating vs edit after simulating: max difference {worst:.2e} m over {N_FRAMES} frames")
    assert worst == 0.0
    # the accept the window makes while the scene's simulation is wanted: frames 0 … K only, the
    # rest left to the resumed simulation — the same frames again
    assert act.accept_until(obj, [], "full", True) == K + 1
    assert act.accept_until(obj, [], "full", False) is None and act.accept_until(obj, [obj], "full", True) is None
    assert act.accept_until(dict(obj, params={"restore": 2}), [], "full", True) is None
    _, rep_k = act.accept(str(partial), obj, None, tmp_path / "edit-k", "full", until=K + 1)
    short = Sequence.open(tmp_path / "edit-k")
    assert short.frames_written == K + 1 and not short.manifest["complete"]
    assert rep_k["changed_frames"] == [rep["window"][0] + 1, K] and "resimulate_ms" in rep_k
    act.simulate_scene(scene, tmp_path / "edit-k", resume=True)
    short = Sequence.open(tmp_path / "edit-k", require_complete=True)
    for k in range(N_FRAMES):
        a, b = short.read_frame(k), ref.read_frame(k)
        assert np.array_equal(a["x"], b["x"]) and np.array_equal(a["v"], b["v"]), k


class Jobs:
    """The editor's job logic (gui/tasks.py, gui/files.py, gui/commands.py) without a window: its workers
    are real threads, what they post runs when :meth:`pump` takes it (the GUI thread's part)."""

    def __new__(cls, *a, **k):
        import queue
        import threading

        from gui.commands import Commands
        from gui.files import Files
        from gui.jobs import Worker
        from gui.tasks import Jobs as Tasks
        from gui.trace import Trace

        class Harness(Tasks, Files, Commands):
            def __init__(self, state, trace_path):
                self.state, self.trace, self.closing = state, Trace(str(trace_path)), False
                self.cancel_event, self._sim_stop = threading.Event(), threading.Event()
                self.solver, self.loader, self.simulator = Worker("solve"), Worker("load"), Worker("simulate")
                self.pending_replay, self._latest, self._release_t, self._solve_due = None, None, None, None
                self.q, self.stalls = queue.Queue(), {}

            def post(self, fn):
                self.q.put(fn)

            def apply_state(self):
                pass

            def pump(self, until, timeout=600.0):          # a hang guard, not a deadline
                """Run what the workers posted until ``until()`` holds."""
                import time

                t0 = time.time()
                while not until():
                    assert time.time() - t0 < timeout, f"timed out; status {self.state.status!r}"
                    try:
                        self.q.get(timeout=1.0)()
                    except queue.Empty:
                        pass

            def stop(self):
                self.closing = True
                self._sim_stop.set()
                for w in (self.simulator, self.solver, self.loader):
                    w.stop(30)

        return Harness(*a, **k)


def test_cancelling_the_accept_resumes_the_simulation_where_it_stopped(tmp_path, scene, one_thread):
    """Esc during an accept made while the scene simulates: only the accept stops (no sequence written,
    the edit stays in progress), and the simulation resumes on the same sequence to its end, frame for
    frame an uninterrupted run's."""
    trace = tmp_path / "t.jsonl"
    Path(str(trace) + ".sim-hold").write_text(str(STOP_AT))        # hold it at STOP_AT frames (gui.tasks)
    st = S.EditorState(work_dir=str(tmp_path))
    h = Jobs(st, trace)
    try:
        h.simulate(scene)
        h.pump(lambda: st.loaded and st.n_frames == STOP_AT and "simulate_held" in trace.read_text())
        root = st.root
        assert st.simulating == root and not st.busy
        assert drag(st, default_camera(2, st.size, 400, 300), [0.5, 0.3], [0.5, 0.45], K)
        solved(st, root)
        h.accept()
        assert st.busy == "accept" and st.stale_from == K + 1
        h.cancel_job()                                             # Esc before the accept's first frame
        assert st.busy == "accept" and st.simulate_wanted
        h.pump(lambda: st.busy is None)
        assert "Accept cancelled" in st.status and st.edit is not None and st.stale_from is None
        assert not any(p.name.startswith(("edit-", ".edit-")) for p in tmp_path.iterdir())
        h.pump(lambda: st.simulating == root)                     # resumed on the same sequence
        Path(str(trace) + ".sim-hold").unlink()
        h.pump(lambda: st.complete and st.simulating is None)
        assert st.n_frames == N_FRAMES and Sequence.open(root, require_complete=True).frames_written == N_FRAMES
        events = [json.loads(line) for line in trace.read_text().splitlines()]
        starts = [(e["resume"], e["start"]) for e in events if e["event"] == "simulate_started"]
        assert starts == [(False, 0), (True, STOP_AT)]
        simulate(scene, tmp_path / "ref")
        ref, got = Sequence.open(tmp_path / "ref"), Sequence.open(root)
        assert all(np.array_equal(ref.read_frame(k)["x"], got.read_frame(k)["x"]) for k in range(N_FRAMES))
        # now idle and complete: the accept writes frames 0 … K and the simulation, still wanted, resumes
        # the edited sequence from K — frame for frame the modal accept of every frame
        h.accept()
        h.pump(lambda: st.busy is None)
        assert st.accepted and Sequence.open(st.sequence).frames_written == K + 1
        h.pump(lambda: st.complete and st.simulating is None)
        assert Sequence.open(st.sequence, require_complete=True).frames_written == N_FRAMES
        assert S.simulation_wanted(st) is None
        act.accept(root, st.accepted[-1].edit, None, tmp_path / "modal", "full")
        modal, got = Sequence.open(tmp_path / "modal"), Sequence.open(st.sequence)
        assert all(np.array_equal(modal.read_frame(k)["x"], got.read_frame(k)["x"]) for k in range(N_FRAMES))
        events = [json.loads(line) for line in trace.read_text().splitlines()]
        assert [e["until"] for e in events if e["event"] == "accept_started"] == [K + 1, K + 1]
    finally:
        h.stop()
