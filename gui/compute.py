"""The editor's solver process: a frame's §4 preprocessing and its keyframe solves, out of the window's process.

Open3D draws the window with the GIL held, so a solver *thread* in the window's
process stops for the whole of every draw: on this 2-core machine a thread of
small torch ops keeps 15–27 % of its pace while a window draws, with a core to
spare (``bench/gil_bench.py``), and a solve's first step waited out the redraw
that follows the mouse release. The editor (:class:`gui.tasks.Jobs`) therefore hands preprocessing and
solves to one child process through :class:`Compute`; the child keeps the
prepared frames (the four newest) and answers one request at a time. No
Open3D here or in the child.

Messages are pickled tuples on a socket pair (:class:`multiprocessing.connection.Connection`):

- to the child: ``("prepare", seq, frame, design_resolution, open_cells)``, ``("solve", token, seq, n_frames, edit)``,
  ``("latest", token)`` (the newest solve; a solve whose token is older stops
  at its next LM step), ``("quit",)``;
- from the child: ``("prepared", info)``, ``("preview", token, points, report, ms)``,
  ``("solved", token, outcome, info, view)``, ``("failed", token, kind, message)`` with
  kind ``"input"`` (the edit cannot be solved: the user's to fix) or ``"error"``.

``info`` is the preprocessing's trace record (``ms``, ``particles``, ``preview``)
when the request had to preprocess the frame, else None.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import socket
import subprocess
import sys
import threading
import time
import traceback
from collections import OrderedDict
from multiprocessing.connection import Connection
from pathlib import Path

log = logging.getLogger("liquidctl.gui")

ROOT = Path(__file__).resolve().parents[1]
KEEP_PREPARED = 4
#: what solves import, loaded before the first request (a first solve would otherwise pay for it)
SOLVER_MODULES = ("liquidctl.keyframe", "liquidctl.preprocess", "liquidctl.lift", "liquidctl.patches",
                  "scipy.spatial", "skimage.measure", "embreex.rtcore_scene", "pymeshlab")


def import_solver_modules(extra=()) -> None:
    import importlib

    for m in SOLVER_MODULES + tuple(extra):
        try:
            importlib.import_module(m)
        except ImportError:
            pass


class SolverGone(RuntimeError):
    """The solver process ended (killed, out of memory); the next request starts a new one."""


class SolveFailed(RuntimeError):
    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


class Compute:
    """The window's side: starts the child, sends requests, reads the answers (from one thread at a time:
    the editor's solver worker); :meth:`latest` may be called from any thread."""

    def __init__(self):
        self._send_lock = threading.Lock()
        self.proc = None                         # started by the first request (a window that never solves
        self.conn = None                         # costs no process)
        self._latest = None
        self.closed = False

    def _start(self) -> None:
        ours, theirs = socket.socketpair()
        fd = theirs.fileno()
        with self._send_lock:
            self.proc = subprocess.Popen([sys.executable, "-m", "gui.compute", str(fd)],
                                         pass_fds=[fd], cwd=ROOT, stdin=subprocess.DEVNULL)
            theirs.close()
            self.conn = Connection(ours.detach())
        self._send(("latest", self._latest))

    def _send(self, msg) -> None:
        with self._send_lock:
            if self.conn is not None:
                self.conn.send(msg)

    def _recv(self):
        try:
            return self.conn.recv()
        except Exception as err:
            # closing the connection under a blocked recv (close() from the window's thread) can raise
            # other errors than EOF from inside multiprocessing; the child is gone either way
            if self.closed or isinstance(err, (EOFError, OSError)):
                raise SolverGone(f"the solver process ended ({self.proc.poll()})") from err
            raise

    def _ensure(self) -> None:
        if self.closed:
            raise SolverGone("the editor is closing")
        if self.proc is not None and self.proc.poll() is not None:
            log.warning("the solver process ended (exit %s); starting a new one", self.proc.returncode)
            self.conn.close()
            self.proc = None
        if self.proc is None:
            self._start()

    def latest(self, token) -> None:
        """The newest solve is ``token``: a running solve of another token stops (its answer is None)."""
        self._latest = token
        try:
            self._send(("latest", token))
        except OSError:
            pass                                 # gone: the next request restarts it

    def prepare(self, seq: str, frame: int, design_resolution: int = 0, open_cells: float | None = None):
        """Preprocess a frame ahead of its solves (on the design grid of ``design_resolution`` cells, 0: the
        sequence's; with the opening of ``open_cells`` cells, None: the default); the trace record, or None
        when it was prepared."""
        self._ensure()
        self._send(("prepare", seq, frame, design_resolution, open_cells))
        return self._answer(None)[1]

    def solve(self, token, seq: str, n_frames: int, edit, on_preview=None):
        """Solve ``edit`` (a :class:`gui.state.PendingEdit`) on its frame: ``(outcome, info, view)``, outcome
        a :class:`gui.actions.SolveOutcome` (its ``x`` left out) or None when a newer solve superseded it,
        view the post-warped frame's :class:`gui.actions.FrameView` or None. ``on_preview(points,
        report, ms)`` sees each preview as it comes. Raises :class:`SolveFailed`, :class:`SolverGone`."""
        self._ensure()
        self._send(("solve", token, seq, n_frames, edit))
        while True:
            msg = self._answer(token)
            if msg[0] == "preview":
                if on_preview is not None:
                    on_preview(*msg[2:])
                continue
            return msg[2], msg[3], msg[4]

    def _answer(self, token):
        while True:
            msg = self._recv()
            if msg[0] in ("preview", "solved", "failed") and msg[1] != token:
                continue                         # an older request's last words
            if msg[0] == "failed":
                raise SolveFailed(msg[2], msg[3])
            return msg

    def close(self, timeout: float = 5.0) -> None:
        """Ask the child to quit; kill it if it has not within ``timeout`` s (it may be mid-request)."""
        self.closed = True
        if self.proc is None:
            return
        try:
            self._send(("quit",))
        except OSError:
            pass
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            try:
                self.proc.wait(30)              # a big process under load takes a while to be torn down
            except subprocess.TimeoutExpired:
                log.warning("the solver process (pid %s) did not end when killed", self.proc.pid)
        self.conn.close()


# ----------------------------------------------------------------------------------------- the child
class _Server:
    def __init__(self, conn: Connection):
        from gui import actions as act

        self.act = act
        self.conn = conn
        self.latest = None
        self.waiting: list = []
        self.prepared: OrderedDict = OrderedDict()

    def prepare(self, seq: str, frame: int, design_resolution: int = 0, open_cells: float | None = None):
        """(Prepared, trace record or None). Raises GuiInputError for a design grid the session refuses."""
        if open_cells is None:                  # the edit's default, under one key with the same value given
            from liquidctl.keyframe import EditParams

            open_cells = EditParams().open_cells
        key = (seq, frame, design_resolution, float(open_cells))
        p = self.prepared.get(key)
        if p is not None:
            self.prepared.move_to_end(key)
            return p, None
        t0 = time.perf_counter()
        proj = self.act.project(seq)
        x, v = proj.frame_xv(frame)
        p = self.act.prepare(proj.model_at(frame), x, v=v, design_resolution=design_resolution,
                             open_cells=open_cells)
        self.prepared[key] = p
        while len(self.prepared) > KEEP_PREPARED:
            self.prepared.popitem(last=False)
        return p, {"sequence": seq, "frame": frame, "ms": (time.perf_counter() - t0) * 1e3,
                   "particles": len(p.x), "preview": len(p.preview)}

    def _read(self) -> None:
        """Take what came meanwhile: the newest token now, requests for later."""
        while self.conn.poll():
            msg = self.conn.recv()
            if msg[0] == "latest":
                self.latest = msg[1]
            else:
                self.waiting.append(msg)

    def solve(self, token, seq: str, n_frames: int, edit) -> None:
        act = self.act

        def stale():
            self._read()
            return self.latest != token or any(m[0] == "quit" for m in self.waiting)

        if stale():
            return self.conn.send(("solved", token, None, None, None))
        t0 = time.perf_counter()
        try:
            prep, info = self.prepare(seq, edit.frame, *act.preparation(edit.kind, edit.params))
            t1 = time.perf_counter()
            proj = act.project(seq)
            model = proj.model_at(edit.frame)
            fin = act.finalize_edit(edit, model, prep.frame, n_frames, fps=float(proj.scene.fps), design=prep.design)
            parts = {"prepare_ms": (t1 - t0) * 1e3, "controls_ms": (time.perf_counter() - t1) * 1e3}

            def on_preview(pts, rep):
                self.conn.send(("preview", token, pts, dict(rep, **parts), (time.perf_counter() - t0) * 1e3))

            out = act.solve(model, prep, fin, on_preview=on_preview, stale=stale)
            # the surface of the warped frame is meshed here too: in the window's process the meshing
            # (a second or more for a million particles) would wait out every draw as well
            view = act.frame_view(model, out.x) if out is not None and out.x is not None else None
            if out is not None:
                out = dataclasses.replace(out, x=None)
        except act.GuiInputError as err:
            return self.conn.send(("failed", token, "input", str(err)))
        except Exception as err:
            print(f"liquidctl gui: solve failed:\n{traceback.format_exc()}", file=sys.stderr, flush=True)
            return self.conn.send(("failed", token, "error", act.describe_error(err)))
        self.conn.send(("solved", token, out, info, view))

    def serve(self) -> None:
        while True:
            if self.waiting:
                msg = self.waiting.pop(0)
            else:
                try:
                    msg = self.conn.recv()
                except EOFError:                      # the window's process is gone
                    return
            kind = msg[0]
            if kind == "quit":
                return
            if kind == "latest":
                self.latest = msg[1]
            elif kind == "prepare":
                try:
                    self.conn.send(("prepared", self.prepare(*msg[1:])[1]))
                except self.act.GuiInputError:
                    self.conn.send(("prepared", None))    # ahead of a solve, which reports it to the user
                except Exception as err:
                    print(f"liquidctl gui: preprocessing failed:\n{traceback.format_exc()}", file=sys.stderr,
                          flush=True)
                    self.conn.send(("failed", None, "error", self.act.describe_error(err)))
            elif kind == "solve":
                self.solve(*msg[1:])


def _main(argv) -> int:
    fd = int(argv[0])
    import torch

    cores = os.cpu_count() or 1
    if cores <= 4 and torch.get_num_threads() >= cores > 1:
        # leave a core for drawing the window (lavapipe draws on every core it has; two torch threads
        # beside the drawing wait for each other whenever one of them is preempted). The child keeps the
        # normal priority: at nice 10 a frame's preprocessing took minutes beside any other load (a
        # background simulation, `stress -c 2`), and one thread cannot take the window's core anyway
        torch.set_num_threads(cores - 1)
    import_solver_modules()
    conn = Connection(fd)
    try:
        _Server(conn).serve()
    except (BrokenPipeError, ConnectionResetError, EOFError):
        pass
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
