"""Keyboard and mouse: the key bindings (listed in :mod:`gui.app`) and the scene widget's mouse events.

With a drawing tool a left drag draws a stroke (free surface, boundary,
medial), a drag arrow or a velocity arrow in world coordinates under the camera it began with
(Shift+drag with the velocity tool brushes the region of the arrow drawn next);
with the patch tool it moves, turns or scales the mesh patch; the camera tool
and the wheel go to the camera (:mod:`gui.camera`). Ctrl and Shift count
when the mouse event has them or their own key events left them down
(``_ctrl``, ``_shift``). Mixed into :class:`gui.app.Editor`.
"""
from __future__ import annotations

import time

import open3d.visualization.gui as gui

from . import actions as act
from . import state as S

KEY_TOOLS = {gui.KeyName.C: "camera", gui.KeyName.S: "free_surface", gui.KeyName.B: "boundary",
             gui.KeyName.M: "medial", gui.KeyName.D: "drag", gui.KeyName.V: "velocity", gui.KeyName.P: "patch"}
KEY_NAMES = {int(v): n for n, v in gui.KeyName.__members__.items()}
CTRL_KEYS = (gui.KeyName.LEFT_CONTROL, gui.KeyName.RIGHT_CONTROL)
SHIFT_KEYS = (gui.KeyName.LEFT_SHIFT, gui.KeyName.RIGHT_SHIFT)
MOVING_S = 0.3                 # the view counts as moving this long after a drag or wheel event
SAMPLES_AFTER_S = 0.1          # the view's sample count is put back this long after a drag or wheel event


class Input:
    """Key and mouse handlers of :class:`gui.app.Editor` (uses its state, camera, commands and trace)."""

    def _on_key(self, ev) -> bool:
        K = gui.KeyName
        down = ev.type == gui.KeyEvent.Type.DOWN
        self.touch(keep_drawing=down)
        if down:
            self.hold_draws(0)
        if ev.key == K.ESCAPE:
            self._escape_t = time.perf_counter()
        if ev.key in CTRL_KEYS:
            self._ctrl = down
            return False
        if ev.key in SHIFT_KEYS:
            self._shift = down
            return False
        if not down:
            return False
        key, ctrl, shift = ev.key, self._ctrl, self._shift
        self.trace("key", key=KEY_NAMES.get(int(key), int(key)), ctrl=ctrl, shift=shift, dialog=self._dialog)
        if self._dialog:                              # keys belong to the dialog, except quit / close / submit
            if ctrl and key == K.Q:
                self.quit()
            # a dialog closed inside its own key event is still handed that event (a crash): on the next tick
            elif key == K.ESCAPE:
                self._dialog_close_due = True
            elif key == K.ENTER and self._dialog_text is not None:       # the field is not focused
                self._dialog_submit_due = time.perf_counter()
            else:
                return False
            return True
        if ctrl:
            if key == K.Z:
                self.redo() if shift else self.undo()
            elif key == K.Y:
                self.redo()
            elif key == K.S:
                self.save()
            elif key == K.O:
                self.open_dialog()
            elif key == K.Q:
                self.quit()
            else:
                return False
            return True
        if ev.is_repeat and key not in (K.LEFT, K.RIGHT):
            return True
        if key in KEY_TOOLS:
            self.set_tool(KEY_TOOLS[key])
        elif key == K.ENTER:
            self.request_solve()
        elif key == K.A:
            self.accept()
        elif key == K.SPACE:
            self.toggle_play()
        elif key == K.LEFT:
            self.step(-1)
        elif key == K.RIGHT:
            self.step(1)
        elif key == K.HOME:
            self.goto(0)
        elif key == K.END:
            self.goto(10 ** 9)
        elif key == K.G:
            self.toggle("ghost")
        elif key == K.F:
            self.reset_view()
        elif key == K.ESCAPE:
            self.cancel_job()
        else:
            return False
        return True

    def _on_mouse(self, ev):
        T = gui.MouseEvent.Type
        R = gui.SceneWidget.EventCallbackResult
        st = self.state
        f = self.scene.frame
        px = (float(ev.x - f.x), float(ev.y - f.y))
        self.touch(keep_drawing=ev.type != T.MOVE)
        if ev.type in (T.BUTTON_DOWN, T.DRAG, T.WHEEL):
            self.hold_draws(0)                         # the user acts again: draw what they do
        if ev.type in (T.DRAG, T.WHEEL):
            self._moving_until = time.perf_counter() + MOVING_S
        if ev.type in (T.BUTTON_DOWN, T.BUTTON_UP):
            # the driver holds the pointer still until the press is handled (GLFW reads the pointer's
            # position then)
            self.trace("mouse", kind="down" if ev.type == T.BUTTON_DOWN else "up", pixel=px)
        if st.dim == 2 and self._cam2d is not None and (st.tool == "camera" or ev.type == T.WHEEL):
            return self._camera_2d(ev, px)
        if st.tool == "camera" or ev.type == T.WHEEL:
            if ev.type in (T.DRAG, T.WHEEL, T.BUTTON_UP):
                # the widget navigates at 1 sample (gui.loop.SAMPLES): back to SAMPLES once the button is
                # up, or a little after the last wheel or drag event (the widget's own return is 0.2 s)
                self._samples_due = time.perf_counter() + (0.0 if ev.type == T.BUTTON_UP else SAMPLES_AFTER_S)
            return R.IGNORED
        if st.tool == "patch":
            return self._patch_mouse(ev, px)
        if ev.type == T.BUTTON_DOWN:
            if not ev.is_button_down(gui.MouseButton.LEFT):
                return R.CONSUMED
            if not st.loaded:
                self._after(S.refuse(st, f"{S.TOOL_LABELS[st.tool]}: no frame loaded"))
                return R.CONSUMED
            cam = self.camera()
            world = act.pixels_to_world(cam, [px], st.dim, st.size)[0]
            brush = st.tool == "velocity" and (ev.is_modifier_down(gui.KeyModifier.SHIFT) or self._shift)
            self._drawing = (S.begin_region if brush else S.begin_edit)(st, px, world, cam.to_json())
            self._after(self._drawing)
            if self._drawing:
                self._cam_at_draw = cam
                self.trace("stroke_begin", pixel=px, tool=st.tool, camera=cam.to_json(), region=brush)
        elif ev.type == T.DRAG and getattr(self, "_drawing", False):
            world = act.pixels_to_world(self._cam_at_draw, [px], st.dim, st.size)[0]
            if S.extend_edit(st, px, world):
                self._apply_scene()
                self.window.post_redraw()
        elif ev.type == T.BUTTON_UP and getattr(self, "_drawing", False):
            self._drawing = False
            world = act.pixels_to_world(self._cam_at_draw, [px], st.dim, st.size)[0]
            ok = S.finish_edit(st, px, world)
            self._release_t = time.perf_counter()
            e = st.edit
            self.trace("stroke_done", ok=ok, pixel=px, kind=e.kind if e else None,
                       pixels=e.pixels if ok else None, points=e.points if ok else None,
                       camera=e.camera if ok else None,
                       region_pixels=e.region_pixels if ok and e.kind == "velocity" else None)
            if ok and st.auto_solve and e.has_arrow:
                self._log_status(ok)
                self.request_solve()        # refreshes the window itself, after the first step (gui.loop.HOLD_FIRST_STEP_S)
            else:
                self._after(ok)
        return R.CONSUMED

    def _patch_mouse(self, ev, px):
        """Patch tool: drag moves the patch in the plane facing the camera through its centre,
        Shift+drag turns it (horizontal: about the view's up, vertical: about its right; 0.5°/pixel),
        Ctrl+drag scales it (1 % per pixel, up and right grow)."""
        T = gui.MouseEvent.Type
        st = self.state
        if ev.type == T.BUTTON_DOWN:
            self._patch_drag = None
            if not ev.is_button_down(gui.MouseButton.LEFT):
                return gui.SceneWidget.EventCallbackResult.CONSUMED
            e = S.patch_edit(st)
            if e is None:
                self._after(S.refuse(st, "No mesh patch on this frame: press P to load one"))
            elif st.busy:
                self._after(S.refuse(st, f"Busy ({st.busy}): wait or cancel"))
            else:
                shift = ev.is_modifier_down(gui.KeyModifier.SHIFT) or self._shift
                ctrl = ev.is_modifier_down(gui.KeyModifier.CTRL) or self._ctrl
                pl = e.patch
                self._patch_drag = {"mode": "rotate" if shift else "scale" if ctrl else "move", "px": px,
                                    "cam": self.camera(), "position": pl.position.copy(),
                                    "rotation": pl.rotation.copy(), "scale": pl.scale}
        elif ev.type == T.DRAG and self._patch_drag:
            d = self._patch_drag
            d["moved"] = True
            du, dv = px[0] - d["px"][0], px[1] - d["px"][1]
            cam = d["cam"]
            if d["mode"] == "move":
                fwd = cam.basis()[2]
                a, b = act.pixels_to_plane(cam, [d["px"], px], d["position"], fwd)
                S.place_patch(st, position=d["position"] + (b - a))
            elif d["mode"] == "rotate":
                right, up, _ = cam.basis()
                R = S.axis_rotation(up, 0.5 * du) @ S.axis_rotation(right, 0.5 * dv) @ d["rotation"]
                S.place_patch(st, rotation=R)
            else:
                S.place_patch(st, scale=d["scale"] * 1.01 ** (du - dv))
            self._apply_scene()
            self.window.post_redraw()
        elif ev.type == T.BUTTON_UP and self._patch_drag:
            d, self._patch_drag = self._patch_drag, None
            if d.get("moved"):
                self._release_t = time.perf_counter()
                self._patch_changed(d["mode"])
            self.apply_state()
        return gui.SceneWidget.EventCallbackResult.CONSUMED
