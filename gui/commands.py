"""The editor's commands: what the panel's buttons, the keys and the menu do (tools, parameters,
toggles, undo / redo, cancel, quit), and the two ways anything reports back: :meth:`Commands.post`
(from a worker thread) and :meth:`Commands._after` (the status line and the log).

Each command changes the EditorState through :mod:`gui.state` and then
applies it; long work goes to :mod:`gui.tasks`. Opening and saving are in
:mod:`gui.files`, the timeline in :mod:`gui.playback`. Mixed into
:class:`gui.app.Editor`.
"""
from __future__ import annotations

import logging
import time
import traceback

from . import actions as act
from . import state as S
from .widgets import ACCEPT_MODES

log = logging.getLogger("liquidctl.gui")

SOLVE_DEBOUNCE_S = 0.25


class Commands:
    """The commands of :class:`gui.app.Editor` (uses its state, window, workers and trace)."""

    def post(self, fn) -> None:
        """Run ``fn`` on the GUI thread, then apply the state (dropped once the window is closing)."""
        if self.closing:
            return

        def run():
            if self.closing:
                return
            self.touch()
            t0 = time.perf_counter()
            try:
                fn()
            except Exception as err:
                log.error("internal error:\n%s", traceback.format_exc())
                S.say(self.state, f"Internal error: {act.describe_error(err)}")
            self.apply_state()
            ms = (time.perf_counter() - t0) * 1e3
            self.stalls["max_callback_ms"] = max(self.stalls.get("max_callback_ms", 0.0), ms)
        self.app.post_to_main_thread(self.window, run)

    def _say(self, msg: str) -> None:
        S.say(self.state, msg)
        log.info("%s", msg)
        self.trace("status", text=msg)

    def _after(self, ok: bool) -> None:
        """Log the status of an action (a refusal included) and refresh the window."""
        self._log_status(ok)
        self.apply_state()

    def _log_status(self, ok: bool) -> None:
        if self.state.messages and self.state.messages[-1] != getattr(self, "_logged", None):
            self._logged = self.state.messages[-1]
            log.info("%s", self._logged)
            self.trace("status", text=self._logged, ok=bool(ok))

    def set_tool(self, tool: str) -> None:
        ok = S.set_tool(self.state, tool)
        self._after(ok)
        self.trace("tool", tool=tool, ok=ok)
        if ok and tool == "patch" and self.state.loaded and S.patch_edit(self.state) is None:
            self.open_dialog("patch")
        self.prepare_ahead()

    def set_patch_field(self, name: str, value) -> None:
        if S.set_patch_field(self.state, name, value):
            self._patch_changed("field")
        self.apply_state()

    def _patch_changed(self, how: str) -> None:
        e = self.state.edit
        self.trace("patch_placed", how=how, transform=e.patch.transform(), revision=e.revision)
        if self.state.auto_solve:
            self._solve_due = time.perf_counter() + SOLVE_DEBOUNCE_S

    def prepare_ahead(self) -> None:
        """With a drawing tool on a paused frame, preprocess it (§4) before the stroke ends, so the first
        preview waits only for the solve."""
        st = self.state
        if st.tool == "camera" or not st.loaded or st.playing or st.busy:
            return
        seq, frame = st.sequence, st.frame
        # on the design grid and with the opening the solve will use
        how = act.preparation(st.tool, st.params)
        self.solver.submit("prepare", lambda: None if self.closing else self._prepare_job(seq, frame, *how))

    def set_param(self, name: str, value) -> None:
        before = self.state.params.get(name)
        if S.set_param(self.state, name, value):
            self._solve_due = time.perf_counter() + SOLVE_DEBOUNCE_S
        if name in ("design_resolution", "open_cells") and self.state.params.get(name) != before:
            self.prepare_ahead()                   # the frame prepared anew, before the stroke
        self.apply_state()

    def toggle(self, name: str) -> None:
        ok = S.toggle(self.state, name)
        self.trace("toggled", name=name, ok=ok, value=getattr(self.state, name, None))
        self._after(ok)

    def set_accept_mode(self, text, index) -> None:
        self.state.accept_mode = ACCEPT_MODES[int(index)]
        self.apply_state()

    def undo(self) -> None:
        self._history(S.undo, "undo")

    def redo(self) -> None:
        self._history(S.redo, "redo")

    def _history(self, step, name: str) -> None:
        ok = step(self.state)
        self.trace(name, ok=ok)
        if ok:
            self.autosave()
            self._shown_changed()          # the sequence shown changed: its frames, its simulation
        self._after(ok)

    def cancel_job(self) -> None:
        """Esc / Cancel: the accept (or replay) in progress alone, else the background simulation."""
        what = S.cancel_target(self.state)
        if what == "simulate":
            self._sim_stop.set()
            self._say("Stopping the simulation…")
        elif what is not None:
            self.cancel_event.set()
            self._say(f"Cancelling {what}…")
        self.trace("cancel", what=what)
        self.apply_state()

    def quit(self) -> None:
        self._quitting = True
        self.window.close()
