"""The editor's side panel, timeline and status line (Open3D gui widgets).

:class:`Panel` builds the widgets, wiring each to an action of the editor,
and :meth:`Panel.update` shows an :class:`gui.state.EditorState` in them;
neither keeps state of its own. Sizes are in em (the theme's font size).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import open3d.visualization.gui as gui

from . import state as S
from . import timeline

ACCEPT_MODES = ("full", "preview", "keyframe")


class Panel:
    """Side panel (``panel``) and bottom bar (``bar``: timeline + status line) of ``window``.

    ``ed`` provides the actions: set_tool, set_param, toggle, set_accept_mode,
    request_solve, accept, undo, redo, save, open_dialog, reset_view, set_patch_field,
    cancel_job, goto, step, toggle_play.
    """

    def __init__(self, window, ed, em: float):
        panel = gui.ScrollableVert(0.3 * em, gui.Margins(0.5 * em, 0.5 * em, 0.5 * em, 0.5 * em))
        self.panel = panel
        panel.add_child(gui.Label("Tool"))
        grid = gui.VGrid(2, 0.25 * em)
        self.tool_buttons = {}
        for tool, key in S.TOOLS.items():
            b = gui.Button(f"{S.TOOL_LABELS[tool]} ({key})")
            b.toggleable = True
            b.horizontal_padding_em = 0.3
            b.set_on_clicked(lambda t=tool: ed.set_tool(t))
            self.tool_buttons[tool] = b
            grid.add_child(b)
        panel.add_child(grid)
        # long jobs (accept, simulate, replay): shown near the top, only while one runs
        self.progress_label = gui.Label("")
        self.progress = gui.ProgressBar()
        self.cancel = gui.Button("Cancel (Esc)")
        self.cancel.set_on_clicked(ed.cancel_job)
        for x in (self.progress_label, self.progress, self.cancel):
            panel.add_child(x)
        bgrid = gui.VGrid(2, 0.25 * em)
        self.buttons = {}
        for name, label, fn in (("solve", "Solve (Enter)", ed.request_solve), ("accept", "Accept (A)", ed.accept),
                                ("undo", "Undo (Ctrl+Z)", ed.undo), ("redo", "Redo (Ctrl+Shift+Z)", ed.redo),
                                ("save", "Save (Ctrl+S)", ed.save), ("open", "Open... (Ctrl+O)", ed.open_dialog)):
            b = gui.Button(label)
            b.horizontal_padding_em = 0.3
            b.set_on_clicked(fn)
            self.buttons[name] = b
            bgrid.add_child(b)
        panel.add_child(bgrid)

        params = gui.CollapsableVert("Edit parameters", 0.25 * em, gui.Margins(0.25 * em, 0, 0, 0))
        pgrid = gui.VGrid(2, 0.25 * em)
        self.param_widgets = {}
        for spec in S.PARAMS:
            lab = gui.Label(spec.label)
            lab.tooltip = spec.tip
            s = gui.Slider(gui.Slider.INT if spec.integer else gui.Slider.DOUBLE)
            s.set_limits(spec.lo, spec.hi)
            s.tooltip = spec.tip
            s.set_on_value_changed(lambda v, n=spec.name: ed.set_param(n, v))
            self.param_widgets[spec.name] = s
            pgrid.add_child(lab)
            pgrid.add_child(s)
        params.add_child(pgrid)
        self.ramp_label = gui.Label("")
        params.add_child(self.ramp_label)
        panel.add_child(params)

        patch = gui.CollapsableVert("Mesh patch (P)", 0.25 * em, gui.Margins(0.25 * em, 0, 0, 0))
        self.patch_label = gui.Label("(none: P loads one)")
        patch.add_child(self.patch_label)
        pg = gui.VGrid(2, 0.25 * em)
        self.patch_widgets = {}
        for name, label in zip(S.PATCH_FIELDS, ("x (m)", "y (m)", "z (m)", "turn x (deg)", "turn y (deg)",
                                                 "turn z (deg)", "scale")):
            w = gui.NumberEdit(gui.NumberEdit.DOUBLE)
            w.decimal_precision = 3 if name in ("x", "y", "z", "scale") else 1
            w.set_on_value_changed(lambda v, n=name: ed.set_patch_field(n, v))
            self.patch_widgets[name] = w
            pg.add_child(gui.Label(label))
            pg.add_child(w)
        patch.add_child(pg)
        panel.add_child(patch)
        self.patch_section = patch

        self.auto_solve = gui.Checkbox("Solve on mouse release")
        self.auto_solve.set_on_checked(lambda c: ed.toggle("auto_solve"))
        panel.add_child(self.auto_solve)
        row = gui.Horiz(0.25 * em)
        row.add_child(gui.Label("Accept mode"))
        self.mode_box = gui.Combobox()
        for m in ACCEPT_MODES:
            self.mode_box.add_item(m)
        self.mode_box.set_on_selection_changed(ed.set_accept_mode)
        row.add_child(self.mode_box)
        panel.add_child(row)


        view = gui.CollapsableVert("View", 0.25 * em, gui.Margins(0.25 * em, 0, 0, 0))
        self.checks = {}
        for name, label in (("ghost", "Ghost: parent frame (G)"), ("show_surface", "Liquid surface"),
                            ("show_particles", "Particles")):
            c = gui.Checkbox(label)
            c.set_on_checked(lambda _c, n=name: ed.toggle(n))
            self.checks[name] = c
            view.add_child(c)
        reset = gui.Button("Frame the domain (F)")
        reset.set_on_clicked(ed.reset_view)
        view.add_child(reset)
        panel.add_child(view)

        panel.add_child(gui.Label("Last solve"))
        self.report_label = gui.Label("")
        panel.add_child(self.report_label)
        panel.add_child(gui.Label("Accepted edits"))
        self.edits_label = gui.Label("(none)")
        panel.add_child(self.edits_label)
        window.add_child(panel)

        bar = gui.Vert(0.2 * em, gui.Margins(0.5 * em, 0.25 * em, 0.5 * em, 0.25 * em))
        tl = gui.Horiz(0.25 * em)
        self.timeline = {}
        for name, label, fn in (("first", "|<", lambda: ed.goto(0)), ("prev", "<", lambda: ed.step(-1)),
                                ("play", "Play", ed.toggle_play), ("next", ">", lambda: ed.step(1)),
                                ("last", ">|", lambda: ed.goto(10 ** 9))):
            b = gui.Button(label)
            b.horizontal_padding_em = 0.5
            b.set_on_clicked(fn)
            self.timeline[name] = b
            tl.add_child(b)
        self.slider = gui.Slider(gui.Slider.INT)
        self.slider.set_limits(0, 1)
        self.slider.set_on_value_changed(lambda v: ed.goto(int(v)))
        tl.add_child(self.slider)
        self.frame_label = gui.Label("frame - / -")
        tl.add_child(self.frame_label)
        # the frames an accept in progress re-simulates (gui.state.is_stale), in the timeline's row
        self.stale_label = gui.Label("")
        self.stale_label.text_color = gui.Color(1.0, 0.6, 0.1)
        tl.add_child(self.stale_label)
        bar.add_child(tl)
        # the strip under the slider (gui.timeline): a row of its own, as wide as the bar (a Vert's children
        # take its width); its image is transparent but for the columns under the slider
        self.strip_h = max(int(timeline.HEIGHT_EM * em), 4)
        self._strip_what, self._strip_key = timeline.marks(S.EditorState()), None
        self.strip = gui.ImageWidget(o3d.geometry.Image(np.zeros((self.strip_h, 1, 4), np.uint8)))
        self.strip.ui_image.scaling = gui.UIImage.Scaling.ANY
        bar.add_child(self.strip)
        self.status = gui.Label("")
        bar.add_child(self.status)
        self.bar = bar
        window.add_child(bar)

    def strip_frame(self) -> tuple:
        """The strip's coloured part in window pixels (x, y, width, height): under the slider."""
        f, s = self.strip.frame, self.slider.frame
        return s.x, f.y, s.width, f.height

    def draw_strip(self) -> None:
        """Redraw the strip's image when what it shows (gui.timeline.marks) or where the slider lies changed
        (Open3D lays out the bar after the window's layout callback: the strip follows a draw later)."""
        f = self.strip.frame
        x, _, w, h = frame = self.strip_frame()
        key = (self._strip_what, f.x, f.width, frame)
        if key == self._strip_key or f.width <= 0 or w <= 0 or h <= 0:
            return
        self._strip_key = key
        img = np.zeros((h, f.width, 4), np.uint8)
        a = min(max(x - f.x, 0), f.width)
        part = timeline.strip(self._strip_what, w, h)[:, :f.width - a]
        img[:, a:a + part.shape[1], :3], img[:, a:a + part.shape[1], 3] = part, 255
        self.strip.update_image(o3d.geometry.Image(img))

    def update(self, st: S.EditorState) -> None:
        """Show the state in the widgets (values are only written when they differ)."""
        for tool, b in self.tool_buttons.items():
            b.is_on = st.tool == tool
        three_d = not st.loaded or st.dim == 3        # mesh patches are a 3D tool: not offered on 2D scenes
        self.tool_buttons["patch"].visible = three_d
        self.patch_section.visible = three_d
        e = st.edit
        # the sliders of the parameters the edit in progress (else the tool's next edit) takes
        kind = e.kind if e is not None else {"camera": None, "velocity": "velocity", "drag": "drag",
                                              "patch": "patch"}.get(st.tool, "stroke")
        for spec in S.PARAMS:
            s = self.param_widgets[spec.name]
            s.enabled = S.param_applies(spec.name, kind)
            v = st.params[spec.name]
            cur = s.int_value if spec.integer else s.double_value
            if not np.isclose(cur, v, rtol=1e-5, atol=1e-9):
                if spec.integer:
                    s.int_value = int(v)
                else:
                    s.double_value = float(v)
        k = st.params["ramp_slope"]
        self.ramp_label.text = "F(t) = %.2ft³ %+.2ft²" % (k - 2, 3 - k)
        self.auto_solve.checked = st.auto_solve
        self.mode_box.selected_index = ACCEPT_MODES.index(st.accept_mode)
        for name, c in self.checks.items():
            c.checked = bool(getattr(st, name))
        pe = S.patch_edit(st)
        self.patch_label.text = Path(pe.patch.mesh).name if pe else "(none: P loads one)"
        values = pe.patch.fields() if pe else {}
        for name, w in self.patch_widgets.items():
            w.enabled = pe is not None and st.busy is None
            if pe is not None and not np.isclose(w.double_value, values[name], rtol=1e-6, atol=1e-6):
                w.double_value = float(values[name])
        e = st.edit
        idle = st.busy is None
        self.buttons["solve"].enabled = idle and e is not None and not e.drawing
        self.buttons["accept"].enabled = idle and e is not None and e.solved
        self.buttons["undo"].enabled = idle and (e is not None or bool(st.accepted))
        self.buttons["redo"].enabled = idle and bool(st.redo)
        self.buttons["save"].enabled = bool(S.session_edits(st))
        n = max(st.n_frames, 1)
        self.slider.set_limits(0, max(n - 1, 1))
        if self.slider.int_value != st.frame:
            self.slider.int_value = st.frame
        self.frame_label.text = (f"frame {st.frame} / {st.n_frames - 1}" if st.loaded else "frame - / -") + \
            (" (stale)" if S.is_stale(st, st.frame) else "" if st.complete or not st.loaded
             else " (simulating)" if st.simulating else " (incomplete)")
        stale = st.stale_from is not None and st.stale_from < st.n_frames
        self.stale_label.text = f"frames {st.stale_from}-{st.n_frames - 1} stale: re-simulating" if stale else ""
        self._strip_what = timeline.marks(st)
        self.draw_strip()
        self.timeline["play"].text = "Pause" if st.playing else "Play"
        for b in self.timeline.values():
            b.enabled = st.loaded
        self.slider.enabled = st.loaded
        # the modal job's progress (accept, replay), else the background simulation's
        self.progress_label.text = st.progress_text if st.busy else st.sim_text
        self.progress.value = float(st.progress if st.busy else st.sim_progress)
        running = st.busy is not None or st.simulating is not None
        self.progress.visible = running
        self.cancel.visible = running
        self.progress_label.visible = running
        rep = e.report if e is not None and e.report else None
        self.report_label.text = S.plain(S.describe_report(rep)).replace(", ", "\n") if rep else "-"
        self.edits_label.text = "\n".join(
            f"{i + 1}. frame {a.edit['frame']} {a.edit['kind']}"
            + (f" {a.edit.get('target', '')}".replace("_", " ") if a.edit["kind"] == "stroke" else "")
            + f" -> {Path(a.sequence).name}" for i, a in enumerate(st.accepted)) or "(none)"
        self.status.text = st.status
