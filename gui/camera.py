"""The view's camera: reading it as a :class:`liquidctl.camera.Camera`, framing the domain, the 2D pan/zoom.

3D views use Open3D's own orbit / pan / zoom; a 2D view keeps its camera as
``_cam2d = [centre x, centre y, distance]`` and :meth:`CameraControl._camera_2d`
moves it (left drag pans, the wheel zooms). Every change is traced as a
``view`` record (the test driver maps pixels to world points with it). Mixed into
:class:`gui.app.Editor`.
"""
from __future__ import annotations

import numpy as np
import open3d.visualization.gui as gui
from open3d.visualization import rendering

from liquidctl.camera import default_camera

from . import actions as act


class CameraControl:
    """The camera of :class:`gui.app.Editor`'s scene widget (uses its state, scene and trace)."""

    def camera(self):
        """The view's camera as a liquidctl.camera.Camera (pixels of the scene widget)."""
        c = self.scene.scene.camera
        f = self.scene.frame
        centre = np.asarray(self.state.size or (1.0, 1.0), dtype=np.float64) / 2
        if len(centre) == 2:
            centre = np.append(centre, 0.0)
        return act.camera_from_view(c.get_model_matrix(), c.get_projection_matrix(), f.width, f.height, centre)

    def _near_far(self, dist: float) -> tuple[float, float]:
        ext = float(np.linalg.norm(self.state.size)) if self.state.size else 1.0
        return max(1e-4, 0.02 * min(dist, ext)), (dist + 4 * ext) * 2

    def _fit_projection(self) -> None:
        c = self.scene.scene.camera
        f = self.scene.frame
        if f.width < 2 or f.height < 2:
            return
        c.set_projection(c.get_field_of_view(), f.width / f.height, c.get_near(), c.get_far(),
                         rendering.Camera.FovType.Vertical)
        self._trace_view()

    def reset_view(self) -> None:
        """Frame the whole domain (liquidctl.camera.default_camera for the view's size)."""
        f = self.scene.frame
        if f.width < 2 or f.height < 2:
            return
        st = self.state
        dim = st.dim or 2
        size = st.size or (1.0, 1.0)
        cam = default_camera(dim, size, f.width, f.height)
        eye, target, up = (np.asarray(v, np.float32) for v in (cam.eye, cam.target, cam.up))
        dist = float(np.linalg.norm(eye - target))
        near, far = self._near_far(dist)
        if dim == 3:
            import open3d as o3d

            bounds = o3d.geometry.AxisAlignedBoundingBox(np.zeros(3), np.asarray(size, np.float64))
            self.scene.setup_camera(cam.fov_deg, bounds, target)
        self.scene.scene.camera.set_projection(cam.fov_deg, f.width / f.height, near, far,
                                               rendering.Camera.FovType.Vertical)
        self.scene.look_at(target, eye, up)
        self.scene.scene.camera.look_at(target, eye, up)
        if dim == 2:
            self._cam2d = [float(target[0]), float(target[1]), dist]
        self.scene.force_redraw()
        self._trace_view()

    def _set_cam2d(self) -> None:
        cx, cy, dist = self._cam2d
        f = self.scene.frame
        near, far = self._near_far(dist)
        c = self.scene.scene.camera
        c.set_projection(c.get_field_of_view(), f.width / f.height, near, far, rendering.Camera.FovType.Vertical)
        c.look_at(np.array([cx, cy, 0], np.float32), np.array([cx, cy, dist], np.float32),
                  np.array([0, 1, 0], np.float32))
        self.scene.force_redraw()

    def _trace_view(self) -> None:
        f = self.scene.frame
        self.trace("view", frame=[f.x, f.y, f.width, f.height], camera=self.camera().to_json())

    def _camera_2d(self, ev, px):
        T = gui.MouseEvent.Type
        R = gui.SceneWidget.EventCallbackResult
        if ev.type == T.WHEEL:
            self._cam2d[2] *= 1.1 ** float(ev.wheel_dy)
            self._set_cam2d()
        elif ev.type == T.BUTTON_DOWN:
            self._pan_from = px
        elif ev.type == T.DRAG and self._pan_from is not None:
            fpx = self.camera().focal_px
            scale = self._cam2d[2] / fpx
            self._cam2d[0] -= (px[0] - self._pan_from[0]) * scale
            self._cam2d[1] += (px[1] - self._pan_from[1]) * scale
            self._pan_from = px
            self._set_cam2d()
        elif ev.type == T.BUTTON_UP:
            self._pan_from = None
            self._trace_view()
        return R.CONSUMED
