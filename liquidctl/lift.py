"""Screen strokes and drags → 3D control particles (§4 "From User Sketch to Control Particles", Fig. 5, 14).

A stroke drawn on the screen of a 3D scene has no depth. Following the
paper, rays are cast from the eye e through the stroke's pixels; the stroke
gets one uniform depth

    d_s = argmin_d Σ_r D_X(e + d·dir_r)                    (§4, Fig. 5 left)

where D_X is the distance field (cells) of the targeted particle subset X
(``frame.distance[target]``, trilinear lookup) and dir_r the unit direction
of ray r, so d is the distance from the eye along each ray (metres). The
argmin is an exhaustive line search over a window of ±``search`` cells
around the *closest salient feature* along the view: the stroke attaches to
the nearest liquid feature, not to everything on the line of sight (Fig. 14
bottom). The lifted 3D curve is resampled at one cell and extruded forward
and backward along each point's ray into a patch of total width W cells
(Fig. 5 right), sampled at one cell.

Closest salient feature. For each ray r, its feature depth f_r is the
smallest of: its first liquid-surface hit (embreex against the marching-cubes
surface of ``frame.phi``; solids occlude), and the first local minimum of
D_X along the ray that comes within ``reach`` cells of X (a stroke is usually
drawn *beside* the liquid, just outside its silhouette, so its rays often
graze the feature without hitting it). The nearest cluster of features —
those within 2·``search`` cells of the smallest f_r — gives the window centre
t* (their median); rays whose feature lies further back (behind the nearest
object, Fig. 14) do not move the window, though they still count in the sum.

Depth fall-off (Fig. 15). A control point at depth offset o ∈ [−W/2, W/2]
from the lifted curve gets the Θ weight

    w(o) = exp(−α (o / (W/2))²)                            (α = ``depth_alpha``)

so the curve itself has weight 1, the patch rims exp(−α): a larger α leaves
an effectively narrower patch. Control points outside the domain or inside
a solid are dropped (nothing there can be pulled back to the liquid).

Units: camera and pixels as :mod:`liquidctl.camera` (metres; pixel (u, v)
from the top-left, pixel centres at integers); control points in cells.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .controls import Control, neighbour_laplacian, resample_polyline
from .camera import Camera

__all__ = ["LiftError", "rays", "RayScene", "ray_scene", "frame_rays", "first_hit", "LiftedStroke",
           "lift_curve", "extrude", "lift_stroke", "lift_stroke_detail", "lift_drag", "sample_trilinear"]

LIQUID, SOLID = "liquid", "solid"


class LiftError(ValueError):
    """A screen input that cannot be lifted; ``field`` names the input at fault (pixels, from, to…)."""

    def __init__(self, field: str, message: str):
        self.field, self.message = field, message
        super().__init__(f"{field}: {message}")


# ----------------------------------------------------------------------------- rays
def _check_pixels(camera: Camera, pixels, field: str) -> np.ndarray:
    px = np.asarray(pixels, dtype=np.float64)
    if px.ndim == 1:
        px = px[None]
    if px.ndim != 2 or px.shape[1] != 2 or px.shape[0] == 0:
        raise LiftError(field, f"must be a list of (u, v) pixel pairs, got shape {px.shape}")
    bad = ~np.isfinite(px).all(1)
    bad |= (px[:, 0] < -0.5) | (px[:, 0] > camera.width - 0.5) | (px[:, 1] < -0.5) | (px[:, 1] > camera.height - 0.5)
    if bad.any():
        i = int(np.nonzero(bad)[0][0])
        raise LiftError(f"{field}[{i}]" if len(px) > 1 else field,
                        f"pixel {px[i].tolist()} is outside the {camera.width}x{camera.height} image")
    return px


def rays(camera: Camera, pixels) -> tuple[np.ndarray, np.ndarray]:
    """Rays through pixel positions: (origins (M, 3) m, unit directions (M, 3)).

    ``pixels`` (M, 2) as :func:`liquidctl.camera.project` returns them; the
    exact inverse: ``project(camera, o + t·d) == pixel`` for every t > 0.
    """
    px = np.atleast_2d(np.asarray(pixels, dtype=np.float64))
    if px.shape[-1] != 2:
        raise ValueError(f"pixels must have shape (M, 2), got {px.shape}")
    right, up, fwd = camera.basis()
    f = camera.focal_px
    a = (px[:, 0] + 0.5 - 0.5 * camera.width) / f
    b = (0.5 * camera.height - px[:, 1] - 0.5) / f
    d = a[:, None] * right + b[:, None] * up + fwd
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(np.asarray(camera.eye, dtype=np.float64), d.shape).copy()
    return o, d


# ----------------------------------------------------------------------------- ray casting
class RayScene:
    """An embreex scene of named triangle meshes (metres), e.g. ``liquid`` and ``solid``.

    embreex takes float32 triangles only and commits the scene on its first
    ``run``, so every mesh is added here, before any ray is cast.
    """

    def __init__(self, meshes: dict):
        from embreex import mesh_construction, rtcore_scene

        self._scene = rtcore_scene.EmbreeScene()
        self.names: list[str] = []
        for name, mesh in meshes.items():
            if mesh is None:
                continue
            v, f = mesh
            v = np.ascontiguousarray(np.asarray(v, dtype=np.float32))
            f = np.ascontiguousarray(np.asarray(f, dtype=np.int32))
            if len(f) == 0:
                continue
            mesh_construction.TriangleMesh(self._scene, v, f)   # geomID = creation order
            self.names.append(name)

    def intersect(self, origins: np.ndarray, directions: np.ndarray, t_max=None):
        """First hit of each ray: (t (M,) m, inf for none; geometry index (M,), −1 for none)."""
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        if not self.names:
            return np.full(len(o), np.inf), np.full(len(o), -1)
        kw = {} if t_max is None else {"dists": np.ascontiguousarray(np.broadcast_to(t_max, (len(o),)), dtype=np.float32)}
        r = self._scene.run(o, d, output=1, **kw)
        geom = r["geomID"].astype(np.int64)
        t = np.where(geom >= 0, r["tfar"].astype(np.float64), np.inf)
        return t, geom


def ray_scene(model, frame) -> RayScene:
    """The liquid surface as the user sees it (marching cubes of ``frame.phi_full``, before the
    opening) and the obstacles of ``model``."""
    from .surface import liquid_mesh_3d, solid_mesh

    if model.grid.dim != 3:
        raise LiftError("camera", "screen input (pixels + camera) needs a 3D scene; give 2D strokes as world points")
    phi = (frame.phi if frame.phi_full is None else frame.phi_full).detach().cpu().double().numpy()
    return RayScene({LIQUID: liquid_mesh_3d(phi, model.grid.dx), SOLID: solid_mesh(model)})


def frame_rays(model, frame) -> RayScene:
    """:func:`ray_scene` of a preprocessed ``frame``, built once and kept on it (``frame.rays``): every
    stroke, drag and pick on the frame casts against the same surface, and building it (marching cubes,
    the solids' mesh, embree's BVH) costs 0.1–0.3 s on a 1M-particle frame. ``model`` posed at the frame."""
    if frame.rays is None:
        frame.rays = ray_scene(model, frame)
    return frame.rays


def first_hit(scene: RayScene, origins: np.ndarray, directions: np.ndarray, t_max=None):
    """First surface along each ray: (t (M,) metres, inf where none; name (M,) object array, None where none)."""
    t, g = scene.intersect(origins, directions, t_max)
    names = np.array([None] + scene.names, dtype=object)[g + 1]
    return t, names


# ----------------------------------------------------------------------------- fields along rays
def sample_trilinear(field: torch.Tensor | np.ndarray, y: np.ndarray) -> np.ndarray:
    """Trilinear lookup of a cell-centred field (*shape) at y (..., d) cells; clamped at the grid's ends."""
    f = field.detach().cpu().double().numpy() if isinstance(field, torch.Tensor) else np.asarray(field, np.float64)
    shape = np.array(f.shape)
    q = np.clip(y - 0.5, 0.0, shape - 1.0)
    i0 = np.minimum(np.floor(q).astype(np.int64), shape - 2).clip(0)
    t = q - i0
    out = np.zeros(y.shape[:-1])
    d = y.shape[-1]
    for corner in range(2 ** d):
        bits = [(corner >> a) & 1 for a in range(d)]
        idx = tuple(np.minimum(i0[..., a] + bits[a], shape[a] - 1) for a in range(d))
        w = np.prod([t[..., a] if bits[a] else 1 - t[..., a] for a in range(d)], axis=0)
        out += w * f[idx]
    return out


def _box_span(o: np.ndarray, d: np.ndarray, size: np.ndarray):
    """Slab intersection of rays with the box [0, size]: (t_enter, t_exit), empty where t_exit < t_enter."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0, t1 = (0.0 - o) * inv, (size - o) * inv
    lo = np.nanmax(np.minimum(t0, t1), axis=1).clip(min=0.0)
    hi = np.nanmin(np.maximum(t0, t1), axis=1)
    return lo, hi


# ----------------------------------------------------------------------------- strokes
@dataclass
class LiftedStroke:
    """A lifted screen stroke: the 3D ``curve`` (K, 3) cells resampled at one cell, its depth
    ``depth`` (m from the eye along each unit ray), the window centre ``feature`` (m) and the
    ``control`` built from its extruded patch."""

    curve: torch.Tensor
    depth: float
    feature: float
    control: Control


def _ray_features(model, frame, scene: RayScene, o, d, target: str, reach: float, step: float = 0.25):
    """Per ray: its closest salient feature depth (m), NaN where none (module docstring).

    D_X is sampled every ``step`` cells along the part of each ray inside the domain and in
    front of the first solid it hits.
    """
    h = model.grid.dx
    size = np.array(model.grid.size, dtype=np.float64)
    t_hit, name = first_hit(scene, o, d)
    feats = np.where(name == LIQUID, t_hit, np.inf)
    lo, hi = _box_span(o, d, size)
    hi = np.where(name == SOLID, np.minimum(hi, t_hit), hi)           # solids occlude what lies behind
    span = np.clip(hi - lo, 0.0, None)
    if span.max() > 0:
        n = max(2, int(np.ceil(span.max() / (step * h))) + 1)
        t = lo[:, None] + np.linspace(0.0, 1.0, n)[None] * span[:, None]   # (M, n), ≤ step apart
        D = sample_trilinear(frame.distance[target], (o[:, None] + t[..., None] * d[:, None]) / h)
        pad = np.full((len(o), 1), np.inf)
        left, right = np.c_[pad, D[:, :-1]], np.c_[D[:, 1:], pad]
        minimum = (D <= left) & (D <= right) & (D < reach) & (span[:, None] > 0)
        first = np.where(minimum.any(1), t[np.arange(len(o)), minimum.argmax(1)], np.inf)
        feats = np.minimum(feats, first)
    return np.where(np.isfinite(feats), feats, np.nan)


def lift_curve(camera: Camera, pixels, model, frame, target: str = "free_surface", *,
               scene: RayScene | None = None, reach: float = 8.0, search: float = 3.0,
               field: str = "pixels") -> tuple[np.ndarray, float, float]:
    """The stroke's pixels lifted to a 3D curve at the uniform depth d_s.

    Returns (curve (M, 3) metres, one point per pixel; d_s (m); window centre t* (m)).
    ``reach`` (cells): how close a ray must pass to the targeted subset for a
    grazing approach to count as a feature; ``search`` (cells): half-width of
    the exhaustive line search around the closest feature (step 0.05 cell).
    Raises :class:`LiftError` for pixels outside the image or a stroke none
    of whose rays meets the liquid.
    """
    if target not in frame.distance:
        raise LiftError("target", f"must be one of {', '.join(frame.distance)}, got {target!r}")
    px = _check_pixels(camera, pixels, field)
    scene = scene if scene is not None else frame_rays(model, frame)
    h = model.grid.dx
    o, d = rays(camera, px)
    feats = _ray_features(model, frame, scene, o, d, target, reach)
    ok = np.isfinite(feats)
    if not ok.any():
        raise LiftError(field, f"no ray of the stroke hits the liquid or passes within {reach:g} cells of "
                               f"its {target.replace('_', ' ')}; draw it on or next to the liquid")
    near = feats[ok].min()
    centre = float(np.median(feats[ok][feats[ok] <= near + 2 * search * h]))
    ds = centre + np.arange(-search, search + 1e-9, 0.05) * h
    ds = ds[ds > 0]
    pts = (o[None] + ds[:, None, None] * d[None]) / h                # (n_depths, M, 3) cells
    cells = np.array(model.grid.shape, dtype=np.float64)
    outside = np.linalg.norm(pts - pts.clip(0.0, cells), axis=-1)    # beyond the grid: + distance to it
    cost = (sample_trilinear(frame.distance[target], pts) + outside).sum(1)
    best = int(np.argmin(cost))
    depth = float(ds[best])
    if cost[best] / len(px) > reach and _on_removed_liquid(model, frame, scene, o, d):
        raise LiftError(field, "the stroke lies on liquid the opening of §4 removes from the main body (thinner "
                               "than about twice params.open_cells cells); lower params.open_cells, e.g. to 1")
    return o + depth * d, depth, centre


def _on_removed_liquid(model, frame, scene: RayScene, o: np.ndarray, d: np.ndarray) -> bool:
    """Whether most rays that hit the liquid hit it where the opened level set has no liquid."""
    if frame.phi_full is None:
        return False
    t, name = first_hit(scene, o, d)
    hit = name == LIQUID
    if not hit.any():
        return False
    h = model.grid.dx
    pts = (o[hit] + t[hit, None] * d[hit]) / h
    return bool(np.mean(sample_trilinear(frame.phi, pts) > 0.5 * h) > 0.5)


def extrude(curve_cells: torch.Tensor, eye_cells, width: float, depth_alpha: float, model=None,
            target: str = "free_surface", radius: float = 1.5) -> Control:
    """The patch of a lifted curve (K, 3) cells: rows at depth offsets o ∈ [−W/2, W/2] along each point's
    view ray, one cell apart, Θ weights exp(−α (o/(W/2))²) (module docstring).

    With ``model``, points outside the domain or inside a solid are dropped.
    """
    if not width > 0 or not depth_alpha > 0:
        raise ValueError(f"width and depth_alpha must be positive, got {width}, {depth_alpha}")
    c = curve_cells.to(torch.float64)
    eye = torch.as_tensor(np.asarray(eye_cells, dtype=np.float64))
    view = c - eye
    view = view / view.norm(dim=1, keepdim=True)
    rows = int(round(width))
    offsets = torch.linspace(-width / 2, width / 2, rows + 1, dtype=torch.float64) if rows >= 1 \
        else torch.zeros(1, dtype=torch.float64)
    pts = (c[None] + offsets[:, None, None] * view[None]).reshape(-1, 3)
    w = torch.exp(-depth_alpha * (offsets / (width / 2)) ** 2)[:, None].expand(-1, c.shape[0]).reshape(-1)
    if model is not None:
        keep = model.solids.sdf((pts * model.grid.dx).to(torch.float64)) > 0
        pts, w = pts[keep], w[keep]
    if pts.shape[0] == 0:
        raise LiftError("pixels", "the stroke's patch lies entirely outside the domain or inside solids")
    return Control("stroke", pts, target=target, laplacian=neighbour_laplacian(pts, radius), weights=w)


def lift_stroke_detail(camera: Camera, pixels, model, frame, target: str = "free_surface",
                       width: float = 4.0, depth_alpha: float = 1.0, *, scene: RayScene | None = None,
                       reach: float = 8.0, search: float = 3.0) -> LiftedStroke:
    """:func:`lift_stroke` with the lifted curve and depths it chose."""
    h = model.grid.dx
    curve_m, depth, centre = lift_curve(camera, pixels, model, frame, target, scene=scene, reach=reach, search=search)
    curve = torch.as_tensor(curve_m / h)
    if curve.shape[0] >= 2 and float((curve[1:] - curve[:-1]).norm(dim=1).sum()) > 0:
        curve = resample_polyline(curve, 1.0)
    eye = np.asarray(camera.eye, dtype=np.float64) / h
    ctl = extrude(curve, eye, width, depth_alpha, model, target)
    return LiftedStroke(curve, depth, centre, ctl)


def lift_stroke(camera: Camera, pixels, model, frame, target: str = "free_surface",
                width: float = 4.0, depth_alpha: float = 1.0, **kw) -> Control:
    """A screen stroke (pixels (M, 2)) on a 3D frame → a ``stroke`` :class:`Control` (points in cells).

    ``frame``: :func:`liquidctl.preprocess.preprocess` of the keyframe; ``width`` W (cells) and
    ``depth_alpha`` α as :class:`liquidctl.keyframe.EditParams`. Keywords: ``scene`` (a prebuilt
    :func:`ray_scene`), ``reach``, ``search`` (cells; see :func:`lift_curve`).
    """
    return lift_stroke_detail(camera, pixels, model, frame, target, width, depth_alpha, **kw).control


# ----------------------------------------------------------------------------- drags
def lift_drag(camera: Camera, from_px, to_px, model, frame, *, scene: RayScene | None = None):
    """A screen drag → (source (3,) cells, target (3,) cells) for :func:`liquidctl.controls.drag` (eq. 3).

    ``from`` is lifted to the first liquid-surface hit of its ray; ``to`` is
    placed at the same distance from the eye along its own ray.
    """
    a = _check_pixels(camera, from_px, "from")
    b = _check_pixels(camera, to_px, "to")
    if len(a) != 1 or len(b) != 1:
        raise LiftError("from" if len(a) != 1 else "to", "must be a single (u, v) pixel")
    scene = scene if scene is not None else frame_rays(model, frame)
    h = model.grid.dx
    o, d = rays(camera, np.concatenate([a, b]))
    t, name = first_hit(scene, o[:1], d[:1])
    if name[0] != LIQUID:
        what = "a solid first" if name[0] == SOLID else "nothing"
        raise LiftError("from", f"the ray through pixel {a[0].tolist()} hits {what}, not the liquid")
    src = o[0] + t[0] * d[0]
    dst = o[1] + t[0] * d[1]
    x = torch.as_tensor(dst[None], dtype=torch.float64)
    size = np.array(model.grid.size)
    if (dst < 0).any() or (dst > size).any() or float(model.solids.sdf(x)[0]) < 0:
        raise LiftError("to", f"pixel {b[0].tolist()} at the drag's depth is {dst.round(4).tolist()} m, "
                              "outside the domain or inside a solid")
    return torch.as_tensor(src / h, dtype=torch.float64), torch.as_tensor(dst / h, dtype=torch.float64)
