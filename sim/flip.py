"""The FLIP/PIC step (Zhu & Bridson 2005), as a composition of named operators:

    p2g → extrapolate → forces → boundaries → project → g2p → advect

``project`` also solves, on the same matrix, for the volume correction's
particle displacement (sim/density.py; ``Params.volume_correction``), which
``advect`` adds to the particles' new positions.

A :class:`Model` is static (grid, solids, parameters); a :class:`State` is
what changes (particles). ``step`` maps a state to the next one.

Scenes in motion (moving solids, sources and sinks; sim/motion.py,
sim/sources.py): ``Model.at(t)`` is the model *posed* at time t — solids at
their pose, active sources closed to the pressure solve — and ``step`` adds
operators: ``emit`` (sources top up their regions) before p2g, ``carry``
(a source's liquid moves at its velocity) and ``drain`` (sinks remove
particles) after advect. A scene without them takes none of these paths:
``at`` returns the model itself.
"""
from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import torch

from .density import cap_shift, density_displacement, density_error, density_ratio
from .errors import SimulationError
from .extrapolate import extrapolate_faces
from .grid import Grid
from .levelset import fill_enclosed_air, particle_levelset
from .limits import MAX_SUBSTEPS
from .pressure import PoissonSystem, Projection, project
from .solids import Solids
from .sources import Sink, Source, carry, drain, emit
from .transfer import g2p, p2g
from .window import ALIGN, Window, liquid_window, margin_cells

#: A force hook: ``(state, model, u, dt) -> face velocity increment`` (list of face tensors, m/s, on u's
#: faces). A hook whose ``takes_window`` is true is also passed ``window=`` (a sim.window.Window, or None
#: for the whole grid): u and its increments are then that window's, its bounds multiples of the hook's
#: ``window_align`` (cells) if it has one; any other hook makes the sub-step run on the whole grid.
Force = Callable[["State", "Model", list, float], list]


@dataclass
class Params:
    """Numerical parameters of the simulation."""

    gravity: tuple[float, ...] = (0.0, -9.81)
    flip_ratio: float = 0.97
    cfl: float = 1.0              # max cells a particle may travel in one sub-step
    pressure_tol: float = 1e-5    # relative max-norm residual of the Poisson solve
    pressure_max_iter: int = 500
    preconditioner: str = "mg"
    # faces past the fluid the velocity is extrapolated to after the projection; None: as far as a
    # particle's RK2 midpoint reads (:meth:`layers`)
    extrapolate_layers: int | None = None
    # the fastest particles, at most this many, that do not set the sub-step (0: every particle does); a
    # particle the sub-step's field carries more than cfl cells is advected in up to MAX_SUBCYCLES midpoint
    # cycles of it instead (:func:`_speed`, :func:`_subcycle`)
    cfl_exempt: int = 0
    # volume correction (sim/density.py): push over-dense particles apart so the liquid keeps its volume
    volume_correction: bool = True
    particles_per_cell: int | None = None   # rest density n₀, particles per cell as seeded; None: 2^dim
    volume_relax: float = 0.5     # κ, fraction of the density error corrected per sub-step
    volume_tol: float = 1e-2      # relative residual of the correction's Poisson solve
    volume_max_iter: int = 1      # CG iterations: the smooth part of ψ is enough; the next step corrects the rest
    volume_max_shift: float = 0.5  # cells a particle may be moved by the correction in one sub-step

    def layers(self) -> int:
        """``extrapolate_layers``, or where None ⌈cfl⌉ + 2, at least 3 (the default ``cfl`` 1's): the
        faces past the fluid that a sub-step's RK2 midpoint may read, counted in axis steps, which a
        diagonal move takes up to d of per cell. Fewer, and the liquid's leading particles at a large
        ``cfl`` read the zero velocity beyond and lag (a block thrown diagonally at ``cfl`` 8 in 2D: 48 %
        behind with 3 layers, within 0.5 % with 10; tests/test_subcycle.py). An exempt particle's
        sub-cycles (``cfl_exempt``) reach farther and may lag (:func:`_subcycle`)."""
        if self.extrapolate_layers is not None:
            return int(self.extrapolate_layers)
        return max(3, math.ceil(self.cfl) + 2)

    def rest_particles_per_cell(self) -> float:
        return float(self.particles_per_cell or 2 ** len(self.gravity))


def inner_faces(closed: torch.Tensor, axis: int) -> torch.Tensor:
    """The faces of ``closed`` (one axis' face shape, bool) that are not domain walls."""
    inner = closed.clone()
    inner.narrow(axis, 0, 1).zero_()
    inner.narrow(axis, closed.shape[axis] - 1, 1).zero_()
    return inner


@dataclass
class Model:
    """Simulation model: grid, solid geometry, parameters, sources and sinks, posed at time ``t`` (s).

    ``solid_cells`` (grid.shape bool) are the cells closed to the flow at that time (obstacles at
    their pose, and active sources), ``closed_faces`` (face shapes, bool) the faces whose normal
    velocity is prescribed, ``face_velocity`` that velocity (m/s, face shapes; None: zero, as for
    static solids). See :meth:`at`.
    """

    grid: Grid
    solids: Solids
    params: Params
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    dtype: torch.dtype = torch.float32
    sources: tuple[Source, ...] = ()
    sinks: tuple[Sink, ...] = ()
    t: float = 0.0

    def __post_init__(self):
        self._poses: dict[float, Model] = {}
        self.solids = self.solids.at(self.t)
        self.solid_cells = (self.solids.cells_sdf(self.grid, self.device, self.dtype) < 0).view(self.grid.shape)
        self._cell_solids = None                   # their field with the walls' (near_solids), when asked
        active = [(s, s.cells(self.grid, self.device, self.dtype)) for s in self.sources if s.active(self.t)]
        for _, cells in active:
            self.solid_cells = self.solid_cells | cells
        self.closed_faces = self._closed_faces()
        self.face_velocity = self._face_velocity(active) if self.solids.moving or active else None
        self._crop = None
        self._boundary_speed = None

    def crop(self, win: Window) -> tuple:
        """(solid_cells, closed_faces, face_velocity) on a sub-step's window (sim/window.py), the last
        window's kept: its bounds are aligned, so consecutive sub-steps mostly share it."""
        if self._crop is None or self._crop[0] != win:
            fv = None if self.face_velocity is None else win.crop_faces(self.face_velocity)
            self._crop = (win, win.crop_cells(self.solid_cells), win.crop_faces(self.closed_faces), fv)
        return self._crop[1:]

    @property
    def time_dependent(self) -> bool:
        """Whether the boundaries change with time (moving solids or sources)."""
        return self.solids.moving or bool(self.sources)

    def at(self, t: float) -> "Model":
        """This model posed at time ``t`` (s): itself when nothing in it depends on time."""
        if not self.time_dependent or t == self.t:
            return self
        # a sub-step's end pose is the next one's start pose (and cfl_dt's): build each once
        posed = self._poses.get(t)
        if posed is None:
            if not self.solids.moving and self._active(t) == self._active(self.t):
                # the same boundary at another time (static solids, the same sources running): its
                # cells and faces are shared, not rebuilt on the whole grid
                posed = copy.copy(self)
                posed.t, posed._poses = t, {}
            else:
                posed = replace(self, solids=self.solids.at(t), t=t)
            if len(self._poses) >= 4:
                self._poses.pop(next(iter(self._poses)))
            self._poses[t] = posed
        return posed

    def _active(self, t: float) -> tuple[bool, ...]:
        return tuple(s.active(t) for s in self.sources)

    @property
    def boundary_speed(self) -> float:
        """Largest prescribed velocity on a closed face (m/s; 0 for static solids), found once per pose
        (every sub-step asks; a pass over the whole grid's faces)."""
        if self.face_velocity is None:
            return 0.0
        if self._boundary_speed is None:
            self._boundary_speed = max(float(f.abs().max()) if f.numel() else 0.0 for f in self.face_velocity)
        return self._boundary_speed

    def _face_velocity(self, sources) -> list[torch.Tensor]:
        """Normal velocity (m/s) of every closed face: the moving solid's (its rigid motion at the face
        centre, u·n = u_s·n) or, on faces touching an active source's cells, the source's; zero on the
        domain walls and static solids. ``sources``: (Source, its cells (grid.shape bool)) pairs."""
        out = []
        for a in range(self.grid.dim):
            n = self.grid.shape[a]
            # the moving solids are evaluated on the closed faces inside the domain only (a sixth of the
            # washer's faces; bench/pose_bench.py times it against all of them), the static ones' distances
            # read where Solids.face_velocity keeps them
            inner = inner_faces(self.closed_faces[a], a)
            ua = torch.zeros(self.grid.face_shape(a), dtype=self.dtype, device=self.device)
            if self.solids.moving:
                ua[inner] = self.solids.face_velocity(self.grid, a, inner, self.device, self.dtype)
            for s, cells in sources:
                touch = torch.zeros_like(self.closed_faces[a])
                touch.narrow(a, 0, n).logical_or_(cells)
                touch.narrow(a, 1, n).logical_or_(cells)
                ua = torch.where(touch, torch.full_like(ua, s.velocity[a]), ua)
            ua = torch.where(inner, ua, torch.zeros_like(ua))
            out.append(ua)
        return out

    def _closed_faces(self) -> list[torch.Tensor]:
        """Faces whose normal velocity is the solid's (zero): walls and faces touching solid cells."""
        out = []
        for a in range(self.grid.dim):
            n = self.grid.shape[a]
            closed = torch.ones(self.grid.face_shape(a), dtype=torch.bool, device=self.device)
            inner = self.solid_cells.narrow(a, 0, n - 1) | self.solid_cells.narrow(a, 1, n - 1)
            closed.narrow(a, 1, n - 1).copy_(inner)
            out.append(closed)
        return out

    def near_solids(self, x: torch.Tensor, reach: float) -> torch.Tensor:
        """(N,) bool: the particles x (N, d) m (inside the domain) that may lie within ``reach`` ≥ 0 m of
        the solids, walls included (``Solids.sdf`` < reach); every other one provably does not: the
        solids' field at the centre of its cell exceeds ``reach`` by more than the field's Lipschitz
        bound where it is ≥ 0 (``Solids.lipschitz_outside``) times the cell's half diagonal. One gather
        instead of the CSG at every particle (a sixth of a paper-grid washer sub-step)."""
        g = self.grid
        # plus 1e-3 cells for the rounding of the cells' field
        bound = reach + (self.solids.lipschitz_outside() * 0.5 * math.sqrt(g.dim) + 1e-3) * g.dx
        if self._cell_solids is None:
            self._cell_solids = self.solids.cells_sdf(g, self.device, self.dtype, walls=True)
        return g.cell_values(self._cell_solids, x) < bound

    @property
    def margin(self) -> float:
        """How far particles are kept from solid surfaces (m)."""
        return 0.05 * self.grid.dx


@dataclass
class State:
    """Particles of the liquid: positions x (N, d) m, velocities v (N, d) m/s, time t (s).

    With sources or sinks the particles also carry ids (N,) int64, unique and never reused;
    ``next_id`` is the first id not yet given (sim/sources.py). Without, ``id`` is None.
    """

    x: torch.Tensor
    v: torch.Tensor
    t: float = 0.0
    id: torch.Tensor | None = None
    next_id: int = 0


@dataclass
class StepInfo:
    """Timings (s) and solver figures of one sub-step."""

    dt: float
    projection: Projection
    transfer_s: float = 0.0
    pressure_s: float = 0.0
    advect_s: float = 0.0
    volume_s: float = 0.0         # the volume correction's solve (0 when it is off)
    volume_iterations: int = 0


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def apply_boundaries(model: Model, u: list[torch.Tensor], in_place: bool = False) -> list[torch.Tensor]:
    """Free slip: on closed faces the normal velocity is the boundary's (zero for walls and solids at
    rest, the rigid motion's for moving solids, the inflow for active sources). ``in_place``: written
    into u's tensors (a paper-grid face field is tens of MB)."""
    return _boundaries(u, model.closed_faces, model.face_velocity, in_place)


def _boundaries(u, closed, face_velocity, in_place):
    if face_velocity is None:
        if in_place:
            return [ua.masked_fill_(c, 0.0) for ua, c in zip(u, closed)]
        return [torch.where(c, torch.zeros_like(ua), ua) for ua, c in zip(u, closed)]
    return [torch.where(c, us, ua, out=ua if in_place else None) for ua, c, us in zip(u, closed, face_velocity)]


def gravity_force(state: State, model: Model, u, dt: float) -> list[torch.Tensor]:
    return [torch.full_like(ua, model.params.gravity[a] * dt) for a, ua in enumerate(u)]


def advect(model: Model, u: list[torch.Tensor], x: torch.Tensor, v: torch.Tensor, dt: float,
           u_at_x: torch.Tensor | None = None, shift: torch.Tensor | None = None, origin=None):
    """Move particles through the grid velocity (midpoint rule), keeping them out of solids.

    ``u_at_x``: the grid velocity already interpolated at x (N, d), if known;
    ``shift``: (N, d) m, the volume correction's displacement, added before
    the particles are kept inside the domain and out of solids; ``origin``: u is a
    window's face field (sim/window.py), its first cell the domain's cell ``origin``. v (N, d) is
    changed in place where a particle is pushed out of a solid (:func:`step` passes its own new velocity).
    """
    grid = model.grid
    if u_at_x is None:
        u_at_x = g2p(grid, u, x, origin)
    # fused multiply-adds and in-place clamps: a 751k-particle step spent 12 ms on these N×d passes
    mid = torch.add(x, u_at_x, alpha=0.5 * dt)
    x_new = torch.add(x, g2p(grid, u, mid, origin), alpha=dt)
    if model.params.cfl_exempt:
        _subcycle(model, u, x, u_at_x, x_new, dt, origin)
    if shift is not None:
        x_new += shift
    hi = torch.tensor(grid.size, dtype=x.dtype, device=x.device) - model.margin
    torch.minimum(x_new, hi, out=x_new)
    x_new.clamp_(min=model.margin)
    if not model.solids.shapes:        # the walls alone: the clamp keeps every particle a margin inside them
        return x_new, v
    return model.solids.push_out(x_new, v, x, model.margin, 0.5 * grid.dx,
                                 candidates=model.near_solids(x_new, model.margin), in_place=True)


def _subcycle(model: Model, u: list[torch.Tensor], x: torch.Tensor, u_at_x: torch.Tensor, x_new: torch.Tensor,
              dt: float, origin) -> None:
    """Advect again the particles x (N, d) m whose grid velocity u_at_x (N, d) m/s would carry them more
    than ``cfl`` cells in ``dt`` (with :func:`_speed`'s exemption the sub-step may be longer than the
    fastest particle's ``cfl`` cells): n = 2 … MAX_SUBCYCLES midpoint cycles of dt/n each through the
    same field u, each ending out of the solids at the sub-step's end pose (the model advect is given),
    written into x_new in place. Few particles need them: an exempt particle's own FLIP velocity is
    mostly faster than the grid's at it, which is what advects it. The field is extrapolated
    ``Params.layers()`` faces along each axis past the fluid, so a particle whose later cycles
    reach farther (leaving a liquid's corner diagonally) reads a slower field there and lags: it is
    never carried faster than the flow it left (tests/test_subcycle.py)."""
    grid, p = model.grid, model.params
    n = (u_at_x.abs().amax(1) * (dt / (p.cfl * grid.dx))).ceil_().clamp_(1, MAX_SUBCYCLES)
    for cycles in range(2, MAX_SUBCYCLES + 1):
        at = (n == cycles).nonzero().squeeze(1)
        if not at.numel():
            continue
        h = dt / cycles
        xi, ui = x[at], u_at_x[at]
        vi = torch.zeros_like(xi)                     # the push-out's velocity change is the caller's, at the end
        for c in range(cycles):
            if c:
                ui = g2p(grid, u, xi, origin)
            xe = torch.add(xi, g2p(grid, u, torch.add(xi, ui, alpha=0.5 * h), origin), alpha=h)
            if model.solids.shapes:                   # each cycle out of the solids, as a sub-step's end
                xe, _ = model.solids.push_out(xe, vi, xi, model.margin, 0.5 * grid.dx, in_place=True)
            xi = xe
        x_new[at] = xi


def step(state: State, model: Model, dt: float, forces: Sequence[Force] = ()) -> tuple[State, StepInfo]:
    """Advance the liquid by one sub-step of ``dt`` seconds.

    ``forces`` are hooks added to gravity (guidance plugs in here); each
    returns a face velocity increment for this sub-step, given the state and
    the grid velocity transferred from its particles (before any force).
    The grid side of the step sees the solids at their pose at the sub-step's
    start (``model.at(state.t)``; hooks get that posed model), particles are
    pushed out of them at the pose of its end. It runs on the particles' window
    (sim/window.py) unless a hook cannot take one: the whole grid's answer, bit for bit on the
    compiled CPU path (to float rounding on the eager one).
    """
    end_model = model.at(state.t + dt)
    model = model.at(state.t)
    if model.sources:
        state = emit(model, state)
    p = model.params
    dev = state.x.device
    t0 = time.perf_counter()
    # the grid work runs on the particles' window (sim/window.py), bit for bit the whole grid's, unless a
    # force hook needs the whole grid's fields
    win = None
    if all(getattr(f, "takes_window", False) for f in forces):
        # a hook's alignment (the high-res guide's scale) is also how far its filter reads past a face
        extra = max((getattr(f, "window_align", 0) for f in forces), default=0)
        win = liquid_window(model.grid, state.x, margin_cells(p.layers(), _reach(p)) + extra,
                            math.lcm(ALIGN, extra or 1))
    if win is None:
        grid, origin, box = model.grid, None, None
        solid, closed, face_velocity = model.solid_cells, model.closed_faces, model.face_velocity
    else:
        grid, origin, box = win.local, win.lo, win.cells
        solid, closed, face_velocity = model.crop(win)
    # p2g builds and drops one face stencil at a time: holding all d through the step kept 16 N×3 float32
    # tensors live in 3D (issue 12; the transfer is bit for bit the same, tests/test_sim_bench.py)
    u, wsum = p2g(grid, state.x, state.v, origin=origin)
    u = extrapolate_faces(u, [w > 0 for w in wsum], 2, in_place=True)  # faces next to fluid that no particle reached
    u_old = [ua.clone() for ua in u]
    # every hook sees the velocity transferred from the particles at the sub-step's start, so a hook
    # that compares it with a target at that time is not thrown off by the other forces' increments
    for force in (gravity_force, *forces):
        du = force(state, model, u_old, dt, window=win) if getattr(force, "takes_window", False) \
            else force(state, model, u_old, dt)
        u = [ua + da for ua, da in zip(u, du)]
    u = _boundaries(u, closed, face_velocity, in_place=False)
    phi, weights = particle_levelset(model.grid, state.x, kernel="linear", return_weights=True, box=box)
    # no spurious p = 0 cell inside the liquid or in a wall's corner
    phi = fill_enclosed_air(phi, weights, solid, p.rest_particles_per_cell())
    _sync(dev)
    t1 = time.perf_counter()
    system = PoissonSystem(grid, phi, solid, p.preconditioner)
    u, fluid, proj = project(grid, u, phi, solid, p.pressure_tol, p.pressure_max_iter, p.preconditioner,
                             system=system)
    _sync(dev)
    t2 = time.perf_counter()
    disp, vol_iters = None, 0
    if p.volume_correction:
        # same cells, same matrix: the density solve reuses the pressure's multigrid hierarchy
        err = density_error(density_ratio(weights, p.rest_particles_per_cell()), fluid, solid, p.volume_relax)
        disp, vol_iters = density_displacement(grid, system, err, p.volume_tol, p.volume_max_iter)
    _sync(dev)
    t2b = time.perf_counter()
    # the new velocity and the FLIP change, valid next to fluid, extrapolated as far as particles reach
    # (and the correction's displacement: a particle just outside the fluid cells moves with the surface next
    # to it; left at zero there, the push would end at the first air face and pile particles up beneath it)
    # (each face field a stack written once and then in place: at the paper's grids every copy of the
    # three is hundreds of MB)
    stacks = [torch.stack([ua, ua - uo] + ([disp[a]] if disp is not None else []))
              for a, (ua, uo) in enumerate(zip(u, u_old))]
    fields = extrapolate_faces(stacks, _faces_touching(fluid), p.layers(), in_place=True)
    if disp is not None:                           # never push a particle through a wall or into a solid
        for f, c in zip(fields, closed):
            f[2].masked_fill_(c, 0.0)
    u = _boundaries([f[0] for f in fields], closed, face_velocity, in_place=True)
    # one interpolation of the stacked fields: PIC velocity, FLIP change (and the displacement)
    at_x = g2p(grid, fields, state.x, origin)
    pic, delta = at_x[0], at_x[1]
    shift = cap_shift(at_x[2], p.volume_max_shift * grid.dx) if disp is not None else None
    # the same products and sum as flip·(v + δ) + (1 − flip)·pic, written in place (two N×d temporaries, not four)
    v = torch.add(state.v, delta).mul_(p.flip_ratio).add_(pic * (1 - p.flip_ratio))
    _sync(dev)
    t3 = time.perf_counter()
    x, v = advect(end_model, u, state.x, v, dt, u_at_x=pic, shift=shift, origin=origin)
    if model.sources:
        x, v = carry(model, state.x, x, v, dt)
    _sync(dev)
    t4 = time.perf_counter()
    info = StepInfo(dt, proj, transfer_s=(t1 - t0) + (t3 - t2b), pressure_s=t2 - t1, advect_s=t4 - t3,
                    volume_s=t2b - t2, volume_iterations=vol_iters)
    new = State(x, v, state.t + dt, state.id, state.next_id)
    if model.sinks:
        new = drain(model, new)
    return new, info


def _faces_touching(fluid: torch.Tensor) -> list[torch.Tensor]:
    out = []
    for a in range(fluid.dim()):
        s = list(fluid.shape)
        s[a] += 1
        m = torch.zeros(s, dtype=torch.bool, device=fluid.device)
        n = fluid.shape[a]
        m.narrow(a, 0, n).logical_or_(fluid)
        m.narrow(a, 1, n).logical_or_(fluid)
        out.append(m)
    return out


def _speed(model: Model, state: State) -> float:
    """The fastest thing a sub-step must follow (m/s): the particles, and moving solids and active sources.
    With ``Params.cfl_exempt`` = k the k fastest particles are left out, but the speed is never under
    1/MAX_SUBCYCLES of the fastest (a splash throws a few dozen particles at two or three times the flow's speed, and they
    would set every sub-step: :func:`advect` sub-cycles them). Not finite when any velocity is not."""
    speeds = state.v.abs().amax(1) if state.v.numel() else None
    vmax = float(speeds.max()) if speeds is not None else 0.0
    k = model.params.cfl_exempt
    if k and speeds is not None and speeds.shape[0] > k and math.isfinite(vmax):
        kth = float(torch.topk(speeds, k + 1).values[-1])
        vmax = max(kth, vmax / MAX_SUBCYCLES)
    if model.time_dependent:      # a moving solid or a source's inflow must not cross a cell in a sub-step either
        posed = model.at(state.t)
        vmax = max(vmax, posed.boundary_speed, *(s.speed for s in posed.sources if s.active(state.t)))
    return vmax


#: The most RK2 cycles a sub-step advects an exempt particle in (``Params.cfl_exempt``).
MAX_SUBCYCLES = 3


def _reach(p: Params) -> float:
    """The most cells a particle moves in a sub-step: ``cfl``, or MAX_SUBCYCLES × it for exempt ones."""
    return p.cfl * (MAX_SUBCYCLES if p.cfl_exempt else 1)


def cfl_dt(model: Model, vmax: float, remaining: float) -> float:
    """Largest sub-step that keeps what moves at ``vmax`` (m/s, :func:`_speed`) within ``cfl`` cells,
    not past ``remaining`` (s)."""
    g = math.sqrt(sum(c * c for c in model.params.gravity))
    # gravity can accelerate a resting particle within the step: bound that too
    speed = vmax + math.sqrt(g * model.grid.dx)
    dt = model.params.cfl * model.grid.dx / max(speed, 1e-9)
    if dt >= remaining:
        return remaining
    # split the rest evenly so the last sub-step is not a sliver
    n = math.ceil(remaining / dt)
    return remaining / n


def frame_stats(infos: list, seconds: float, particles: int) -> dict:
    """A frame's record in a sequence manifest's ``stats``: wall seconds, sub-steps, each sub-step's
    pressure CG iterations and the particle count (``infos``: :func:`advance_to`'s per-step list).
    ``seconds`` is the caller's span: ``liquidctl simulate`` counts writing the frame too, an edit's
    re-simulated frames the advance alone (not the ghost forces' targets, made before it)."""
    return {"seconds": seconds, "substeps": len(infos), "pressure_iterations": [s.projection.iterations for s in infos],
            "particles": particles}


def advance_frame(state: State, model: Model, t_end: float, forces: Sequence[Force] = ()) -> tuple[State, dict]:
    """:func:`advance_to` ``t_end`` (s), timed: the state there and its :func:`frame_stats` (the seconds
    of the advance alone), for the frames an edit re-simulates."""
    t0 = time.perf_counter()
    state, infos = advance_to(state, model, t_end, forces)
    return state, frame_stats(infos, time.perf_counter() - t0, int(state.x.shape[0]))


def advance_to(state: State, model: Model, t_end: float, forces: Sequence[Force] = (),
               max_substeps: int = MAX_SUBSTEPS):
    """Sub-step until time ``t_end`` (s). Returns the state and the list of StepInfo.

    The returned state's time is exactly ``t_end``, so a run resumed from a
    saved frame takes the same sub-steps as an uninterrupted one. Raises
    :class:`SimulationError` before a sub-step when the velocity is not
    finite or reaching ``t_end`` would take more than ``max_substeps`` (every
    caller advances one frame at a time).
    """
    infos = []
    span = max(t_end - state.t, 1e-12)
    while state.t < t_end - 1e-9 * span:
        vmax = _speed(model, state)
        if not math.isfinite(vmax):
            raise SimulationError(f"at t = {state.t:.4g} s the liquid's velocity is no longer finite: "
                                  "the simulation became unstable")
        dt = cfl_dt(model, vmax, t_end - state.t)
        need = len(infos) + round((t_end - state.t) / dt)
        if need > max_substeps:
            raise SimulationError(f"at t = {state.t:.4g} s the liquid moves at {vmax:.3g} m/s: reaching "
                                  f"t = {t_end:.4g} s would take {need} sub-steps (at most {max_substeps}); "
                                  "the simulation became unstable")
        state, info = step(state, model, dt, forces)
        infos.append(info)
    return replace(state, t=t_end), infos
