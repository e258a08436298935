"""The window itself: its widgets and their layout, the content revision, the tick loop and closing.

Open3D's loop waits for events (the window draws inside them), then ticks:
:meth:`Loop._on_layout` runs in every draw and records the revision it shows,
:meth:`Loop._on_tick` counts stalls, keeps the window redrawing a while after
a change, fires the debounced solve, advances playback
(:meth:`gui.playback.Playback._play_tick`) and the open dialog
(:meth:`gui.dialogs.Dialogs._dialog_tick`). A close request is decided a tick
later (Open3D asks to close on Esc). Mixed into :class:`gui.app.Editor`.
"""
from __future__ import annotations

import os
import time

import numpy as np
import open3d.visualization.gui as gui
from open3d.visualization import rendering

from . import scene_view as sv
from . import stamp
from .widgets import Panel

STALL_MS = 100.0
STARTUP_S = 1.5            # stalls are not counted while the window starts (Filament compiles its shaders)
REDRAW_FOR_S, REDRAW_EVERY_S = 1.0, 0.1
#: the keep-alive redraws' interval while a solve runs: a lavapipe frame takes 150–200 ms of both cores,
#: so redrawing an unchanged view every 0.1 s took the solver's CPU (release → first preview 2.7× the
#: solve's own time); what changes while it solves (a preview, the status) redraws when it comes
REDRAW_SOLVING_EVERY_S = 0.5
#: no draw of ours from a solve's submission until its first preview (at most this long): each draw
#: takes both cores on lavapipe, which the solve's first step needs too, and the preview's draw
#: shows the new status as well
HOLD_FIRST_STEP_S = 0.6
CLOSE_DECIDE_S = 0.2           # a close request this close to an Esc key came from the key
#: MSAA samples of the view. Open3D's SceneWidget draws with 4 ("best"), drops to 1 while the user
#: navigates and goes back to 4 0.2 s later with a redraw of its own; it takes any count but 1 for
#: "best". On lavapipe 4 samples cost about twice 2 (the level-of-detail surface offscreen, in
#: bench/gui_bench.py: 129-149 ms against 60-74 ms), and 2 still smooth the edges.
SAMPLES = 2


class Loop:
    """Widgets, layout, revisions, ticks and closing of :class:`gui.app.Editor` (uses its state, window, trace,
    workers and the other mixins' methods)."""

    def _build(self) -> None:
        em = self.em
        w = self.window
        self.scene = gui.SceneWidget()
        self.scene.scene = rendering.Open3DScene(w.renderer)
        self.scene.scene.set_background(sv.background())
        self.scene.scene.show_axes(False)
        self.scene.scene.set_lighting(rendering.Open3DScene.LightingProfile.NO_SHADOWS,
                                      np.array([-0.35, -1.0, -0.55], np.float32))
        self.scene.set_on_mouse(self._on_mouse)
        self.scene.scene.view.set_sample_count(SAMPLES)
        self._samples_due = None       # when to put SAMPLES back after the widget's navigation (see input)
        w.add_child(self.scene)

        self.widgets = Panel(w, self, em)
        self.panel, self.bar = self.widgets.panel, self.widgets.bar
        self._stamp = None
        self._strip_at = None
        # while this file exists the window keeps drawing (the driver waits for a screenshot: lavapipe
        # presents a frame only once later frames follow it, so the last frames before a pause stay unseen)
        self._draw_on = self.trace.path + ".draw-on" if self.trace.on else None
        if self.trace.on:                        # the revision stamp (gui.stamp), added last: drawn on top
            self._stamp = gui.Vert()
            self._stamp.add_child(gui.Label(""))          # an empty container draws no background
            w.add_child(self._stamp)

    def _on_layout(self, ctx) -> None:
        r = self.window.content_rect
        em = self.em
        pw = int(min(max(22 * em, 0.25 * r.width), 0.45 * r.width))
        bh = int(self.bar.calc_preferred_size(ctx, gui.Widget.Constraints()).height)
        vw, vh = max(1, r.width - pw), max(1, r.height - bh)
        self.scene.frame = gui.Rect(r.x, r.y, vw, vh)
        self.bar.frame = gui.Rect(r.x, r.y + vh, vw, bh)
        self.panel.frame = gui.Rect(r.x + vw, r.y, pw, r.height)
        if self._view_size != (vw, vh):
            self.touch()
            first = self._view_size is None
            self._view_size = (vw, vh)
            if first or self.state.dim == 0:
                self.reset_view()
            else:
                self._fit_projection()
            self.trace("layout", window=[r.x, r.y, r.width, r.height], view=[r.x, r.y, vw, vh],
                       panel=[r.x + vw, r.y, pw, r.height], bar=[r.x, r.y + vh, vw, bh],
                       stamp=[r.x, r.y + vh - stamp.SIZE, stamp.WIDTH, stamp.SIZE])
        # the layout runs inside a draw (Window::OnDraw lays out, then renders), before the widgets'
        # callbacks: this draw shows the content of the current revision, or newer
        self._draws.append(self.revision)
        if self._stamp is not None:
            self._stamp.frame = gui.Rect(r.x + stamp.WIDTH - stamp.SIZE, r.y + vh - stamp.SIZE, stamp.SIZE, stamp.SIZE)
            self._stamp.background_color = gui.Color(*stamp.color(self.revision))

    def _draw_strip(self) -> bool:
        """The timeline's strip follows the slider's layout (gui.widgets.Panel.draw_strip); True when it moved."""
        self.widgets.draw_strip()
        at = self.widgets.strip_frame()
        if at == self._strip_at:
            return False
        self._strip_at = at
        self.touch()                    # a revision of its own: a screenshot of it waits for the strip's move
        self.trace("strip", frame=list(at))
        return True

    def touch(self, keep_drawing: bool = True) -> None:
        """What the view shows may change from here on: a new content revision. Called at the start of
        every main-thread entry (events, posted functions, menu items) and after every apply_state, so a
        trace record written in between carries the revision whose draw shows its state. Keeps the
        window redrawing a while (Filament can drop a redraw)."""
        self.revision += 1
        if keep_drawing:
            self._redraw_until = time.perf_counter() + REDRAW_FOR_S

    def _on_tick(self) -> bool:
        now = time.perf_counter()
        st = self.state
        if self._first_tick is None:
            self._first_tick = now
        if self._last_tick is not None and now - self._first_tick > STARTUP_S:
            gap = (now - self._last_tick) * 1e3
            if os.environ.get("LIQUIDCTL_GUI_DEBUG") and gap > 100:
                self.trace("gap", ms=gap, last_tick_ms=getattr(self, "_tick_ms", None))
            self.stalls["max_ms"] = max(self.stalls["max_ms"], gap)
            solving = st.edit is not None and st.edit.solving
            working = st.busy is not None or solving or self.solver.running is not None \
                or st.simulating is not None
            if working:
                self.stalls["busy_ticks"] += 1
                self.stalls["max_busy_ms"] = max(self.stalls["max_busy_ms"], gap)
                if gap > STALL_MS:
                    self.stalls["count_over_100ms_busy"] += 1
                    self.trace("stall", ms=gap, busy=st.busy, solving=solving, job=self.solver.running)
            elif self.loader.running is None:
                self.stalls["max_idle_ms"] = max(self.stalls["max_idle_ms"], gap)
        self._last_tick = now
        strip_moved = self._draw_strip()
        self._draws_ended(now)
        held = self.draws_held(now)
        if not held:
            self._set_detail(now)
        if self._close_asked is not None and now - self._close_asked > CLOSE_DECIDE_S:
            esc = abs(self._escape_t - self._close_asked) < CLOSE_DECIDE_S
            self._close_asked = None
            self.touch()
            self.trace("close_request", escape=esc)
            if not esc:                                # the window manager's close button (not from inside a tick)
                self.app.post_to_main_thread(self.window, self.quit)
        self._dialog_tick(now)
        # a dialog keeps drawing: Open3D does not redraw after a mouse press on it, and its widgets
        # (Dear ImGui) only read input when they draw
        drawing_on = now < self._redraw_until or self._dialog is not None \
            or (self._draw_on is not None and os.path.exists(self._draw_on))
        solving = st.edit is not None and st.edit.solving
        redraw = drawing_on and now - self._last_redraw >= (REDRAW_SOLVING_EVERY_S if solving else REDRAW_EVERY_S)
        if redraw:
            self._last_redraw = now
        if self._solve_due is not None and now >= self._solve_due:
            self._solve_due = None
            e = st.edit
            if e is not None and not e.drawing and not e.solved:
                self.touch()
                self.request_solve()
                redraw = True
        if self._play_tick(now):
            redraw = True
        if self._samples_due is not None and now >= self._samples_due:
            # before the widget's own tick (Window::OnTickEvent ticks it after this callback): it then
            # sees "best" and does not redraw at 4 samples; the view is drawn once more at SAMPLES
            # (while draws are held, at the first tick after the hold)
            self.scene.scene.view.set_sample_count(SAMPLES)
            if not held:
                self._samples_due = None
                redraw = True
        redraw = (redraw or strip_moved) and not held
        self._tick_ms = (time.perf_counter() - now) * 1e3
        if redraw and os.environ.get("LIQUIDCTL_GUI_DEBUG"):
            self.trace("tick_redraw", frame=st.frame, status=st.status[:40])
        if self.trace.on:
            # every draw, whoever asked for it, then runs _on_layout, which is how draws are seen
            self.window.set_needs_layout()
        return redraw

    def hold_draws(self, seconds: float) -> None:
        """No redraw for ``seconds`` (0: end the hold now; see :data:`HOLD_FIRST_STEP_S`)."""
        self._hold_until = time.perf_counter() + seconds if seconds > 0 else 0.0

    def draws_held(self, now: float | None = None) -> bool:
        return (time.perf_counter() if now is None else now) < self._hold_until

    def _draws_ended(self, now: float) -> None:
        """The draws since the last tick have ended (Open3D's loop: wait for events, in which the window
        draws, then tick): ``drawn`` counts them. Ended is not on the screen: the renderer presents
        frames later (see gui.stamp)."""
        if not self._draws:
            return
        first = self._draws[0]
        self.n_draws += len(self._draws)
        self.trace("drawn", draws=self.n_draws, drew=self._draws[-1])
        self._draws = []
        left = []
        for what, since, eid, rev in self._await_draw:
            if first >= rev or not self.trace.on:            # untraced windows do not see their draws
                drawn = (now - self._release_t) * 1e3 if self._release_t else None
                self.preview_latency.append(drawn)
                self.trace("preview_drawn", edit=eid, since_release_ms=drawn)
            else:
                left.append((what, since, eid, rev))
        self._await_draw = left

    def _on_close(self) -> bool:
        # Open3D asks to close the window when Esc is pressed (before it hands over the key): a close
        # request is decided on the next ticks, once it is known whether an Esc came with it
        if not self._quitting:
            self._close_asked = time.perf_counter()
            return False
        self.closing = True
        self.cancel_event.set()
        self._sim_stop.set()
        self.trace("closing", busy=self.state.busy, solving=bool(self.state.edit and self.state.edit.solving))
        return True

    def shutdown(self, timeout: float = 30.0) -> None:
        """After the window closed: stop the workers (a running solve finishes; long jobs were cancelled)."""
        self.closing = True
        self.cancel_event.set()
        self._sim_stop.set()
        t0 = time.perf_counter()
        # the solver process holds only caches: it goes at once (a frame's preprocessing takes seconds),
        # and the solver thread waiting on it ends with it
        self.compute.close(timeout=0.5)
        ok = self.simulator.stop(timeout) & self.solver.stop(timeout) & self.loader.stop(5.0)
        pl = self.play_intervals
        self.trace("summary", workers_stopped=ok, shutdown_ms=(time.perf_counter() - t0) * 1e3,
                   stalls=self.stalls, preview_latency_ms=self.preview_latency,
                   play_interval_ms={"n": len(pl), "mean": float(np.mean(pl)) if pl else None,
                                     "max": float(np.max(pl)) if pl else None})
