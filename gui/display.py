"""What the window shows: the EditorState pushed into the widgets and the 3D scene's layers.

:meth:`Display.apply_state` is the one way state reaches the screen. The
scene is kept as named layers (box, solid, liquid, ghost, preview, stroke),
each rebuilt only when the key of what it shows changes; the liquid's surface
comes in a full and a coarse version, and :meth:`Display._set_detail` shows
the coarse one while the view moves, it plays or a job runs. The Open3D
geometry itself is made by :mod:`gui.scene_view`. Mixed into
:class:`gui.app.Editor`.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from . import actions as act
from . import scene_view as sv
from . import state as S

LOD = os.environ.get("LIQUIDCTL_GUI_LOD", "1") != "0"     # 0: always the full surface (for comparisons)


class Display:
    """State → window for :class:`gui.app.Editor` (uses its state, widgets, scene, frames and trace)."""

    def apply_state(self) -> None:
        """Push the whole EditorState into the widgets and the 3D scene."""
        st = self.state
        if self.closing:
            return
        self.widgets.update(st)
        offered = [t for t, b in self.widgets.tool_buttons.items() if b.visible]
        if offered != getattr(self, "_offered", None):
            self._offered = offered
            self.trace("tools", offered=offered, dim=st.dim)
        name = Path(st.sequence).name if st.sequence else "no sequence"
        self.window.title = f"liquidctl editor - {name}"
        self._apply_scene()
        self.window.set_needs_layout()
        if not self.draws_held():
            self.window.post_redraw()
        # A redraw can be dropped: Filament skips frames while it thinks the (CPU-emulated) GPU is
        # behind, and nothing asks again. So the tick keeps redrawing for a moment after every change.
        self.touch()

    def _set_layer(self, layer: str, key, make) -> bool:
        if self.shown.get(layer, "unset") == key:
            return False
        sc = self.scene.scene
        for name in self._layer_names.get(layer, []):
            self._deferred.pop(name, None)
            if sc.has_geometry(name):
                sc.remove_geometry(name)
        names = []
        if key is not None:
            items = make()
            lod = any(mat == "water_lod" for _, mat in items)
            for i, (geom, mat) in enumerate(items):
                name = f"{layer}:{i}"
                names.append(name)
                if lod and mat in ("water", "water_lod"):       # one of the two is shown (see _set_detail)
                    self._lod_names[name] = mat == "water_lod"
                    if mat == "water" and self._coarse:
                        # not handed to Filament until it is shown: while it plays, each frame's full
                        # surface took tens of milliseconds of the UI thread only to stay hidden
                        self._deferred[name] = (geom, mat)
                        continue
                    sc.add_geometry(name, geom, self._mats[mat])
                    sc.show_geometry(name, (mat == "water_lod") == self._coarse)
                else:
                    sc.add_geometry(name, geom, self._mats[mat])
        for name in self._layer_names.get(layer, []):
            if name not in names:
                self._lod_names.pop(name, None)
        self._layer_names[layer] = names
        self.shown[layer] = key
        return True

    def _set_detail(self, now: float) -> None:
        """Show the coarse surfaces while the view moves, it plays or a job runs, the full ones when still
        (the window's frames cost as many triangles as it draws; a still frame is the full surface)."""
        st = self.state
        working = st.busy is not None or (st.edit is not None and st.edit.solving) \
            or self.solver.running is not None or st.simulating is not None
        coarse = LOD and (working or st.playing or now < self._moving_until)
        if coarse == self._coarse:
            return
        self._coarse = coarse
        if not self._lod_names:
            return
        self.touch()
        sc = self.scene.scene
        if not coarse:
            for name, (geom, mat) in self._deferred.items():
                sc.add_geometry(name, geom, self._mats[mat])
            self._deferred.clear()
        for name, is_lod in self._lod_names.items():
            if sc.has_geometry(name):
                sc.show_geometry(name, is_lod == coarse)
        self.scene.force_redraw()
        self.trace("detail", full=not coarse, working=working, playing=st.playing)

    @staticmethod
    def _solid_geometry(model, dim: int, size) -> list:
        from liquidctl.surface import solid_mesh

        sm = solid_mesh(model)
        return [] if sm is None else [(sv.solid(sm, dim, size), "solid")]

    def _apply_scene(self) -> None:
        st = self.state
        if not st.loaded:
            return
        dim, size = st.dim, st.size
        changed = False
        if self._static_for != st.root:
            self._static_for = st.root
            self._mats = sv.materials(dim, point_size=4.0 if dim == 2 else 2.5, line_width=4.0)
            # 3D: no tone mapping + FXAA (~40 ms a frame on lavapipe; the baked shading is made for it);
            # 2D keeps them: its colours are tuned through the tone curve and its frames are cheap
            self.scene.scene.view.set_post_processing(dim == 2)
            # 3D: nor the shadow and ambient-occlusion passes, which run even without post-processing: the
            # unlit surfaces draw the same bit for bit without them, and lavapipe's empty frame is cheaper
            # (bench/gui_bench.py: empty_ms against empty_shadow_ao_ms) (2D keeps Open3D's defaults, both on)
            self.scene.scene.view.set_shadowing(dim == 2)
            self.scene.scene.view.set_ambient_occlusion(dim == 2)
            for layer in list(self.shown):
                self._set_layer(layer, None, list)
            self._set_layer("box", ("box", st.root), lambda: [(sv.box(dim, size), "box")])
            self.reset_view()
            changed = True
        f = st.frame
        proj = act.project(st.root)
        moving = proj.model.solids.moving                  # drawn at each frame's pose, static ones once
        changed |= self._set_layer("solid", ("solid", st.root, f if moving else None),
                                   lambda: self._solid_geometry(proj.model_at(f), dim, size))
        e = st.edit if st.edit is not None and st.edit.frame == f else None
        base = (st.sequence, f)
        toggles = (st.show_surface, st.show_particles)
        if e is not None and e.solved and e.result is not None:
            liquid_key, liquid = ("edit", e.id, e.solved_revision) + toggles, e.result
            ghost_src = base
        else:
            liquid_key, liquid = base + toggles, self.view(*base)
            ghost_src = (st.parent_sequence, f) if st.parent_sequence else None
        if liquid is not None:
            changed |= self._set_layer("liquid", liquid_key, lambda: self.geometry(liquid, toggles))
        ghost = self.view(*ghost_src) if st.ghost and ghost_src else None
        changed |= self._set_layer("ghost", None if ghost is None else ghost_src + toggles,
                                   lambda: self.geometry(ghost, toggles, ghost=True))
        pv = st.preview if e is not None else None
        changed |= self._set_layer("preview", None if pv is None else ("preview", e.id, id(pv)),
                                   lambda: [(sv.point_cloud(pv, dim, size, "preview", sv.PREVIEW_RGB), "preview")])
        se = st.edit if st.edit is not None and st.edit.frame == f else None
        if se is not None:
            pts = [p for p in se.points if p is not None]
            # an arrow (drag, velocity) keeps two points while drawn: its key is where it ends
            key = ("stroke", se.id, len(pts), len(se.region_points), se.drawing, se.solved_revision, id(se.lifted),
                   se.revision if se.kind == "patch" else None,
                   tuple(pts[-1]) if se.kind in S.ARROW_TOOLS and pts else None)
            changed |= self._set_layer("stroke", key, lambda: self._stroke_geometry(se, pts))
        else:
            changed |= self._set_layer("stroke", None, list)
        if changed:
            self.scene.force_redraw()

    def geometry(self, view, toggles=None, ghost: bool = False) -> list:
        """The scene objects of a FrameView for the view toggles (surface, particles), built once.

        Workers call this right after making the FrameView, so the GUI thread only adds the objects
        (building and shading a 3D surface costs tens of milliseconds)."""
        st = self.state
        if toggles is None:
            toggles = (st.show_surface, st.show_particles)
        key = (*toggles, ghost)
        g = view.geometry.get(key)
        if g is None:
            g = view.geometry[key] = sv.frame_geometry(view, st.dim, st.size, *toggles, ghost=ghost)
        return g

    def _stroke_geometry(self, e: S.PendingEdit, pts: list) -> list:
        st = self.state
        out = []
        if e.kind == "patch":
            out.append((sv.wireframe(e.patch.world(), e.patch.faces, sv.STROKE_RGB["patch"]), "stroke"))
        elif e.kind == "velocity":
            out += self._velocity_geometry(e, pts)
            return out
        elif len(pts) >= 2:
            color = sv.STROKE_RGB["drag" if e.kind == "drag" else e.target]
            if e.kind == "drag":
                view_dir = self.camera().basis()[2]
                out.append((sv.arrow(pts[0], pts[-1], st.dim, st.size, color, view_dir), "stroke"))
            else:
                out.append((sv.polyline(pts, st.dim, st.size, color), "stroke"))
        if e.lifted is not None and st.dim == 3 and len(e.lifted) and e.solved_revision == e.revision:
            out.append((sv.point_cloud(e.lifted, st.dim, st.size, "stroke", sv.LIFTED_RGB), "lifted"))
        return out

    def _velocity_geometry(self, e: S.PendingEdit, pts: list) -> list:
        """A velocity arrow: while drawn, from the press to the mouse; once checked, from the region's
        point (3D: lifted to the liquid) to where it points, with a circle of ``radius`` cells about it.
        A brushed region (Shift+drag) is drawn as its polyline (once checked, through the lifted points)
        inside the band of ``radius`` about it, closed by the circle at both ends."""
        st = self.state
        color, view_dir = sv.STROKE_RGB["velocity"], self.camera().basis()[2]
        solved = e.solved_revision == e.revision and e.report and "arrow" in e.report
        arrow = e.report["arrow"] if solved else (pts[0], pts[-1]) if len(pts) >= 2 else None
        out = []
        if arrow is not None:
            a, b = arrow[0][:st.dim], arrow[1][:st.dim]
            out.append((sv.arrow(a, b, st.dim, st.size, color, view_dir), "stroke"))
        if e.region_points:                  # brushed: its points, lifted to the liquid once checked
            region = e.lifted if solved and e.lifted is not None else e.region_points
        else:                                # the press point
            region = [] if arrow is None else [arrow[0]]
        region = [np.asarray(p, np.float64)[:st.dim] for p in region]
        r = float(e.params.get("radius", 3.0)) * act.project(st.root).model.grid.dx
        if len(region) >= 2:
            out.append((sv.polyline(region, st.dim, st.size, color), "stroke"))
            out.append((sv.band(region, r, st.dim, st.size, color, view_dir), "stroke"))
        for c in region[:1] if len(region) <= 1 else [region[0], region[-1]]:
            out.append((sv.circle(c, r, st.dim, st.size, color, view_dir), "stroke"))
        return out
