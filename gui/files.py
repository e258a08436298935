"""Opening and saving: sequences, sessions, scenes and mesh patches in; the session out (Ctrl+S, and
autosaved after every accepted edit, undo and redo when the editor has a ``--session``).

Bad input leaves everything as it was and says why on the status line. A
scene opened here is simulated by :meth:`gui.tasks.Jobs.simulate`, a session's
edits replayed by :meth:`gui.tasks.Jobs.replay`. Mixed into
:class:`gui.app.Editor`.
"""
from __future__ import annotations

import time
from pathlib import Path

from liquidctl.keyframe import EditParams, design_dx

from . import actions as act
from . import state as S


class Files:
    """Reading and writing files for :class:`gui.app.Editor` (uses its state, workers, post and trace)."""

    def open_sequence(self, path) -> bool:
        try:
            p = act.refresh(path)
        except Exception as err:
            return self._after(S.refuse(self.state, f"Not opened: {act.describe_error(err)}"))
        m = p.seq.manifest
        S.load_sequence(self.state, str(path), p.dim, p.size, p.seq.frames_written, float(m["fps"]),
                        bool(m.get("complete")))
        S.say(self.state, f"Opened {path}: {p.dim}D, {p.seq.frames_written} frames")
        self.trace("opened", path=str(path))
        self._after(True)
        return True

    def open_path(self, path: str) -> None:
        """Ctrl+O: a sequence (its directory or manifest.json), a session (.json) for the open sequence,
        or a scene (.toml) to simulate. Bad input leaves everything as it was."""
        st = self.state
        if st.busy:
            return self._after(S.refuse(st, f"Busy ({st.busy}): wait or cancel"))
        if st.simulating:
            return self._after(S.refuse(st, "Still simulating: stop it (Esc) before opening something else"))
        try:
            kind, what = act.classify(path)
        except Exception as err:
            return self._after(S.refuse(st, f"Not opened: {act.describe_error(err)}"))
        if kind == "sequence":
            self.open_sequence(what)
        elif kind == "scene":
            self.simulate(what)
        else:
            if st.root is None:
                return self._after(S.refuse(st, "Open the session's sequence first"))
            try:
                edits = act.read_session(what, st.root)
            except act.GuiInputError as err:
                return self._after(S.refuse(st, f"Not opened: {err}"))
            self.replay(edits)

    def open_patch(self, path: str) -> None:
        """Read a mesh patch (on the loader thread) and make it the edit in progress, placed on the liquid
        surface under the view's centre at a first scale (gui.state.fit_scale)."""
        st = self.state
        if not st.loaded:
            return self._after(S.refuse(st, "Mesh patch: no frame loaded"))
        if st.dim != 3:
            return self._after(S.refuse(st, "Mesh patches are for 3D scenes"))
        cam, view = self.camera(), self.view(st.sequence, st.frame)
        # the first scale in the cells the patch is remeshed in: the design grid's when there is one
        size, dx = st.size, design_dx(act.project(st.root).model, EditParams(
            design_resolution=int(st.params.get("design_resolution", 0))))

        def job():
            try:
                V, F = act.read_patch(path)
                anchor = act.patch_anchor(cam, view, size)
            except act.GuiInputError as err:
                msg = f"Patch not loaded: {err}"
                self.post(lambda: self._after(S.refuse(self.state, msg)))
                return
            pl = S.Placement(str(Path(path).expanduser().resolve()), V, F, anchor, scale=S.fit_scale(V, size, dx))

            def done():
                if S.begin_patch(self.state, pl, cam.to_json()):
                    self._patch_dir = str(Path(pl.mesh).parent)
                    self.trace("patch_loaded", path=pl.mesh, vertices=len(V), faces=len(F), position=pl.position,
                               scale=pl.scale, transform=pl.transform())
                    self._release_t = time.perf_counter()
                    if self.state.auto_solve:
                        self.request_solve()
            self.post(done)
        self.loader.submit("patch", job)

    def save(self) -> None:
        st = self.state
        if not st.loaded:
            return self._after(S.refuse(st, "Nothing to save: no sequence loaded"))
        edits = S.session_edits(st)
        path = st.session_path or (str(Path(st.work_dir) / "session.json") if st.work_dir else None)
        if path is None:
            return self._after(S.refuse(st, "No session path"))
        try:
            act.save_session(path, edits, act.project(st.root).model, st.n_frames)
        except act.GuiInputError as err:
            return self._after(S.refuse(st, f"Not saved: {err}"))
        except OSError as err:
            return self._after(S.refuse(st, f"Not saved: {path}: {err.strerror}"))
        pending = st.edit is not None and edits and edits[-1] is st.edit.session_edit
        S.say(st, f"Saved {len(edits)} edit(s) to {path}" + (" (the last one not yet accepted)" if pending else ""))
        self.trace("saved", path=path, edits=len(edits))
        self._after(True)

    def autosave(self) -> None:
        st = self.state
        if not st.session_path:
            return
        edits = S.session_edits(st, include_pending=False)
        if not edits:
            return
        try:
            act.save_session(st.session_path, edits, act.project(st.root).model, st.n_frames)
            self.trace("autosaved", path=st.session_path, edits=len(edits))
        except Exception as err:
            self._say(f"Autosave failed: {act.describe_error(err)}")
