"""Solid obstacles as CSG trees with the smooth R-function signed distance (§6).

A shape is a tree of primitives (``box``, ``sphere``, ``cylinder``,
``halfspace``) combined by ``union``, ``intersection`` and ``difference``.
Each node maps points (N, d) in metres to a signed distance (N,) in metres,
negative inside. Unions and intersections use Pasko et al.'s R-functions as in
the paper's §6 with smoothing ``alpha`` (0.6 by default; 1 gives min/max, the
exact distance outside a union of convex primitives).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from . import native


def r_union(a: torch.Tensor, b: torch.Tensor, alpha: float) -> torch.Tensor:
    """φ_{A∪B} of §6: (a + b − √(a² + b² − 2αab)) / (1 + α), with a² + b² − 2αab written as
    (a + b)² − 2(1 + α)ab (seven tensor ops instead of eleven: a CSG query is a few hundred points)."""
    s = a + b
    disc = torch.addcmul(s * s, a, b, value=-2.0 * (1.0 + alpha)).clamp_min(0)
    return (s - disc.sqrt()) * (1.0 / (1.0 + alpha))


def r_intersection(a: torch.Tensor, b: torch.Tensor, alpha: float) -> torch.Tensor:
    """φ_{A∩B} of §6: (a + b + √(a² + b² − 2αab)) / (1 + α)."""
    s = a + b
    disc = torch.addcmul(s * s, a, b, value=-2.0 * (1.0 + alpha)).clamp_min(0)
    return (s + disc.sqrt()) * (1.0 / (1.0 + alpha))


def _box_distance(q: torch.Tensor) -> torch.Tensor:
    """Exact box distance (...,) from q = |x − centre| − half extent (..., d)."""
    return q.clamp_min(0).norm(dim=-1) + q.amax(dim=-1).clamp_max(0)


PRIMITIVES = ("box", "sphere", "cylinder", "halfspace")
OPERATORS = ("union", "intersection", "difference")

# the op codes of sim/native.cpp's CSG program
BOX, SPHERE, CYLINDER, HALFSPACE, WALLS, UNION, INTERSECTION, DIFFERENCE, POSE, UNPOSE, FIELD = range(11)


class Program:
    """A CSG tree in postfix for the compiled :func:`sim.native.csg`: rows (code, first parameter,
    count) and the parameters (metres). Built once per tree; :meth:`tensors` per dtype and device."""

    def __init__(self):
        self.ops: list[tuple[int, int, int]] = []
        self.params: list[float] = []
        self._tensors: dict = {}

    def op(self, code: int, params=(), count: int = 0) -> "Program":
        self.ops.append((code, len(self.params), count))
        self.params.extend(float(v) for v in params)
        return self

    def combine(self, code: int, count: int, alpha: float) -> "Program":
        """Fold the last ``count`` values with the R-function of §6 (the constants as r_union uses them)."""
        return self.op(code, (-2.0 * (1.0 + alpha), 1.0 / (1.0 + alpha)), count)

    def shape(self, s: "Shape", alpha: float) -> "Program":
        """Append the program of ``s``: one value more on the stack."""
        p = s.params
        if s.kind == "box":
            return self.op(BOX, [(a + b) / 2 for a, b in zip(p["min"], p["max"])]
                           + [(b - a) / 2 for a, b in zip(p["min"], p["max"])])
        if s.kind == "sphere":
            return self.op(SPHERE, list(p["center"]) + [p["radius"]])
        if s.kind == "cylinder":
            h = p.get("height")
            return self.op(CYLINDER, list(p["center"]) + [p["radius"], 0.0 if h is None else h / 2,
                                                          0.0 if h is None else 1.0], p["axis"])
        if s.kind == "halfspace":
            norm = math.sqrt(sum(v * v for v in p["normal"]))
            return self.op(HALFSPACE, [v / norm for v in p["normal"]] + list(p["point"]))
        if s.kind not in OPERATORS:
            raise ValueError(f"unknown shape kind {s.kind!r}")
        # each child combined as it comes (the eager fold's order), so the stack holds the tree's height
        code = {"union": UNION, "intersection": INTERSECTION, "difference": DIFFERENCE}[s.kind]
        self.shape(s.children[0], alpha)
        for ch in s.children[1:]:
            self.shape(ch, alpha).combine(code, 2, alpha)
        return self

    def tensors(self, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
        key = (dtype, torch.device(device))
        if key not in self._tensors:
            self._tensors[key] = (torch.tensor(self.ops, dtype=torch.int64, device=device).view(-1, 3),
                                  torch.tensor(self.params, dtype=dtype, device=device))
        return self._tensors[key]

    def __call__(self, x: torch.Tensor, fields: torch.Tensor | None = None) -> torch.Tensor:
        """The program's values (V, N) at points x (N, d) m (CPU, no autograd: :func:`sim.native.usable`)."""
        return native.csg(x, *self.tensors(x.dtype, x.device), fields)


@dataclass
class Shape:
    """A CSG node: ``kind`` is a primitive or an operator, ``params`` its data.

    :meth:`sdf` evaluates the tree as a compiled :class:`Program` where :func:`sim.native.usable`
    allows (CPU, no autograd), else as eager torch closures compiled once per dtype, device and
    alpha (constants as tensors, sibling boxes in one batched evaluation): the solids are queried
    thousands of times per edit on a few hundred points, where each torch op's fixed cost, not the
    arithmetic, is the time. The tree and its params are not to be changed after the first query.
    """

    kind: str
    params: dict = field(default_factory=dict)
    children: list["Shape"] = field(default_factory=list)
    _compiled: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def sdf(self, x: torch.Tensor, alpha: float = 0.6) -> torch.Tensor:
        """Signed distance (N,) metres at points x (N, d) metres."""
        if native.usable(x):
            return self.program(alpha)(x)[0]
        return self.sdf_fn(x.dtype, x.device, alpha)(x)

    def program(self, alpha: float = 0.6) -> Program:
        """This tree's compiled :class:`Program` (the same arithmetic as :meth:`sdf`'s eager path)."""
        key = ("program", alpha)
        if key not in self._compiled:
            self._compiled[key] = Program().shape(self, alpha)
        return self._compiled[key]

    def __getstate__(self):
        # the compiled closures stay behind (plain pickle cannot take them); the copy compiles its own
        return {k: v for k, v in self.__dict__.items() if k != "_compiled"} | {"_compiled": {}}

    def _compile(self, dtype, device, alpha: float):
        """A function x (N, d) → (N,) for this node."""
        def t(v):
            return torch.as_tensor(v, dtype=dtype, device=device)

        p = self.params
        if self.kind == "box":
            lo, hi = t(p["min"]), t(p["max"])
            c, h = (lo + hi) / 2, (hi - lo) / 2
            return lambda x: _box_distance((x - c).abs() - h)
        if self.kind == "sphere":
            c, r = t(p["center"]), p["radius"]
            return lambda x: (x - c).norm(dim=-1) - r
        if self.kind == "cylinder":
            c, a, r, height = t(p["center"]), p["axis"], p["radius"], p.get("height")
            others = torch.tensor([i for i in range(len(p["center"])) if i != a], device=device)

            def cylinder(x):
                rel = x - c
                radial = rel.index_select(1, others).norm(dim=-1) - r
                if height is None:
                    return radial
                return _box_distance(torch.stack([radial, rel[:, a].abs() - height / 2], dim=-1))
            return cylinder
        if self.kind == "halfspace":
            n = t(p["normal"])
            n = n / n.norm()
            pt = t(p["point"])
            return lambda x: (x - pt) @ n
        if self.kind not in OPERATORS:
            raise ValueError(f"unknown shape kind {self.kind!r}")
        # children in order, runs of boxes evaluated together ((B, N, d) → (B, N))
        parts = []
        for ch in self.children:
            if ch.kind == "box" and parts and isinstance(parts[-1], list):
                parts[-1].append(ch)
            else:
                parts.append([ch] if ch.kind == "box" else ch.sdf_fn(dtype, device, alpha))
        evals = []
        for part in parts:
            if not isinstance(part, list):
                evals.append(part)
                continue
            lo = t([b.params["min"] for b in part])
            hi = t([b.params["max"] for b in part])
            c, h = ((lo + hi) / 2)[:, None], ((hi - lo) / 2)[:, None]
            evals.append((lambda c, h: lambda x: _box_distance((x[None] - c).abs() - h))(c, h))
        combine = r_union if self.kind == "union" else r_intersection
        sign = -1.0 if self.kind == "difference" else 1.0

        def node(x):
            vals = []
            for f in evals:
                v = f(x)
                vals.extend(v.unbind(0) if v.dim() == 2 else (v,))
            out = vals[0]
            for v in vals[1:]:
                out = combine(out, v if sign > 0 else -v, alpha)
            return out
        return node

    def lipschitz(self, alpha: float = 0.6, outside: bool = True) -> float:
        """A bound on |∇sdf| (dimensionless): where sdf ≥ 0 (``outside``) or anywhere.

        The primitives are exact distances (1). Each R-function combine (of §6) of a and b has
        ∂R/∂a, ∂R/∂b ≥ 0 with ∂R/∂a + ∂R/∂b = (2 ∓ (a + b)(1 − α)/√(a² + b² − 2αab))/(1 + α), so it
        multiplies its operands' bound by at most C = (2 + √(2 − 2α))/(1 + α) (1.81 at α = 0.6); a
        union, which lies below both operands, is outside only where both are, and there the sum is
        at most 1: a union's outside bound is its children's outside bounds' largest."""
        if self.kind in PRIMITIVES:
            return 1.0
        if self.kind == "union" and outside:
            return max(ch.lipschitz(alpha, True) for ch in self.children)
        c = (2 + math.sqrt(2 - 2 * alpha)) / (1 + alpha)
        return c ** (len(self.children) - 1) * max(ch.lipschitz(alpha, False) for ch in self.children)

    def interior_box(self) -> tuple[list[float], list[float]] | None:
        """(min, max) corners (m) of a box holding every point where sdf < 0; None: unbounded. Exact
        for the R-function combines, whose sign is the Boolean one's (a union is inside where a child
        is, an intersection where all are, a difference inside its first child)."""
        p = self.params
        if self.kind == "box":
            return list(p["min"]), list(p["max"])
        if self.kind == "sphere":
            return [c - p["radius"] for c in p["center"]], [c + p["radius"] for c in p["center"]]
        if self.kind == "cylinder":
            if p.get("height") is None:
                return None
            half = [p["height"] / 2 if i == p["axis"] else p["radius"] for i in range(len(p["center"]))]
            return [c - h for c, h in zip(p["center"], half)], [c + h for c, h in zip(p["center"], half)]
        if self.kind == "halfspace":
            return None
        boxes = [ch.interior_box() for ch in self.children]
        if self.kind == "difference":
            return boxes[0]
        if self.kind == "union":
            if any(b is None for b in boxes):
                return None
            return [min(v) for v in zip(*(b[0] for b in boxes))], [max(v) for v in zip(*(b[1] for b in boxes))]
        bounded = [b for b in boxes if b is not None]           # an intersection: inside every child
        if not bounded:
            return None
        return [max(v) for v in zip(*(b[0] for b in bounded))], [min(v) for v in zip(*(b[1] for b in bounded))]

    def inside(self, x: torch.Tensor, alpha: float = 0.6) -> torch.Tensor:
        """(N,) bool: sdf(x) < 0 at points x (N, d) m, the CSG evaluated only on the points inside
        :meth:`interior_box` (a source's region is a few hundred cells; the paper's waterfall asks
        about two million particles twice a sub-step). The box is widened by a few units in the last
        place of its coordinates: the sdf works from a rounded centre and half extent, and a point
        an ulp outside a face can read sdf < 0."""
        box = self.interior_box()
        if box is None:
            return self.sdf(x, alpha) < 0
        pad = 16 * torch.finfo(x.dtype).eps * (1 + max(abs(v) for corner in box for v in corner))
        lo, hi = (torch.tensor([v + s * pad for v in b], dtype=x.dtype, device=x.device)
                  for b, s in zip(box, (-1, 1)))
        near = ((x >= lo) & (x <= hi)).all(1).nonzero().squeeze(1)
        out = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        if near.numel():
            out[near] = self.sdf(x[near], alpha) < 0
        return out

    def sdf_fn(self, dtype, device, alpha: float):
        """The compiled :meth:`sdf` of this node for one dtype, device and alpha."""
        key = (dtype, device, alpha)
        f = self._compiled.get(key)
        if f is None:
            f = self._compiled[key] = self._compile(dtype, device, alpha)
        return f


class Solids:
    """The solid geometry of a scene at one time ``t`` (s): the user's obstacles and the domain walls.

    ``sdf(x)`` is the R-function union of every obstacle and the walls (the
    walls' distance is the distance to the nearest domain face, positive
    inside the domain), so a free-slip ramp near it covers both.

    ``motions[i]`` (a :class:`sim.motion.Motion` or None) moves obstacle i
    rigidly; every query is answered at the pose of time ``t``, and
    :meth:`at` gives the same solids at another time. The walls never move.
    """

    def __init__(self, shapes: list[Shape], size, alpha: float = 0.6, motions=None, t: float = 0.0,
                 _cells: dict | None = None, keep: bool = True):
        self.shapes = list(shapes)
        self.size = tuple(float(s) for s in size)
        self.alpha = alpha
        self.motions = list(motions) if motions is not None else [None] * len(self.shapes)
        if len(self.motions) != len(self.shapes):
            raise ValueError("one motion (or None) per shape")
        self.t = float(t)
        self._size_t: dict = {}                    # the domain's size as a tensor, per (dtype, device)
        # fields on a grid's cells and faces, shared by every pose of these solids (_grid_entry)
        self._cells: dict = {} if _cells is None else _cells
        self.keep = keep                           # False: every pose evaluates every obstacle afresh
        self._pose_fields: dict = {}               # moving solids: this pose's fields, per grid
        self._programs: dict = {}                  # this pose's compiled CSG programs (:meth:`_program`)

    def __getstate__(self):
        # a copy sent to another process recomputes its cell fields (tens of MB at the paper's grids)
        return self.__dict__ | {"_cells": {}, "_pose_fields": {}, "_programs": {}}

    @property
    def moving(self) -> bool:
        """Whether any obstacle moves (then the pose, and what depends on it, changes with time)."""
        return any(m is not None for m in self.motions)

    def at(self, t: float) -> "Solids":
        """These solids at time ``t`` (s); static solids are returned as they are."""
        if not self.moving or t == self.t:
            return self
        return Solids(self.shapes, self.size, self.alpha, self.motions, t, self._cells, self.keep)

    def _program(self, what) -> Program:
        """The compiled CSG of this pose: ``("shape", i)`` obstacle i, ``"obstacles"`` their union,
        ``"all"`` that with the walls, ``("fields", n, walls)`` the union of n given fields (and the
        walls'). The ops are :meth:`obstacles_sdf`'s and :meth:`sdf`'s eager ones in the same order, so
        a field made by one program and folded by another is bit for bit the one program's value."""
        prog = self._programs.get(what)
        if prog is not None:
            return prog
        prog = Program()
        d = len(self.size)
        if what in ("obstacles", "all"):
            for i in range(len(self.shapes)):
                self._append_shape(prog, i, d)
                if i:
                    prog.combine(UNION, 2, self.alpha)
        elif what[0] == "shape":
            self._append_shape(prog, what[1], d)
        else:
            for i in range(what[1]):
                prog.op(FIELD, count=i)
                if i:
                    prog.combine(UNION, 2, self.alpha)
        if what == "all" or (what[0] == "fields" and what[2]):
            prog.op(WALLS, self.size).combine(UNION, 2, self.alpha)
        self._programs[what] = prog
        return prog

    def _append_shape(self, prog: Program, i: int, d: int) -> None:
        m = self.motions[i]
        if m is None:
            prog.shape(self.shapes[i], self.alpha)
            return
        R = [v for row in m.rotation(self.t, d) for v in row]
        prog.op(POSE, R + list(m.centre(d)) + list(m.offset(self.t, d)))
        prog.shape(self.shapes[i], self.alpha).op(UNPOSE)

    def _shape_sdf(self, i: int, x: torch.Tensor) -> torch.Tensor:
        if native.usable(x):
            return self._program(("shape", i))(x)[0]
        m = self.motions[i]
        return self.shapes[i].sdf(x if m is None else m.to_body(x, self.t), self.alpha)

    def obstacles_sdf(self, x: torch.Tensor) -> torch.Tensor:
        """Distance to the user's obstacles only (+inf where there are none)."""
        if self.shapes and native.usable(x):
            return self._program("obstacles")(x)[0]
        return self._union(x, [self._shape_sdf(i, x) for i in range(len(self.shapes))])

    def _union(self, x: torch.Tensor, fields: list[torch.Tensor], walls: bool = False) -> torch.Tensor:
        """The obstacles' R-function union of their fields (N,) at x (N, d), in the shapes' order
        (``walls``: and then with the walls' distance, as :meth:`sdf`)."""
        if not fields:
            out = torch.full(x.shape[:1], float("inf"), dtype=x.dtype, device=x.device)
            return self.walls_sdf(x) if walls else out
        if native.usable(x, *fields):
            return self._program(("fields", len(fields), walls))(x, torch.stack(fields))[0]
        out = fields[0]
        for f in fields[1:]:
            out = r_union(out, f, self.alpha)
        return r_union(out, self.walls_sdf(x), self.alpha) if walls else out

    #: grids whose cell fields are kept (a sequence's grid and an edit's design grid)
    CELL_GRIDS = 2

    def cells_sdf(self, grid, device, dtype, walls: bool = False) -> torch.Tensor:
        """:meth:`obstacles_sdf` (``walls``: :meth:`sdf`) at the centres of ``grid``'s cells (a
        :class:`sim.grid.Grid`), (cells,) m in ``dtype``, bit for bit. A static obstacle's field is
        computed once per grid and kept for every pose of these solids; only the moving ones are
        evaluated again at each pose, once (on a paper-grid waterfall, the CSG on its 15M cells at every
        sub-step's pose was 41 % of the run). With moving obstacles the cell centres are kept too
        (cells × d floats: 79 MB at the paper's lighthouse grid)."""
        entry = self._grid_entry(grid, device, dtype)
        kept = entry if not self.moving else self._pose_fields.setdefault(self._grid_key(grid, device, dtype), {})
        pose = "walls" if walls else "obstacles"
        if pose in kept:
            return kept[pose]
        pts = entry.get("centres")
        if pts is None:
            pts = grid.cell_centers(device, dtype).reshape(-1, grid.dim)
            if self.moving:
                entry["centres"] = pts             # every pose evaluates the moving obstacles on them
        if walls:
            out = self._union(pts, [self.cells_sdf(grid, device, dtype)] if self.shapes else [], walls=True)
        else:
            fields = []
            for i, m in enumerate(self.motions):
                f = entry.get(i) if m is None else None
                if f is None:
                    f = self._shape_sdf(i, pts)
                    if m is None and self.moving:
                        entry[i] = f               # a static obstacle among moving ones
                fields.append(f)
            out = self._union(pts, fields)
        kept[pose] = out
        return out

    @staticmethod
    def _grid_key(grid, device, dtype) -> tuple:
        return grid.shape, grid.dx, dtype, torch.device(device or "cpu")

    def _grid_entry(self, grid, device, dtype) -> dict:
        """The fields kept for one grid (:meth:`cells_sdf`, :meth:`face_velocity`), the last
        ``CELL_GRIDS`` grids asked for."""
        if not self.keep:
            return {}
        key = self._grid_key(grid, device, dtype)
        entry = self._cells.pop(key, None)
        if entry is None:
            while len(self._cells) >= self.CELL_GRIDS:
                self._cells.pop(next(iter(self._cells)))
            entry = {}
        self._cells[key] = entry                   # the most recently used grid last
        return entry

    def velocity(self, x: torch.Tensor) -> torch.Tensor:
        """Velocity (N, d) m/s of the solid material at points x (N, d) m: that of the obstacle whose
        surface is nearest (the one x lies deepest in), zero for static obstacles and without any."""
        if not self.moving:
            return torch.zeros_like(x)
        return self._nearest_velocity(x, torch.stack([self._shape_sdf(i, x) for i in range(len(self.shapes))]))

    def face_velocity(self, grid, axis: int, faces: torch.Tensor, device, dtype) -> torch.Tensor:
        """Component ``axis`` of :meth:`velocity` (M,) m/s at the centres of the faces ``faces``
        (grid.face_shape(axis) bool, M of them, row-major order), bit for bit. Each static obstacle's
        distance at every face centre of the grid is kept for the later poses (per grid, with
        :meth:`cells_sdf`'s fields): on the paper's lighthouse grid the shore's and the tower's CSG at the
        3.2M closed faces was most of each sub-step's pose."""
        if not self.moving:
            return torch.zeros(int(faces.sum()), dtype=dtype, device=device)
        at = faces.nonzero()
        off = torch.tensor([0.0 if b == axis else 0.5 for b in range(grid.dim)], dtype=dtype, device=device)
        pts = (at.to(dtype) + off) * grid.dx
        if not self.keep:
            return self.velocity(pts)[:, axis]
        entry = self._grid_entry(grid, device, dtype)
        flat = faces.flatten().nonzero().squeeze(1)
        dist = []
        for i, m in enumerate(self.motions):
            if m is None:
                key = ("faces", axis, i)
                if key not in entry:
                    entry[key] = self._shape_sdf(i, grid.face_centers(axis, device, dtype).reshape(-1, grid.dim))
                dist.append(entry[key][flat])
            else:
                dist.append(self._shape_sdf(i, pts))
        return self._nearest_velocity(pts, torch.stack(dist))[:, axis]

    def _nearest_velocity(self, x: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
        """:meth:`velocity` at x (N, d) m given every obstacle's distance there (shapes, N)."""
        out = torch.zeros_like(x)
        nearest = dist.argmin(0)
        for i, m in enumerate(self.motions):
            if m is not None:
                sel = nearest == i
                out[sel] = m.velocity(x[sel], self.t)
        return out

    def max_speed(self) -> float:
        """Upper bound (m/s) on the speed of any solid material in the domain (0 when nothing moves)."""
        return max((m.max_speed(self.size) for m in self.motions if m is not None), default=0.0)

    def walls_sdf(self, x: torch.Tensor) -> torch.Tensor:
        key = (x.dtype, x.device)
        hi = self._size_t.get(key)
        if hi is None:
            hi = self._size_t[key] = torch.as_tensor(self.size, dtype=x.dtype, device=x.device)
        return torch.minimum(x, hi - x).amin(dim=-1)

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        """Signed distance (N,) to all solids, walls included, negative inside."""
        if not self.shapes:
            return self.walls_sdf(x)
        if native.usable(x):
            return self._program("all")(x)[0]
        return r_union(self.obstacles_sdf(x), self.walls_sdf(x), self.alpha)

    def normal(self, x: torch.Tensor, h: float) -> torch.Tensor:
        """Unit outward normal (N, d) of the solid field by central differences at spacing h."""
        return self._stencil(x, h, with_centre=False)[1]

    def sdf_and_normal(self, x: torch.Tensor, h: float) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`sdf` (N,) and :meth:`normal` (N, d) at x from one evaluation of the solids on the
        2d + 1 points: the CSG is a few dozen small torch ops per shape, so for a few hundred points
        one call costs about what each of the two did."""
        return self._stencil(x, h, with_centre=True)

    def _stencil(self, x: torch.Tensor, h: float, with_centre: bool):
        d = x.shape[1]
        eye = torch.eye(d, dtype=x.dtype, device=x.device) * h
        sets = [x[None]] if with_centre else []
        vals = self.sdf(torch.cat(sets + [x[None] + eye[:, None], x[None] - eye[:, None]]).reshape(-1, d))
        vals = vals.view(-1, x.shape[0])
        off = 1 if with_centre else 0
        g = ((vals[off:off + d] - vals[off + d:]) / (2 * h)).T
        return (vals[0] if with_centre else None), g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def lipschitz_outside(self) -> float:
        """A bound on |∇sdf| where :meth:`sdf` ≥ 0 (the obstacles' union with the walls, each outside
        there: :meth:`Shape.lipschitz`); the walls' distance and rigid motions are 1-Lipschitz."""
        return max([1.0] + [s.lipschitz(self.alpha, True) for s in self.shapes])

    def push_out(self, x: torch.Tensor, v: torch.Tensor, x_safe: torch.Tensor, margin: float, h: float,
                 candidates: torch.Tensor | None = None, in_place: bool = False):
        """Move particles that ended inside a solid back out; remove their inward velocity.

        Newton steps on the solid field take each offending particle to
        ``sdf = margin``; one still inside after that returns to ``x_safe``
        (its last position, known to be outside), so no particle is ever left
        inside a solid. Returns new ``(x, v)``; ``x`` and ``v`` themselves when no particle is inside.

        Moving solids: the velocity removed is the inward part *relative to the
        solid's* (a particle leaves a paddle's face at least as fast as the face
        moves), more Newton steps are taken (a particle swept over by a moving
        face may start deeper inside), and ``x_safe`` is used only where it is
        outside the solids at their current pose.

        ``candidates`` (N,) bool: the particles that may be within ``margin`` (the others are known
        to be farther, :meth:`sim.flip.Model.near_solids`); only they are evaluated. ``in_place``: x and v
        are the caller's to overwrite (the advection's own new tensors: two N×d copies at the paper's
        grids are 0.3–0.7 s of a 10.7M-particle sub-step).
        """
        if candidates is None:
            inside = self.sdf(x) < margin
        else:
            inside = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
            at = candidates.nonzero().squeeze(1)
            inside[at] = self.sdf(x[at]) < margin
        if not bool(inside.any()):
            return x, v
        if not in_place:
            x, v = x.clone(), v.clone()
        idx = inside.nonzero().squeeze(1)
        xi = x[idx]
        for _ in range(12 if self.moving else 4):
            phi = self.sdf(xi)
            n = self.normal(xi, h)
            xi = xi + (margin - phi).clamp_min(0)[:, None] * n
        n = self.normal(xi, h)
        still = self.sdf(xi) < 0.5 * margin
        if self.moving:
            still &= self.sdf(x_safe[idx]) >= 0.5 * margin
        xi = torch.where(still[:, None], x_safe[idx], xi)
        vi = v[idx]
        if self.moving:
            us = self.velocity(xi)
            vn = ((vi - us) * n).sum(-1, keepdim=True)
        else:
            vn = (vi * n).sum(-1, keepdim=True)
        v[idx] = vi - vn.clamp_max(0) * n
        x[idx] = xi
        return x, v
