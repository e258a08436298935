"""Scene files (TOML, see docs/formats.md) and the built-in scenes.

A scene is validated completely on load: any problem raises
:class:`SceneError` naming the file and the field, so the CLI can answer
with one line and exit code 2.
"""
from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import torch

from .builtins import builtin_description, builtin_grid, builtin_names, builtin_text  # noqa: F401 (also from here)
from .errors import SceneError
from .flip import Model, Params, State
from .grid import Grid
from .limits import MAX_SUBSTEPS, memory_problem
from .motion import KINDS as MOTION_KINDS, Motion
from .solids import Shape, Solids
from .sources import Sink, Source, cell_mask, drain, emit

PRIMITIVES = ("box", "sphere", "cylinder", "halfspace")
OPERATORS = ("union", "intersection", "difference")
MOTION_FIELDS = {"rotate": ("center", "axis", "omega"), "oscillate": ("direction", "amplitude", "period"),
                 "translate": ("velocity",)}
SOURCE_FIELDS = ("velocity", "start", "end")
SHAPE_FIELDS = {"box": ("min", "max"), "sphere": ("center", "radius"),
                "cylinder": ("center", "radius", "axis", "height"), "halfspace": ("point", "normal")}

# Ranges of the scene's numbers (docs/formats.md). Work limits are derived, not fixed: the memory a
# scene needs is estimated before anything is allocated, and the sub-steps a frame may need are bounded.
MIN_CELLS = 4                 # cells along every axis
MAX_FRAMES = 100_000
FPS_RANGE = (1.0, 1000.0)
CFL_RANGE = (0.01, 10.0)
MAX_GRAVITY = 1000.0          # m/s² per component (about 100 g)


@dataclass
class Scene:
    """A validated scene: everything needed to build a :class:`Model` and seed particles."""

    name: str
    dim: int
    size: tuple[float, ...]
    dx: float
    shape: tuple[int, ...]
    fps: float
    frames: int
    params: Params
    particles_per_cell: int
    liquids: list[Shape]
    solids: list[Shape]
    alpha: float = 0.6
    seed: int = 0
    raw: dict = field(default_factory=dict)
    motions: list = field(default_factory=list)      # per solid: a sim.motion.Motion or None
    sources: list[Source] = field(default_factory=list)
    sinks: list[Sink] = field(default_factory=list)

    @property
    def grid(self) -> Grid:
        return Grid(self.shape, self.dx)

    @property
    def has_ids(self) -> bool:
        """Whether particles come and go (sources or sinks): then they carry ids (sim/sources.py)."""
        return bool(self.sources or self.sinks)

    def solid_geometry(self, t: float = 0.0) -> Solids:
        """The solids at their pose of time ``t`` (s)."""
        return Solids(self.solids, self.grid.size, self.alpha, self.motions or None, t)

    def model(self, device="cpu", dtype=torch.float32) -> Model:
        return Model(self.grid, self.solid_geometry(), self.params, torch.device(device), dtype,
                     tuple(self.sources), tuple(self.sinks))

    def with_resolution(self, resolution: int) -> "Scene":
        raw = dict(self.raw)
        raw.pop("dx", None)
        raw["resolution"] = resolution
        return parse_scene(raw, self.name)

    def with_frames(self, frames: int) -> "Scene":
        raw = dict(self.raw)
        raw["frames"] = frames
        return parse_scene(raw, self.name)


def load_scene(spec: str, resolution: int | None = None, frames: int | None = None) -> Scene:
    """A built-in scene by name, or a TOML file by path; ``resolution`` (cells along the longest axis)
    and ``frames`` override the file's before it is validated, so a scene whose own grid would not fit
    in memory can still be loaded scaled down.

    A built-in's name means the built-in unless a *file* of that name exists: a folder named
    like one (``liquidctl simulate tank2d --out tank2d``) does not hide it."""
    path = Path(spec)
    if spec in builtin_names() and not path.is_file():
        text = builtin_text(spec)
        source = spec
    elif path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise SceneError(spec, "file", "no such scene file")
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise SceneError(spec, "file", f"cannot read: {e}") from None
        source = str(path)
    else:
        raise SceneError(spec, "scene", f"unknown scene; built-ins are {', '.join(builtin_names())}")
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(source, "toml", f"malformed TOML: {e}") from None
    if resolution is not None:
        raw.pop("dx", None)
        raw["resolution"] = resolution
    if frames is not None:
        raw["frames"] = frames
    return parse_scene(raw, source)


def _num(src, name, value, positive=False, integer=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SceneError(src, name, f"must be a finite number, got {value!r}")
    if integer and int(value) != value:
        raise SceneError(src, name, f"must be an integer, got {value!r}")
    if positive and value <= 0:
        raise SceneError(src, name, f"must be positive, got {value!r}")
    return int(value) if integer else float(value)


def _bool(src, name, value):
    if not isinstance(value, bool):
        raise SceneError(src, name, f"must be true or false, got {value!r}")
    return value


def _vec(src, name, value, dim, positive=False):
    if not isinstance(value, list) or len(value) != dim:
        raise SceneError(src, name, f"must be a list of {dim} numbers, got {value!r}")
    return [_num(src, f"{name}[{i}]", v, positive) for i, v in enumerate(value)]


def _fields(src: str, where: str, body, allowed, what: str):
    """Check that ``body`` is a table of only ``allowed`` keys; returns ``need(key)``: its value, or
    a SceneError naming the missing field."""
    if not isinstance(body, dict):
        raise SceneError(src, where, "must be a table")
    unknown = sorted(set(body) - set(allowed))
    if unknown:
        raise SceneError(src, f"{where}.{unknown[0]}", f"unknown field; {what} has {', '.join(allowed)}")

    def need(key):
        if key not in body:
            raise SceneError(src, f"{where}.{key}", "missing")
        return body[key]

    return need


def parse_shape(src: str, name: str, node, dim: int) -> Shape:
    """One CSG node: an inline table with exactly one key, a primitive or an operator."""
    if not isinstance(node, dict) or len(node) != 1:
        raise SceneError(src, name, f"a shape is a table with one key of {PRIMITIVES + OPERATORS}")
    kind, body = next(iter(node.items()))
    where = f"{name}.{kind}"
    if kind in OPERATORS:
        if not isinstance(body, list) or len(body) < 2:
            raise SceneError(src, where, "needs a list of at least two shapes")
        return Shape(kind, {}, [parse_shape(src, f"{where}[{i}]", c, dim) for i, c in enumerate(body)])
    if kind not in PRIMITIVES:
        raise SceneError(src, name, f"unknown shape {kind!r}; use one of {PRIMITIVES + OPERATORS}")
    need = _fields(src, where, body, SHAPE_FIELDS[kind], f"a {kind}")
    if kind == "box":
        lo, hi = _vec(src, f"{where}.min", need("min"), dim), _vec(src, f"{where}.max", need("max"), dim)
        if any(h <= l for l, h in zip(lo, hi)):
            raise SceneError(src, where, "max must exceed min on every axis")
        return Shape("box", {"min": lo, "max": hi})
    if kind == "sphere":
        return Shape("sphere", {"center": _vec(src, f"{where}.center", need("center"), dim),
                                "radius": _num(src, f"{where}.radius", need("radius"), positive=True)})
    if kind == "cylinder":
        if dim != 3:
            raise SceneError(src, where, "cylinder is 3D only (use sphere for a disc in 2D)")
        axis = _num(src, f"{where}.axis", need("axis"), integer=True)
        if axis not in (0, 1, 2):
            raise SceneError(src, f"{where}.axis", "must be 0, 1 or 2")
        height = body.get("height")
        return Shape("cylinder", {"center": _vec(src, f"{where}.center", need("center"), dim),
                                  "radius": _num(src, f"{where}.radius", need("radius"), positive=True),
                                  "axis": axis,
                                  "height": None if height is None else _num(src, f"{where}.height", height, positive=True)})
    normal = _vec(src, f"{where}.normal", need("normal"), dim)
    if all(c == 0 for c in normal):
        raise SceneError(src, f"{where}.normal", "must not be zero")
    return Shape("halfspace", {"normal": normal, "point": _vec(src, f"{where}.point", need("point"), dim)})


def parse_motion(src: str, name: str, node, dim: int) -> Motion:
    """A solid's ``motion``: an inline table with one key of :data:`sim.motion.KINDS`."""
    if not isinstance(node, dict) or len(node) != 1:
        raise SceneError(src, name, f"a motion is a table with one key of {MOTION_KINDS}")
    kind, body = next(iter(node.items()))
    if kind not in MOTION_KINDS:
        raise SceneError(src, name, f"unknown motion {kind!r}; use one of {', '.join(MOTION_KINDS)}")
    where = f"{name}.{kind}"
    need = _fields(src, where, body, MOTION_FIELDS[kind], kind)

    def unit(key, value, n):
        vec = _vec(src, f"{where}.{key}", value, n)
        norm = math.sqrt(sum(c * c for c in vec))
        if norm == 0:
            raise SceneError(src, f"{where}.{key}", "must not be zero")
        return [c / norm for c in vec]

    if kind == "rotate":
        params = {"center": _vec(src, f"{where}.center", need("center"), dim),
                  "omega": _num(src, f"{where}.omega", need("omega"))}
        if dim == 3:
            params["axis"] = unit("axis", need("axis"), 3)
        elif "axis" in body:
            axis = _vec(src, f"{where}.axis", body["axis"], 3)
            if axis not in ([0, 0, 1], [0, 0, -1]):
                raise SceneError(src, f"{where}.axis", f"a 2D rotation turns about z: [0, 0, 1] or [0, 0, -1], "
                                 f"got {body['axis']!r}")
            params["axis"] = axis
        return Motion(kind, params)
    if kind == "oscillate":
        return Motion(kind, {"direction": unit("direction", need("direction"), dim),
                             "amplitude": _num(src, f"{where}.amplitude", need("amplitude"), positive=True),
                             "period": _num(src, f"{where}.period", need("period"), positive=True)})
    return Motion(kind, {"velocity": _vec(src, f"{where}.velocity", need("velocity"), dim)})


def _split(src: str, name: str, node, extra) -> tuple[dict, dict]:
    """A table holding one shape and the keys ``extra``: (the shape's table, the extra keys')."""
    if not isinstance(node, dict):
        raise SceneError(src, name, "must be a table holding one shape")
    return ({k: v for k, v in node.items() if k not in extra}, {k: v for k, v in node.items() if k in extra})


def parse_source(src: str, name: str, node, dim: int, alpha: float, seed: int, index: int) -> Source:
    shape, keys = _split(src, name, node, SOURCE_FIELDS)
    if "velocity" not in keys:
        raise SceneError(src, f"{name}.velocity", "missing (the inflow velocity, m/s)")
    vel = _vec(src, f"{name}.velocity", keys["velocity"], dim)
    start = _num(src, f"{name}.start", keys.get("start", 0.0))
    if start < 0:
        raise SceneError(src, f"{name}.start", f"must be at least 0 s, got {start:g}")
    end = _num(src, f"{name}.end", keys["end"]) if "end" in keys else math.inf
    if end <= start:
        raise SceneError(src, f"{name}.end", f"must be later than start ({start:g} s), got {end:g}")
    return Source(parse_shape(src, name, shape, dim), tuple(vel), start, end, alpha, seed, index)


KNOWN_KEYS = {"dim", "size", "dx", "resolution", "fps", "frames", "gravity", "flip_ratio", "particles_per_cell",
              "liquid", "solid", "source", "sink", "cfl", "cfl_exempt", "pressure_tol", "alpha", "seed", "name",
              "preconditioner", "volume_correction"}


def parse_scene(raw: dict, source: str) -> Scene:
    """Validate a scene table (parsed TOML) into a :class:`Scene`."""
    src = source
    unknown = sorted(set(raw) - KNOWN_KEYS)
    if unknown:
        raise SceneError(src, unknown[0], f"unknown key; known keys are {', '.join(sorted(KNOWN_KEYS))}")
    if "dim" not in raw:
        raise SceneError(src, "dim", "missing")
    dim = _num(src, "dim", raw["dim"], integer=True)
    if dim not in (2, 3):
        raise SceneError(src, "dim", f"must be 2 or 3, got {dim}")
    if "size" not in raw:
        raise SceneError(src, "size", "missing")
    size = _vec(src, "size", raw["size"], dim, positive=True)
    if ("dx" in raw) == ("resolution" in raw):
        raise SceneError(src, "dx", "give exactly one of dx or resolution")
    if "dx" in raw:
        dx = _num(src, "dx", raw["dx"], positive=True)
    else:
        res = _num(src, "resolution", raw["resolution"], positive=True, integer=True)
        dx = max(size) / res
    shape = tuple(round(s / dx) for s in size)
    grid_key = "dx" if "dx" in raw else "resolution"
    if min(shape) < MIN_CELLS:
        raise SceneError(src, grid_key, f"gives a {'x'.join(map(str, shape))} grid; every axis needs at least "
                         f"{MIN_CELLS} cells (dx must be at most a quarter of the smallest size)")
    for key in ("fps", "frames"):
        if key not in raw:
            raise SceneError(src, key, "missing")
    fps = _num(src, "fps", raw["fps"], positive=True)
    if not FPS_RANGE[0] <= fps <= FPS_RANGE[1]:
        raise SceneError(src, "fps", f"must be in [{FPS_RANGE[0]:g}, {FPS_RANGE[1]:g}], got {fps:g}")
    frames = _num(src, "frames", raw["frames"], positive=True, integer=True)
    if frames > MAX_FRAMES:
        raise SceneError(src, "frames", f"must be at most {MAX_FRAMES}, got {frames}")
    gravity = _vec(src, "gravity", raw.get("gravity", [0.0, -9.81] if dim == 2 else [0.0, -9.81, 0.0]), dim)
    if max(abs(g) for g in gravity) > MAX_GRAVITY:
        raise SceneError(src, "gravity", f"components must be within ±{MAX_GRAVITY:g} m/s², got {gravity}")
    flip = _num(src, "flip_ratio", raw.get("flip_ratio", 0.97))
    if not 0 <= flip <= 1:
        raise SceneError(src, "flip_ratio", f"must be in [0, 1], got {flip}")
    ppc = _num(src, "particles_per_cell", raw.get("particles_per_cell", 4 if dim == 2 else 8), positive=True, integer=True)
    precond = raw.get("preconditioner", "mg")
    if precond not in ("mg", "jacobi"):
        raise SceneError(src, "preconditioner", "must be 'mg' or 'jacobi'")
    cfl = _num(src, "cfl", raw.get("cfl", 1.0), positive=True)
    if not CFL_RANGE[0] <= cfl <= CFL_RANGE[1]:
        raise SceneError(src, "cfl", f"must be in [{CFL_RANGE[0]:g}, {CFL_RANGE[1]:g}], got {cfl:g}")
    exempt = _num(src, "cfl_exempt", raw.get("cfl_exempt", 0), integer=True)
    if exempt < 0:
        raise SceneError(src, "cfl_exempt", f"must be 0 or more (particles), got {exempt}")
    tol = _num(src, "pressure_tol", raw.get("pressure_tol", 1e-5), positive=True)
    if not 1e-12 <= tol < 1:
        raise SceneError(src, "pressure_tol", f"must be in [1e-12, 1), got {tol:g}")
    params = Params(gravity=tuple(gravity), flip_ratio=flip, cfl=cfl, cfl_exempt=exempt, pressure_tol=tol,
                    preconditioner=precond, particles_per_cell=ppc,
                    volume_correction=_bool(src, "volume_correction", raw.get("volume_correction", True)))
    substeps = substeps_per_frame(size, dx, fps, cfl, gravity)
    if substeps > MAX_SUBSTEPS:
        raise SceneError(src, "fps", f"with cfl {cfl:g} and gravity {gravity} a frame needs ~{substeps:.3g} "
                         f"sub-steps (at most {MAX_SUBSTEPS})")
    # the grid alone first: counting the liquid's cells below allocates grid-sized tensors
    problem = memory_problem(grid_memory(shape), f"a {'x'.join(map(str, shape))} grid")
    if problem:
        raise SceneError(src, grid_key, problem)
    seed = _num(src, "seed", raw.get("seed", 0), integer=True)
    if not 0 <= seed < 2 ** 63:
        raise SceneError(src, "seed", f"must be in [0, 2^63), got {seed}")
    alpha = _num(src, "alpha", raw.get("alpha", 0.6), positive=True)
    if alpha > 1:
        raise SceneError(src, "alpha", "must be in (0, 1]")

    def tables(key):
        items = raw.get(key, [])
        if not isinstance(items, list):
            raise SceneError(src, key, f"use [[{key}]] tables")
        return items

    liquids = [parse_shape(src, f"liquid[{i}]", node, dim) for i, node in enumerate(tables("liquid"))]
    solids, motions = [], []
    for i, node in enumerate(tables("solid")):
        body, keys = _split(src, f"solid[{i}]", node, ("motion",))
        solids.append(parse_shape(src, f"solid[{i}]", body, dim))
        motions.append(parse_motion(src, f"solid[{i}].motion", keys["motion"], dim) if "motion" in keys else None)
    sources = [parse_source(src, f"source[{i}]", node, dim, alpha, seed, i) for i, node in enumerate(tables("source"))]
    sinks = [Sink(parse_shape(src, f"sink[{i}]", node, dim), alpha) for i, node in enumerate(tables("sink"))]
    if not liquids and not sources:
        raise SceneError(src, "liquid", "a scene needs at least one [[liquid]] region (or a [[source]])")
    speed = max([m.max_speed(size) for m in motions if m is not None] + [s.speed for s in sources], default=0.0)
    if speed > 0:
        substeps = substeps_per_frame(size, dx, fps, cfl, gravity, speed)
        if substeps > MAX_SUBSTEPS:
            raise SceneError(src, "fps", f"with the solids' motion and the sources' inflow (up to {speed:.3g} m/s) "
                             f"a frame needs ~{substeps:.3g} sub-steps (at most {MAX_SUBSTEPS})")
    scene = Scene(name=str(raw.get("name", Path(source).stem)), dim=dim, size=tuple(size), dx=dx, shape=shape,
                  fps=fps, frames=frames, params=params, particles_per_cell=ppc, liquids=liquids,
                  solids=solids, alpha=alpha, seed=seed,
                  raw=dict(raw), motions=motions, sources=sources, sinks=sinks)
    grid = scene.grid
    centres = grid.cell_centers(dtype=torch.float64).reshape(-1, dim)
    geometry = scene.solid_geometry()
    # the solids' CSG runs only at the cells of the liquid and of the sources, each region's own CSG only
    # in its box (Shape.inside): at the paper's waterfall grid the solids at all 15M cells took 10 s
    liquid = torch.zeros(centres.shape[0], dtype=torch.bool)
    for i, liq in enumerate(liquids):
        at = liq.inside(centres, alpha).nonzero().squeeze(1)
        at = at[geometry.sdf(centres[at]) > 0]
        if not at.numel():
            raise SceneError(src, f"liquid[{i}]", "lies outside the domain or inside solids (no liquid cell)")
        liquid[at] = True
    liquid = liquid.view(shape)
    regions = []
    for i, so in enumerate(sources):
        inside = so.inside(centres)
        at = inside.nonzero().squeeze(1)
        posed = geometry if so.start == 0 or not any(motions) else scene.solid_geometry(so.start)
        if not bool((posed.sdf(centres[at]) > 0).any()):
            raise SceneError(src, f"source[{i}]", "has no cell in the domain outside the solids (it lies outside "
                             "the domain, inside a solid, or between cell centres)")
        regions.append(inside.view(shape))
    del centres
    drained = torch.zeros(shape, dtype=torch.bool)
    for i, sk in enumerate(sinks):
        near = cell_mask(grid, lambda x: sk.sdf(x) - 0.5 * dx, dtype=torch.float64)
        if not bool(near.any()):
            raise SceneError(src, f"sink[{i}]", "lies outside the domain (no cell centre within half a cell of it)")
        drained |= cell_mask(grid, sk.sdf, dtype=torch.float64)
    if sinks and bool(drained.all()):
        raise SceneError(src, "sink" if len(sinks) > 1 else "sink[0]", "covers the whole domain (every particle "
                         "would be removed)")
    most = ppc * liquid_cells_bound(scene, liquid, regions)
    problem = memory_problem(memory_estimate(shape, most), f"a {'x'.join(map(str, shape))} grid with {ppc} "
                             f"particles per cell (up to ~{most:.3g} particles)")
    if problem:
        raise SceneError(src, "particles_per_cell" if ppc > (4 if dim == 2 else 8) else grid_key, problem)
    return scene


def substeps_per_frame(size, dx: float, fps: float, cfl: float, gravity, boundary_speed: float = 0.0) -> float:
    """Sub-steps a frame may take (sim.flip.cfl_dt): a particle in free fall across the domain, or
    moving at ``boundary_speed`` (m/s, the fastest moving solid or source), whichever is faster."""
    g = math.sqrt(sum(c * c for c in gravity))
    speed = max(math.sqrt(2 * g * math.sqrt(sum(s * s for s in size))), boundary_speed) + math.sqrt(g * dx)
    return max(1.0, speed / (fps * cfl * dx))


#: peak bytes of a run, calibrated on `liquidctl reproduce washer --full` (2.8 GB at 1.77M particles on
#: 1.2M cells, its edit pass included; a plain simulate of 1.29M particles peaks at 0.8 GB): the
#: interpreter and torch, each particle (its state, a step's temporaries, the edit's copies of a frame),
#: each cell (the grid's fields, the multigrid, the scene's own cell masks while it is parsed)
BASE_BYTES, PARTICLE_BYTES, CELL_BYTES = 0.5 * 1024 ** 3, 1024, 400
#: bytes of candidate samples (float64, with the shape tests' temporaries) seeded at once
SEED_CHUNK_BYTES = 128 * 1024 ** 2


def grid_memory(shape) -> float:
    """Bytes the grid of ``shape`` cells needs before any particle (checked before anything is allocated)."""
    return BASE_BYTES + CELL_BYTES * math.prod(shape)


def memory_estimate(shape, particles: float) -> float:
    """Bytes a run needs at its peak with at most ``particles`` particles on a grid of ``shape`` cells
    (seeding goes in chunks of :data:`SEED_CHUNK_BYTES`, so it adds no more than that)."""
    return grid_memory(shape) + PARTICLE_BYTES * particles + SEED_CHUNK_BYTES


def liquid_cells_bound(scene: Scene, liquid: torch.Tensor, regions) -> int:
    """At most how many cells the scene's liquid fills during its shot: the initial liquid's cells
    (``liquid``, grid-shaped bool), plus each source's cells (``regions``, one mask per source) and what
    flows out of it while it is active (|v_i| · t / dx times its cells seen along axis i, summed over
    the axes: the flux exactly for a box, more than it for any convex region), capped at the whole grid.
    Sinks are not subtracted (a bound, not a forecast)."""
    total = float(liquid.sum())
    duration = scene.frames / scene.fps
    for so, region in zip(scene.sources, regions):
        active = max(0.0, min(so.end, duration) - so.start)
        total += float(region.sum())
        for axis, v in enumerate(so.velocity):
            total += abs(v) * active / scene.dx * float(region.any(dim=axis).sum())
    return int(min(math.prod(scene.shape), math.ceil(total)))


def seed_particles(scene: Scene, device="cpu", dtype=torch.float32, chunk_bytes: int | None = None) -> State:
    """Jittered samples in the liquid regions, outside solids; deterministic for ``scene.seed``.

    With ``particles_per_cell`` = 2^d the samples are stratified (one per
    sub-cell), otherwise uniform in each cell. Samples are tested
    individually against the liquid and solid shapes (solids at their pose of t = 0).

    A scene with sources or sinks gets particle ids 0..N−1, sources active at t = 0 are filled
    (:func:`sim.sources.emit`), so frame 0 shows them full, and nothing is seeded inside a sink.
    ``chunk_bytes`` bounds the candidate samples held at once (default :data:`SEED_CHUNK_BYTES`).
    """
    grid = scene.grid
    d, ppc = scene.dim, scene.particles_per_cell
    gen = torch.Generator().manual_seed(scene.seed)
    corners = grid.cell_centers(dtype=torch.float64).reshape(-1, d) - 0.5 * grid.dx
    sub = round(ppc ** (1 / d))
    offs = torch.tensor(list(itertools.product(range(sub), repeat=d)), dtype=torch.float64) \
        if sub ** d == ppc else None
    solids = scene.solid_geometry()
    # a chunk of cells at a time (the draws follow one another in the generator's stream, so the samples
    # are the same bit for bit whatever the chunk)
    chunk = max(1, int(chunk_bytes or SEED_CHUNK_BYTES) // (ppc * d * 8 * 10))
    kept = []
    for c0 in range(0, corners.shape[0], chunk):
        cells = corners[c0:c0 + chunk]
        local = torch.rand((cells.shape[0], ppc, d), generator=gen, dtype=torch.float64)
        if offs is not None:
            local = (offs[None] + local) / sub
        pts = (cells[:, None, :] + local * grid.dx).reshape(-1, d)
        inside = torch.zeros(pts.shape[0], dtype=torch.bool)
        for liq in scene.liquids:
            inside |= liq.sdf(pts, scene.alpha) < 0
        inside &= solids.sdf(pts) > 0.05 * grid.dx
        kept.append(pts[inside].to(dtype=dtype))
    x = torch.cat(kept).to(device=device)
    if not scene.has_ids:
        return State(x, torch.zeros_like(x), 0.0)
    state = State(x, torch.zeros_like(x), 0.0, torch.arange(x.shape[0], dtype=torch.int64, device=x.device),
                  x.shape[0])
    model = scene.model(device, dtype)
    return drain(model, emit(model, state) if scene.sources else state)
