"""The liquidctl editor window (Open3D gui): ``liquidctl gui [SEQ|SCENE] [--session PATH]``.

Layout: the 3D view of the current frame (left), the side panel (tools,
edit parameters, solve / accept, view toggles, progress), the timeline and
the status line (bottom). Keys:

====================  =========================================================
C S B M D             camera (default) / free-surface, boundary, medial stroke / drag
V                     velocity arrow: press on the liquid, drag to the target velocity (2D: 5 m/s per metre of
                      arrow; 3D: per metre in the view plane at the liquid under the press point); checked on release;
                      Shift+drag first brushes a longer region for the arrow drawn next
P                     mesh patch: load one (path dialog), then drag moves it, Shift+drag turns it,
                      Ctrl+drag scales it (also the panel's fields); it re-solves on release
Enter                 solve (strokes and drags also solve when the mouse is released)
A                     accept: blend and re-simulate (``liquidctl edit``), progress + cancel
Ctrl+Z, Ctrl+Shift+Z  undo / redo (the edit in progress first, then accepted edits)
Ctrl+S, Ctrl+O        save the session (``--session``; autosaved on accept) / open a sequence, session,
                      scene or mesh patch (type the path, Enter; or Browse...)
Space, ←/→, Home/End  play or pause / step / first or last frame
G, F, Esc, Ctrl+Q     ghost of the parent frame / frame the domain / cancel the accept (else stop the
                      simulation) / quit
====================  =========================================================

Camera tool: 3D — Open3D's orbit (left drag), pan (Ctrl/middle drag) and
zoom (wheel); 2D — left drag pans, the wheel zooms. With a drawing tool a
left drag draws, the wheel still zooms.

Everything the panel changes goes into :class:`gui.state.EditorState`
first; :meth:`Editor.apply_state` pushes the state into the widgets and the
scene. Solves, frame loading and simulations run on worker threads
(:class:`gui.jobs.Worker`) that reach the window only through
``post_to_main_thread``; a scene simulates on its own worker while the frames
written are edited (:mod:`gui.state`'s docstring: accept stops it, edits, and
it resumes on the edited sequence). Set ``LIQUIDCTL_GUI_TRACE=FILE`` to get a JSON-lines
trace of what the window did and when (the tests read it).

This module assembles :class:`Editor` from one mixin per concern. The
mixins hold methods and their own constants; ``Editor.__init__`` sets the
attributes they share (the widgets are made in :meth:`gui.loop.Loop._build`),
and no two mixins define the same method (tests/test_gui.py checks), so
their order does not matter:

=====================  ==================================================================
:mod:`gui.loop`        widgets and layout, content revisions, the tick loop, closing
:mod:`gui.display`     state → window: the widgets and the 3D scene's layers, level of detail
:mod:`gui.camera`      the view's camera, framing the domain, 2D pan and zoom
:mod:`gui.frames`      frames loaded on the loader thread and cached
:mod:`gui.input`       key bindings and mouse events (strokes, drags, patch placement)
:mod:`gui.commands`    the panel's / keys' / menu's commands; post and status reporting
:mod:`gui.playback`    the timeline: go to, step, play
:mod:`gui.files`       opening sequences, sessions, scenes, mesh patches; saving the session
:mod:`gui.dialogs`     the path dialog (Ctrl+O, P)
:mod:`gui.tasks`       the long jobs: solve (via gui.compute), accept, simulate, replay
=====================  ==================================================================

Below them: :mod:`gui.state` (EditorState, no Open3D), :mod:`gui.actions`
(the liquidctl calls), :mod:`gui.widgets` (the panel), :mod:`gui.scene_view`
(Open3D geometry), :mod:`gui.jobs` (worker threads), :mod:`gui.compute` (the
solver process the solve jobs hand their work to), :mod:`gui.trace` and
:mod:`gui.stamp` (what the tests read).
"""
from __future__ import annotations

import logging
import os
import sys
import threading
from collections import OrderedDict
from pathlib import Path

import open3d.visualization.gui as gui

from . import actions as act
from . import state as S
from .camera import CameraControl
from .commands import Commands
from .compute import Compute
from .dialogs import Dialogs
from .display import Display
from .files import Files
from .frames import Frames
from .input import Input
from .jobs import Worker
from .loop import Loop
from .playback import Playback
from .tasks import Jobs
from .trace import Trace

log = logging.getLogger("liquidctl.gui")

MENU_OPEN, MENU_SAVE, MENU_QUIT, MENU_UNDO, MENU_REDO, MENU_SOLVE, MENU_ACCEPT, MENU_GHOST, MENU_RESET = range(1, 10)


class Editor(Loop, Display, CameraControl, Frames, Input, Commands, Playback, Files, Dialogs, Jobs):
    """The editor window on ``state``, writing ``trace``; the mixins (see the module's table) hold its methods."""

    def __init__(self, state: S.EditorState, trace: Trace, width: int = 1280, height: int = 800):
        self.state = state
        self.trace = trace
        self.app = gui.Application.instance
        self.closing = False
        self.cancel_event = threading.Event()
        self.solver = Worker("solve")                 # its jobs hand the work to the solver process:
        self.compute = Compute()                      # preprocessing and solves (gui.compute)
        self.loader = Worker("load")
        self.simulator = Worker("simulate")           # the background simulation (gui.tasks), beside the solves
        self._sim_stop = threading.Event()            # set: the running simulation stops after its frame
        self.pending_replay = None                    # a --session's edits for a scene: replayed once simulated
        # gui.frames and gui.tasks
        self.views: OrderedDict = OrderedDict()       # (sequence, frame) → actions.FrameView
        self._view_wanted = None
        # gui.display
        self.shown: dict = {}                         # scene layer → key of what it shows
        self._layer_names: dict = {}                  # scene layer → geometry names
        self._lod_names: dict = {}                    # geometry name → True: coarse surface, False: full one
        self._coarse = False
        self._deferred: dict = {}                     # geometry name → (geometry, material): a full surface not added while coarse
        self._moving_until = 0.0
        self._static_for = None
        self._mats = None
        # gui.input and gui.camera
        self._ctrl = self._shift = False
        self._patch_drag = None
        self._view_size = None
        self._cam2d = None
        self._pan_from = None
        # gui.dialogs
        self._dialog = None                           # "open" | "patch" while a dialog is shown
        self._dialog_text = self._dialog_value = self._dialog_submit_due = self._dialog_dir = None
        self._dialog_buttons, self._dialog_traced, self._dialog_close_due = {}, False, False
        # gui.loop: closing, ticks, redraws
        self._quitting, self._close_asked, self._escape_t = False, None, -1e9
        self._last_tick = self._first_tick = None
        self._redraw_until = self._last_redraw = 0.0
        self._hold_until = 0.0                        # gui.loop.hold_draws
        # gui.tasks: the solve in flight and the preview's latency
        self._solve_due = None
        self._latest = None                           # (edit id, revision) of the newest solve
        self._release_t = None
        self._await_draw = []
        # what the view shows, versioned (see touch); the revision of each draw since the last tick
        self.revision = 0
        self._draws: list = []
        self.n_draws = 0
        trace.revision = lambda: self.revision
        self.stalls = {"max_ms": 0.0, "max_idle_ms": 0.0, "max_busy_ms": 0.0, "count_over_100ms_busy": 0,
                       "busy_ticks": 0}
        # gui.playback
        self._play_next = 0.0
        self._play_shown = None
        self.play_intervals: list = []
        self.preview_latency: list = []

        self.window = self.app.create_window("liquidctl editor", width, height)
        self.em = self.window.theme.font_size
        self._build()
        self.window.set_on_layout(self._on_layout)
        self.window.set_on_key(self._on_key)
        self.window.set_on_tick_event(self._on_tick)
        self.window.set_on_close(self._on_close)
        def entry(fn):
            return lambda: (self.touch(), fn())
        for mid, fn in ((MENU_OPEN, lambda: self.open_dialog("open")), (MENU_SAVE, self.save), (MENU_QUIT, self.quit),
                        (MENU_UNDO, self.undo), (MENU_REDO, self.redo), (MENU_SOLVE, self.request_solve),
                        (MENU_ACCEPT, self.accept), (MENU_GHOST, lambda: self.toggle("ghost")),
                        (MENU_RESET, self.reset_view)):
            self.window.set_on_menu_item_activated(mid, entry(fn))


def _menu() -> None:
    app = gui.Application.instance
    if app.menubar is not None:
        return
    m = gui.Menu()
    f = gui.Menu()
    f.add_item("Open...  Ctrl+O", MENU_OPEN)
    f.add_item("Save session  Ctrl+S", MENU_SAVE)
    f.add_separator()
    f.add_item("Quit  Ctrl+Q", MENU_QUIT)
    e = gui.Menu()
    e.add_item("Solve  Enter", MENU_SOLVE)
    e.add_item("Accept  A", MENU_ACCEPT)
    e.add_item("Undo  Ctrl+Z", MENU_UNDO)
    e.add_item("Redo  Ctrl+Shift+Z", MENU_REDO)
    v = gui.Menu()
    v.add_item("Ghost  G", MENU_GHOST)
    v.add_item("Frame the domain  F", MENU_RESET)
    m.add_menu("File", f)
    m.add_menu("Edit", e)
    m.add_menu("View", v)
    app.menubar = m


def _warm_up() -> None:
    """Import what the workers need before the window opens: loading extension modules holds the
    GIL, which would freeze the window the first time a solve runs, and pymeshlab loaded by a worker
    while the window draws corrupts the heap (the process aborts at exit; measured). On a machine with few cores,
    leave one for drawing the window (torch's pool is shared by the solve and the simulation)."""
    import torch

    from .compute import import_solver_modules

    import_solver_modules(("liquidctl.edit", "liquidctl.render_sequence"))
    cores = os.cpu_count() or 1
    if cores <= 4 and torch.get_num_threads() >= cores > 1:
        torch.set_num_threads(cores - 1)


def main(target: str | None = None, session_path: str | None = None) -> int:
    """Open the editor on a sequence directory, or simulate a scene (name or .toml) first; blocks until the
    window closes and returns 0. Bad arguments raise SequenceError / SceneError / SessionError (and
    liquidctl.cli.InputError when there is no display) before any window opens."""
    from liquidctl.session import load_session
    from sim.sequence import SequenceError

    if not logging.getLogger().handlers and not log.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("liquidctl gui: %(message)s"))
        log.addHandler(h)
        log.setLevel(logging.INFO)
        log.propagate = False
    kind, what = (None, None) if target is None else act.classify(target)
    if kind == "session":
        raise SequenceError(target, "target", "a session needs its sequence: liquidctl gui SEQ --session FILE")
    edits = None
    if session_path and Path(session_path).exists():
        if kind is None:
            raise SequenceError(session_path, "session", "give the sequence the session applies to")
        if kind == "sequence":
            p = act.project(what)
            model, n = p.model, p.seq.frames_written
        else:
            model, n = what.model(), what.frames
        edits = load_session(session_path, model, n).edits
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        from liquidctl.errors import InputError

        raise InputError("gui: no display (DISPLAY is not set); run it under X, or headless with "
                         "xvfb-run -a -s '-screen 0 1280x800x24' liquidctl gui ...")
    if os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        from liquidctl.errors import InputError

        from .xdisplay import reachable

        if reachable(os.environ["DISPLAY"], patience_s=5.0) is False:   # Open3D would run headless, with no window
            raise InputError(f"gui: cannot open the display DISPLAY={os.environ['DISPLAY']}: is its X server "
                             "running? (headless: xvfb-run -a -s '-screen 0 1280x800x24' liquidctl gui ...)")
    _warm_up()
    work = act.make_work_dir(session_path, "edits")
    trace = Trace(os.environ.get("LIQUIDCTL_GUI_TRACE"))
    state = S.EditorState(session_path=str(Path(session_path).resolve()) if session_path else None,
                          work_dir=str(work))
    app = gui.Application.instance
    app.initialize()
    _menu()
    editor = Editor(state, trace)
    log.info("work directory %s", work)
    # the work folder holds what the user made (accepted edits, the autosaved session): say where it is,
    # since without --session it is a temporary folder nobody named
    print(f"liquidctl gui: accepted edits and the autosaved session go to {work}", file=sys.stderr, flush=True)
    trace("started", work_dir=str(work), target=target, session=session_path)
    if kind == "sequence":
        editor.open_sequence(what)
    elif kind == "scene":
        editor.simulate(what)
    else:
        S.say(state, "Open a sequence or a scene with Ctrl+O")
    if edits:
        if kind == "sequence":
            editor.replay(edits)
        else:                                          # once the scene's simulation has finished
            editor.pending_replay = edits
    editor.apply_state()
    app.run()
    editor.shutdown()
    try:
        work.rmdir()                                   # only when nothing was written there
    except OSError:
        print(f"liquidctl gui: your accepted edits are in {work}", file=sys.stderr, flush=True)
    trace("exit")
    trace.close()
    return 0


def _cli(argv=None) -> int:
    import argparse

    from liquidctl.errors import InputError
    from liquidctl.session import SessionError
    from sim.scene import SceneError
    from sim.sequence import SequenceError

    ap = argparse.ArgumentParser(prog="python -m gui", description="The liquidctl editor (liquidctl gui).")
    ap.add_argument("target", nargs="?")
    ap.add_argument("--session")
    a = ap.parse_args(argv)
    try:
        return main(a.target, a.session)
    except (SequenceError, SceneError, SessionError, InputError) as e:
        print(f"liquidctl gui: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(_cli())
