"""The editor's long jobs: solving an edit, accepting it, simulating a scene, replaying a session.

Each runs on a :class:`gui.jobs.Worker` thread and calls liquidctl through
:mod:`gui.actions`; it reports back only by posting a function to the GUI
thread (:meth:`gui.commands.Commands.post`), which changes the EditorState through
:mod:`gui.state` and then applies it. A solve that a newer one superseded
(the edit or a parameter changed meanwhile) stops at its next check and
posts nothing; the state functions ignore results for an older revision.
"""
from __future__ import annotations

import copy
import logging
import threading
import time
import traceback
from pathlib import Path

from . import actions as act
from . import state as S
from .compute import SolveFailed, SolverGone
from .loop import HOLD_FIRST_STEP_S

log = logging.getLogger("liquidctl.gui")


class Jobs:
    """Mixed into :class:`gui.app.Editor` (uses its state, workers, post, trace and _after)."""

    def request_solve(self) -> None:
        st = self.state
        if not S.can_solve(st):
            return self._after(False)
        e = st.edit
        if e.solved:
            return self._after(S.refuse(st, "Already solved: " + S.describe_report(e.report)))
        if e.solving and self._latest == (e.id, e.revision):
            return self._after(S.refuse(st, "Solving…"))
        self._solve_due = None
        snap = copy.deepcopy(S.PendingEdit(e.kind, e.target, e.frame, e.camera, e.pixels, e.points, e.params,
                                           False, e.id, e.revision, patch=e.patch, region_pixels=e.region_pixels,
                                           region_points=e.region_points, region_camera=e.region_camera))
        seq, n = st.sequence, st.n_frames
        self._latest = (e.id, e.revision)
        self.compute.latest(self._latest)
        S.solve_started(st)
        self.trace("solve_submitted", edit=e.id, revision=e.revision)
        self.hold_draws(HOLD_FIRST_STEP_S)
        self.solver.submit("solve", lambda: self._solve_job(seq, n, snap))
        self._after(True)

    def _prepare_job(self, seq: str, frame: int, design_resolution: int = 0,
                     open_cells: float | None = None) -> None:
        """Preprocess a frame in the solver process (gui.compute), ahead of its solves (solver thread)."""
        try:
            info = self.compute.prepare(seq, frame, design_resolution, open_cells)
        except (SolveFailed, SolverGone) as err:
            if not self.closing:
                log.error("preprocessing frame %s failed: %s", frame, err)
            return
        if info is not None:
            self.trace("prepared", **info)

    def _solve_job(self, seq: str, n_frames: int, snap: S.PendingEdit) -> None:
        key = (snap.id, snap.revision)
        if self.closing or self._latest != key:
            return

        def on_preview(pts, rep, dt):
            self.post(lambda: self._on_preview(snap, pts, rep, dt))

        t0 = time.perf_counter()
        try:
            out, info, result = self.compute.solve(key, seq, n_frames, snap, on_preview)
            if info is not None:
                self.trace("prepared", **info)
            if out is None:
                return
            if result is not None:
                self.geometry(result)
        except SolveFailed as err:
            msg = f"Cannot solve: {err}" if err.kind == "input" else f"Solve error: {err}"
            self.post(lambda: self._solve_failed(snap, msg))
            return
        except SolverGone as err:
            if self.closing:                 # closed while it solved: the editor stopped the solver process
                return
            log.error("solve failed: %s", err)
            msg = f"Solve error: {err}"
            self.post(lambda: self._solve_failed(snap, msg))
            return
        except Exception as err:
            log.error("solve failed:\n%s", traceback.format_exc())
            msg = f"Solve error: {act.describe_error(err)}"
            self.post(lambda: self._solve_failed(snap, msg))
            return
        total = (time.perf_counter() - t0) * 1e3
        self.post(lambda: self._on_solved(snap, out, result, total))

    def _on_preview(self, snap, pts, rep, dt_ms) -> None:
        self.hold_draws(0)
        if S.solve_preview(self.state, snap.id, snap.revision, pts, rep):
            since = (time.perf_counter() - self._release_t) * 1e3 if self._release_t else None
            self._await_draw.append(("preview", since, snap.id, self.revision))
            self.trace("preview", edit=snap.id, revision=snap.revision, job_ms=dt_ms, since_release_ms=since,
                       points=len(pts), report=rep)

    def _on_solved(self, snap, out, result, total_ms) -> None:
        self.hold_draws(0)
        ok = S.solve_finished(self.state, snap.id, snap.revision, out.solution, out.report, result,
                              out.lifted, out.obj if out.solution is not None else None)
        since = (time.perf_counter() - self._release_t) * 1e3 if self._release_t else None
        self.trace("solved", edit=snap.id, revision=snap.revision, ok=ok, job_ms=total_ms, since_release_ms=since,
                   report=out.report, stalls=dict(self.stalls))
        self._after(ok)

    def _solve_failed(self, snap, msg) -> None:
        self.hold_draws(0)
        S.solve_failed(self.state, snap.id, snap.revision, msg)
        self.trace("solve_failed", edit=snap.id, message=msg)
        self._after(False)

    def accept(self) -> None:
        """A: accept the edit in progress (``liquidctl edit`` into a new sequence). While the scene
        simulates, the simulation is stopped first (at the end of its frame: the sequence stays valid),
        the accept works on the frames written by then, and the simulation resumes on the new sequence
        after it (:meth:`_sync_simulation`); cancelling the accept resumes it where it was."""
        st = self.state
        if not S.can_accept(st):
            return self._after(False)
        e = st.edit
        obj, mode = copy.deepcopy(e.session_edit), st.accept_mode
        # before an accepted edit's frame: the accepted edits after it again, on the frames shown or the
        # root (act.accept_plan)
        simulating = st.simulating is not None
        seq, history = act.accept_plan(st.root, st.sequence, [a.edit for a in st.accepted], obj, mode,
                                       reuse=not simulating, sequences=[a.sequence for a in st.accepted])
        n = st.n_frames if not history else act.frames_written(seq)
        # while a scene's simulation is wanted, the frames after K are the background simulation's to write
        until = act.accept_until(obj, history, mode, st.simulate_wanted)
        out = act.new_out(st.work_dir, "edit")
        try:
            total = sum(act.progress_total(ed, min(n, until or n), mode)
                        for ed in act.accepted_edits(seq, obj, n, history))
        except act.GuiInputError as err:
            return self._after(S.refuse(st, f"Cannot accept: {err}"))
        if simulating:
            self._sim_stop.set()
        S.accept_started(st, total, reapplied=len(history))
        self.cancel_event.clear()
        self.trace("accept_started", edit=e.id, out=str(out), mode=mode, frame=e.frame, simulating=simulating,
                   frames=n, stale_from=st.stale_from, until=until)

        def progress(done, total, stage):
            self.post(lambda: self._progress(done / total, f"Accepting ({stage}): {done}/{total}"))

        # for the window tests, like the simulation's ".sim-hold": while TRACE.accept-hold exists the accept
        # waits before its work (cancellable), so a test sees the accept in progress whatever the machine's speed
        hold = self.trace.path + ".accept-hold" if self.trace.on else None

        def run():
            # the simulation ends its frame first; the accept then takes every frame on disk
            while not self.simulator.wait_idle(0.5):
                if self.closing or self.cancel_event.is_set():
                    raise act.Cancelled()
            if hold is not None and Path(hold).exists():
                self.trace("accept_held", edit=e.id)
                while Path(hold).exists():
                    if self.closing or self.cancel_event.wait(0.05):
                        raise act.Cancelled()
            return act.accept(seq, obj, None, out, mode, progress, self.cancel_event.is_set, history, until)

        self._long_job("accept", "Accept", "the edit is still in progress", run,
                       lambda res, ms: self._accepted(S.AcceptedEdit(res[0], str(out), res[1]), ms))

    def _long_job(self, key: str, what: str, after_cancel: str, run, done) -> None:
        """Run ``run()`` on the solver worker for a job that holds ``state.busy``; then ``done(result, ms)``
        on the GUI thread. Cancelling (act.Cancelled) and failures end the busy state with a message."""
        def job():
            t0 = time.perf_counter()
            try:
                result = run()
            except act.Cancelled:
                self.post(lambda: self._busy_ended(f"{what} cancelled; {after_cancel}", "cancelled"))
                return
            except Exception as err:
                log.error("%s failed:\n%s", key, traceback.format_exc())
                msg = f"{what} failed: {act.describe_error(err)}"
                self.post(lambda: self._busy_ended(msg, "failed"))
                return
            ms = (time.perf_counter() - t0) * 1e3
            self.post(lambda: done(result, ms))
        self.solver.submit(key, job)
        self._after(True)

    def _progress(self, value: float, text: str) -> None:
        if self.state.busy:
            self.state.progress, self.state.progress_text = value, text

    def _busy_ended(self, msg: str, why: str) -> None:
        S.busy_ended(self.state, msg)
        self.trace("busy_ended", why=why, message=msg, stalls=dict(self.stalls))
        self._shown_changed()
        self._after(False)

    def _accepted(self, a: S.AcceptedEdit, ms: float) -> None:
        S.accept_finished(self.state, a)
        self.trace("accepted", sequence=a.sequence, ms=ms, report=a.report, stalls=dict(self.stalls),
                   frames=act.frames_written(a.sequence))
        self.autosave()
        self._shown_changed()
        self._after(True)

    def _shown_changed(self) -> None:
        """The sequence shown may have changed (accept, undo, redo, a job's end): take its frame count
        from its manifest, and move the background simulation to it if it needs one."""
        st = self.state
        if st.loaded:
            try:
                p = act.refresh(st.sequence)
                S.shown_counts(st, p.seq.frames_written, bool(p.seq.manifest.get("complete")))
            except Exception as err:
                S.say(st, f"Cannot read {st.sequence}: {act.describe_error(err)}")
        self._sync_simulation()

    def simulate(self, scene) -> None:
        """Simulate a scene into a new sequence in the work folder, in the background: the frames are
        shown (and can be edited) as they are written."""
        st = self.state
        out = Path(st.work_dir) / Path(scene.name).stem
        if out.exists():
            out = act.new_out(st.work_dir, out.name)
        st.simulate_wanted = True
        S.say(st, f"Simulating {scene.name} into {out} …")
        self._start_simulation(scene, out, resume=False)
        self._after(True)

    def _start_simulation(self, scene, out: Path, resume: bool) -> None:
        """Run ``liquidctl simulate`` (``resume``: on from the last frame written) of ``scene`` into ``out``
        on the simulator worker. Each frame on disk is counted when ``out`` is shown; it stops after the
        frame when ``self._sim_stop`` is set (a valid, resumable sequence), then :meth:`_simulation_ended`."""
        st = self.state
        key = str(out)
        start = act.frames_written(out) if resume else 0
        stop = threading.Event()
        self._sim_stop = stop
        S.simulation_started(st, key, scene.frames, start)
        self.trace("simulate_started", out=key, frames=scene.frames, resume=resume, start=start)

        written = [start]

        def progress(done, total):
            written[0] = done

            def upd():
                if not resume and self.state.root != key and self.state.simulating == key:
                    self.open_sequence(key)                  # the scene's first frame: show the new sequence
                if S.simulation_progress(self.state, key, done, total):
                    self.trace("simulated_frame", out=key, frames=done)
            self.post(upd)

        # for the window tests, tied to the trace like its ".draw-on" file: while TRACE.sim-hold exists and
        # holds a number n, the simulation waits once n frames are on disk (stoppable as ever), so a test
        # edits "while it simulates" at a frame count it chose, whatever the machine's speed
        hold = self.trace.path + ".sim-hold" if self.trace.on else None

        def held() -> bool:
            try:
                return int(Path(hold).read_text()) <= written[0]
            except (OSError, ValueError):
                return False

        def cancelled() -> bool:
            if hold is not None and held() and not stop.is_set():
                self.trace("simulate_held", out=key, frames=written[0])
                while held() and not stop.is_set() and not self.closing:
                    stop.wait(0.05)
            return stop.is_set()

        def job():
            t0 = time.perf_counter()
            why, msg = "done", ""
            try:
                act.simulate_scene(scene, out, progress, cancelled, resume=resume)
            except act.Cancelled:
                why = "stopped"
            except Exception as err:
                log.error("simulate failed:\n%s", traceback.format_exc())
                why, msg = "failed", f"Simulation failed: {act.describe_error(err)}"
            ms = (time.perf_counter() - t0) * 1e3
            self.post(lambda: self._simulation_ended(key, scene, why, msg, ms))
        self.simulator.submit("simulate", job)

    def _simulation_ended(self, key: str, scene, why: str, msg: str, ms: float) -> None:
        st = self.state
        if why == "done":
            msg = f"Simulated {scene.name}: {scene.frames} frames ({Path(key).name}) in {ms / 1e3:.1f} s"
        elif why == "stopped" and not st.simulate_wanted:
            msg = f"Simulation stopped at {act.frames_written(key)} of {scene.frames} frames; the frames so far " \
                  "are shown"
        S.simulation_stopped(st, key, why, msg)
        self.trace("simulated" if why == "done" else "simulate_stopped", out=key, why=why, ms=ms,
                   stalls=dict(self.stalls))
        self._shown_changed()
        edits, self.pending_replay = self.pending_replay, None
        if edits and why == "done" and key == st.root and not st.accepted and not st.busy:
            self.replay(edits)                   # the --session given with the scene, on its complete frames
        elif edits and why == "done":
            S.say(st, "The --session's edits were not replayed: edits were accepted while it simulated")
        elif edits:
            self.pending_replay = edits          # stopped for an accept or cancelled: not yet complete
        self._after(why != "failed")

    def _sync_simulation(self) -> None:
        """Keep the background simulation on the sequence :func:`gui.state.simulation_wanted` names: stop
        one writing another sequence (its end calls this again), start one (resumed) where none runs."""
        st = self.state
        if self.closing:
            return
        want = S.simulation_wanted(st)
        if st.simulating is not None:
            if st.simulating != want:
                self._sim_stop.set()
            return
        if want is not None:
            try:
                scene = act.project(want).scene
            except Exception as err:
                st.simulate_wanted = False
                return S.say(st, f"Cannot simulate {want}: {act.describe_error(err)}")
            self._start_simulation(scene, Path(want), resume=True)

    def replay(self, edits) -> None:
        """Apply a session's edits one after another (one new sequence each, so each can be undone), each
        as accepting it in the window would (act.accept_plan: an edit before an earlier one's frame
        gives the frames ``liquidctl edit`` gives for the session so far)."""
        st = self.state
        root, work = st.root, st.work_dir
        S.replay_started(st, len(edits))
        self.cancel_event.clear()

        def progress(i, done, total, stage):
            self.post(lambda: self._progress((i + done / total) / len(edits),
                                             f"Replaying edit {i + 1}/{len(edits)}: {done}/{total}"))

        def job():
            added = 0
            try:
                for obj, out, rep in act.replay_session(root, edits, work, progress, self.cancel_event.is_set):
                    a = S.AcceptedEdit(obj, str(out), rep)
                    self.post(lambda a=a: S.replay_added(self.state, a))
                    added += 1
            except act.Cancelled:
                self.post(lambda: self._busy_ended("Replay cancelled", "cancelled"))
                return
            except Exception as err:
                log.error("replay failed:\n%s", traceback.format_exc())
                msg = f"Replay failed at edit {added + 1}: {act.describe_error(err)}"
                self.post(lambda msg=msg: self._busy_ended(msg, "failed"))
                return
            self.post(lambda: self._busy_ended(f"Replayed {len(edits)} edit(s)", "replayed"))
        self.solver.submit("replay", job)
        self._after(True)

    # ------------------------------------------------------------------ events
