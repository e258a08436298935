"""Guided re-simulation of the edited window (§5.2, eq. 11–15), local by design.

The paper re-simulates frames K − w < j ≤ K under a ghost force
f = f_shape + f_velocity that pulls the liquid toward the blended frames
P̃ʲ of §5.1. Applied as printed, that force acts on the whole main body
and moves liquid the edit never touched: evaluated at cell centres,
−C ∇(φ̃²) is not zero even where the simulated surface already lies on the
target (a surface cell's centre sits about half a cell inside both), and a
target velocity estimated from level-set differences between frames (eq. 13)
lags a fast front, so the velocity term brakes it. On a dam break the far
front ended 6 cells short of the parent's after a 3-cell drag.

Here the guidance is built so that a null edit (targets equal to the
parent's frames) adds nothing, and forces act only where the targets differ
from the parent:

* **Targets per frame.** The blended particles x̃ʲ (N, d) are the parent's
  particles xʲ moved by the blended deformation, Δʲ = x̃ʲ − xʲ (Δ = 0 at the
  window's first frame). Their velocity is the parent's stored velocity plus
  the deformation's rate, ṽʲ = vʲ + (Δʲ − Δʲ⁻¹)·fps: the parent's own
  motion where the target is the parent, the blended deformation's time
  derivative added where it is not. This replaces eq. 12–15's irrotational
  estimate, so vorticity is kept without the P* solve.
* **Support.** w(x) ∈ [0, 1] is 1 within ``margin`` cells of the cells
  holding a particle the blend moved by more than ``moved`` cells (at its
  parent or its target position) and fades to 0 over ``fade`` more cells.
* **Velocity term.** On faces the target liquid covers, the grid velocity
  relaxes toward the target's: u ← u + (1 − e^(−C_velocity·dt))(ū − u),
  with ū the P2G transfer of (x̃, ṽ) interpolated linearly in time between
  the frame targets. Everywhere, not only in the support: where the target
  is the parent this holds the far liquid on the parent's motion (pressure
  spreads any local change through the whole liquid).
* **Shape term (eq. 11).** On the free-surface cells of the simulated main
  body (opening of §4, no forces on splashes), the boundary data are
  −2·C_shape·(φ̃ − φ)·w along n = ∇φ̃/|∇φ̃|: the target's distance measured
  from the simulated surface rather than from the cell centre, so the term
  vanishes when the shapes agree; the gap is clamped to the BAND cells where
  both level sets are distances (past it the pull is the band edge's). The
  magnitude is extended into the body by one Laplace solve (the paper
  extends a potential; the direction is the target's normal field, smooth
  over the few cells of the support), on the support's bounding box only,
  with zero data on the body outside the support. Frames whose support is
  empty skip it.

Time. Force hooks see the grid velocity transferred from the particles at a
sub-step's start (``sim.flip.step``), so the targets are taken at that time:
ū linearly and φ̃ quadratically (through the last three frame targets)
interpolated between frames. Linear φ̃ would be off by a·Δt²/8 for a surface
under constant acceleration, which the stiff spring turns into a force of
the order of gravity.

Coefficients. C_velocity = 20 s⁻¹ is the paper's. C_shape = 8000 s⁻² (φ in
metres; a spring of period 2π/√(2C) ≈ 50 ms, 1.5 frames at 30 fps) instead
of the paper's 500, whose units it does not give: on the dam-break drag of
``bench/locality_bench.py`` (windows 20 and 10) 500 realises 78–81 % of the
designed change (``liquidctl.locality.realised_change``), 4000 93 %, 8000
95–97 %; stiffer gains nothing more. The spring is capped at 1/dt² per
sub-step (2C·dt² ≤ 1), so a long sub-step cannot overshoot.

Measured (``bench/locality_bench.py``, dam3d 32×16×16, 3-cell drag at frame
20): liquid more than 10 cells from the change moves 0.02–0.05 cells from
the parent (4.1 before), the far-wall surge is the parent's (5.9 before);
a null edit with the shape term forced everywhere drifts < 0.1 cells over 10
frames (the force as printed: 2.5 cells over 20).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from sim.flip import Model, State, advance_frame
from sim.grid import shifted
from sim.levelset import band_levelset, opening, particle_levelset, redistance
from sim.pressure import harmonic_extension
from sim.transfer import p2g
from sim.window import liquid_window

from .locality import BAND, _local_mean, interface_cells


def levelset(model: Model, x: torch.Tensor) -> torch.Tensor:
    return band_levelset(model.grid, x, BAND)


def central_gradient(phi: torch.Tensor, dx: float) -> torch.Tensor:
    """(*shape, d) central differences (one-sided at the ends)."""
    return torch.stack(torch.gradient(phi, spacing=dx), dim=-1)


def _dilate(mask: torch.Tensor) -> torch.Tensor:
    """One cell of dilation over the 3^d neighbourhood (d = 2 or 3)."""
    pool = torch.nn.functional.max_pool3d if mask.dim() == 3 else torch.nn.functional.max_pool2d
    return pool(mask[None, None].float(), 3, stride=1, padding=1)[0, 0] > 0


def support_weight(model: Model, points: torch.Tensor, margin: int = 2, fade: int = 2) -> torch.Tensor:
    """Locality weight (grid.shape) around ``points`` (M, d) m: 1 within ``margin`` cells, 0 past margin + fade."""
    grid = model.grid
    # on the cells the points are counted in (a point past a wall in the wall's cell) and margin + fade
    # more around them (the dilations' reach), zero elsewhere: the whole grid's field bit for bit,
    # without its passes over every cell (4 s at the paper's waterfall)
    hi = torch.tensor(grid.shape, device=points.device) - 1
    idx = (points / grid.dx).floor().long().clamp(min=torch.zeros_like(hi), max=hi)
    win = liquid_window(grid, (idx.to(points.dtype) + 0.5) * grid.dx, margin + fade + 1, align=1)
    box = win.cells if win is not None else tuple(slice(0, n) for n in grid.shape)
    mask = torch.zeros(tuple(b.stop - b.start for b in box), dtype=torch.bool, device=points.device)
    if points.shape[0]:
        mask[tuple((idx - torch.tensor([b.start for b in box], device=idx.device)).T)] = True
    w = mask.to(points.dtype)
    for k in range(1, margin + fade + 1):
        mask = _dilate(mask)
        w = torch.maximum(w, mask.to(w.dtype) * min(1.0, (margin + fade - k + 1) / (fade + 1)))
    if win is None:
        return w
    out = torch.zeros(grid.shape, dtype=w.dtype, device=w.device)
    out[box] = w
    return out


def support_box(weight: torch.Tensor, pad: int) -> tuple[slice, ...]:
    """Index of the bounding box of ``weight > 0`` grown by ``pad`` cells (clipped to the grid)."""
    idx = (weight > 0).nonzero()
    lo = (idx.min(0).values - pad).clamp_min(0).tolist()
    hi = (idx.max(0).values + pad + 1).tolist()
    return tuple(slice(a, min(b, n)) for a, b, n in zip(lo, hi, weight.shape))


@dataclass
class Target:
    """One frame's guidance: target level set φ̃ (grid.shape, m), face velocities ū (m/s) and the faces
    the target liquid covers, and the locality weight w (grid.shape, empty support → ``active`` False)."""

    phi: torch.Tensor
    u: list[torch.Tensor]
    covered: list[torch.Tensor]
    weight: torch.Tensor
    active: bool


def make_target(model: Model, x_parent: torch.Tensor, v_parent: torch.Tensor, x_target: torch.Tensor,
                disp_prev: torch.Tensor, fps: float, moved: float = 0.1) -> tuple[Target, torch.Tensor]:
    """The guidance of one blended frame from the parent's particles (x, v) and their blended positions.

    ``disp_prev`` (N, d) m is the blend's displacement one frame earlier, of the same particles (matched
    by id where particles come and go; a NaN row for a particle born in this frame, which then takes
    no deformation rate). Returns the target and this frame's displacement Δ = x̃ − x, the next call's
    ``disp_prev``.
    """
    disp = x_target - x_parent
    disp_prev = torch.where(torch.isnan(disp_prev), disp, disp_prev)
    v_target = v_parent + (disp - disp_prev) * fps
    u, wsum = p2g(model.grid, x_target, v_target)
    sel = disp.norm(dim=1) > moved * model.grid.dx
    weight = support_weight(model, torch.cat([x_parent[sel], x_target[sel]]))
    return Target(levelset(model, x_target), u, [w > 0 for w in wsum], weight, bool(sel.any())), disp


def parent_target(model: Model, x: torch.Tensor, v: torch.Tensor) -> Target:
    """The guidance where the target is the parent's frame itself (the window's first frame)."""
    return make_target(model, x, v, x, torch.zeros_like(x), 1.0)[0]


@dataclass
class GhostForce:
    """The FLIP force hook of one frame interval (t0, t0 + frame_dt], between targets ``prev`` and ``next``."""

    prev: Target
    next: Target
    t0: float
    frame_dt: float
    before: Target | None = None      # the target one frame before ``prev``, if any
    c_shape: float = 8000.0
    c_velocity: float = 20.0
    tol: float = 1e-3
    pad: int = 2
    open_cells: float = 3.0           # the edit's opening radius (§4): the main body the shape term acts on
    body: torch.Tensor | None = None
    support: tuple | None = None      # (the interval's weight (grid.shape), its box), at the first sub-step

    def _blend(self, a: torch.Tensor, b: torch.Tensor, s: float) -> torch.Tensor:
        return a + s * (b - a)

    def target_phi(self, s: float, box) -> torch.Tensor:
        """φ̃ at fraction s of the interval: quadratic through the last three frame targets when the
        one before ``prev`` is known (exact for a surface under constant acceleration: linear
        interpolation is off by a·Δt²/8, which the stiff shape spring would turn into a force of the
        order of gravity), else linear."""
        a, b = self.prev.phi[box], self.next.phi[box]
        if self.before is None:
            return self._blend(a, b, s)
        z = self.before.phi[box]
        # Lagrange basis on nodes −1, 0, 1 at s ∈ [0, 1]
        return z * (s * (s - 1) / 2) + a * (1 - s * s) + b * (s * (s + 1) / 2)

    def box_force(self, state: State, model: Model, s: float, dt: float) -> tuple[torch.Tensor, tuple]:
        """The cell-centred shape force (m/s², eq. 11) on the support's bounding box ``box`` (cell
        slices), zero outside the support: (f (*box's shape, d), box).

        Everything, the particle level set included, runs on that box (plus ``pad`` cells of zero data
        around it): the support is a few cells across, the grid is not.
        """
        grid = model.grid
        h = grid.dx
        if self.support is None:        # the same at every sub-step of the interval
            w_full = torch.maximum(self.prev.weight, self.next.weight)
            self.support = (w_full, support_box(w_full, self.pad))
        w_full, box = self.support
        # only particles within the level set kernel's reach (1.5 cells) of the box shape it there
        lo = torch.tensor([b.start - 2 for b in box], dtype=state.x.dtype, device=state.x.device) * h
        hi = torch.tensor([b.stop + 2 for b in box], dtype=state.x.dtype, device=state.x.device) * h
        near = ((state.x >= lo) & (state.x <= hi)).all(1)
        phi = redistance(particle_levelset(grid, state.x[near], box=box), h, BAND)
        if self.body is None:       # main body (no forces on splashes), once per frame: it moves < a cell
            self.body = (opening(phi, h, self.open_cells) if self.open_cells > 0 else phi) < 0
        phi_t = self.target_phi(s, box)
        w, solid = w_full[box], model.solid_cells[box]
        fluid = (phi < 0) & ~solid & self.body
        surface = fluid & ~torch.stack([shifted(fluid, a, k, fill=True) for a in range(grid.dim)
                                        for k in (-1, 1)]).all(0)
        n = central_gradient(phi_t, h)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        # the spring 2·C_shape is stiff: cap its pull at what closes the gap within the sub-step, so a
        # long sub-step (slow liquid, coarse grid) cannot overshoot (explicit stability: 2C·dt² ≤ 1)
        k = min(2 * self.c_shape, 1 / (dt * dt))
        # known: the surface data, and zero on the body outside the support (so every unknown region
        # reaches Dirichlet data and the solve stays local and non-singular). The magnitude is
        # extended, along the target's normal field (smooth within the few cells of the support):
        # one solve instead of one per component.
        # the gap is known within the band only: a simulated surface more than BAND cells from the target's
        # reads φ̃ = ±FAR cells there, which pulled with ±1000 cells at the washer's full grid (4 cm of
        # band, 18 cm of designed splash: the keyframe's liquid came out at up to 74 m/s); past the band
        # the spring pulls as at its edge
        gap = (phi_t - phi).clamp(-BAND * h, BAND * h)
        mag, _ = harmonic_extension(-k * gap * w, surface | (fluid & (w == 0)), fluid, solid, tol=self.tol)
        return (mag * w)[..., None] * n, box

    #: sim.flip.step may hand this hook a window's fields (``window=``) instead of the whole grid's
    takes_window = True

    def __call__(self, state: State, model: Model, u, dt: float, window=None):
        """Face velocity increments (m/s) on u's faces: the whole grid's, or ``window``'s (sim/window.py)."""
        s = min(1.0, max(0.0, (state.t - self.t0) / self.frame_dt))     # u is the sub-step's start velocity
        relax = 1 - math.exp(-self.c_velocity * dt)
        out = []
        for a, ua in enumerate(u):
            faces = window.faces(a) if window is not None else (slice(None),) * ua.dim()
            target = self._blend(self.prev.u[a][faces], self.next.u[a][faces], s)
            covered = self.prev.covered[a][faces] & self.next.covered[a][faces]
            out.append(torch.where(covered, relax * (target - ua), torch.zeros_like(ua)))
        if self.prev.active or self.next.active:
            f, box = self.box_force(state, model, s, dt)
            add_face_means(out, f, box, dt, model.grid.shape, window.lo if window is not None else None)
        return out


def add_face_means(out: list[torch.Tensor], f: torch.Tensor, box: tuple, scale: float, shape, origin=None):
    """out[a] += scale · the mean of the cell force f[..., a] on either side of each face inside the
    domain: f (*box's shape, d) on the cells ``box`` (slices) of a grid of ``shape`` cells, zero off
    the box; ``out`` face fields on the whole grid or, with ``origin``, on a window whose first cell
    is the domain's cell ``origin`` (the faces off it are left out)."""
    d = len(shape)
    origin = origin or (0,) * d
    for a in range(d):
        fa = torch.nn.functional.pad(f[..., a].movedim(a, -1), (1, 1)).movedim(-1, a)    # zero on either side
        m = fa.shape[a] - 1
        means = scale * (fa.narrow(a, 0, m) + fa.narrow(a, 1, m)) / 2     # faces box[a].start … box[a].stop
        src, dst = [], []
        for b in range(d):
            first = box[b].start
            lo, hi = (max(first, 1), min(box[b].stop, shape[a] - 1) + 1) if b == a else (first, box[b].stop)
            lo, hi = max(lo, origin[b]), min(hi, origin[b] + out[a].shape[b])
            src.append(slice(lo - first, hi - first))
            dst.append(slice(lo - origin[b], hi - origin[b]))
        if all(sl.stop > sl.start for sl in dst):
            out[a][tuple(dst)] += means[tuple(src)]


def match_by_id(ids_prev: torch.Tensor, values: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
    """``values`` (M, k) of particles ``ids_prev`` (M,) for the particles ``ids`` (N,): (N, k), NaN rows
    for ids not in ``ids_prev`` (born since)."""
    order = torch.argsort(ids_prev)
    sorted_ids = ids_prev[order]
    pos = torch.searchsorted(sorted_ids, ids).clamp_max(max(len(sorted_ids) - 1, 0))
    out = torch.full((ids.shape[0], values.shape[1]), float("nan"), dtype=values.dtype, device=values.device)
    if len(sorted_ids):
        found = sorted_ids[pos] == ids
        out[found] = values[order[pos[found]]]
    return out


def resimulate_window(model: Model, read_parent, targets: dict, start: int, K: int, fps: float,
                      write=None, progress=None, moved: float = 0.1, open_cells: float = 3.0,
                      read_ids=None, written=None) -> State:
    """Re-simulate frames start < j ≤ K under the ghost forces toward ``targets[j]`` (N, d) m.

    ``read_parent(j) -> (x, v)`` gives the input sequence's frame j; the run
    starts from its frame ``start`` exactly (FLIP state = the stored x, v).
    ``write(j, state, stats)`` receives each guided frame and its :func:`sim.flip.frame_stats`; ``moved``
    (cells) and ``open_cells`` as in
    :func:`make_target` and :class:`GhostForce`. Returns the state at K.

    ``read_ids(j) -> (id (N,) int64 or None, next_id)``: the parent's particle ids, for a sequence with
    sources or sinks. The run then carries them (so its sources go on numbering after the parent's
    frame ``start``), and the blend's displacement of one frame is matched to the next by id. The
    model's solids move and its sources and sinks run as the scene says (``sim.flip.step``).

    ``written(j, t) -> State | None``: frame j (at t s) as an interrupted run of the same window wrote it,
    or None: such frames' targets are built again (each frame's guidance takes the one before it) and
    their simulation is skipped (``progress("kept", j)``), so a resumed window gives the frames of one
    never interrupted.
    """
    x0, v0 = read_parent(start)
    ids, next_id = read_ids(start) if read_ids is not None else (None, 0)
    state = State(x0, v0, start / fps, ids, next_id)
    before, prev, disp = None, parent_target(model, x0, v0), torch.zeros_like(x0)
    for j in range(start + 1, K + 1):
        xp, vp = read_parent(j)
        if ids is not None:
            ids_j = read_ids(j)[0]
            disp = match_by_id(ids, disp, ids_j)
            ids = ids_j
        target, disp = make_target(model, xp, vp, targets[j], disp, fps, moved)
        kept = written(j, j / fps) if written is not None else None
        if kept is not None:
            state = kept
        else:
            force = GhostForce(prev, target, (j - 1) / fps, 1.0 / fps, before=before, open_cells=open_cells)
            state, stats = advance_frame(state, model, j / fps, forces=[force])
            if write:
                write(j, state, stats)
        before, prev = prev, target
        if progress:
            progress("guided" if kept is None else "kept", j)
    return state


# --- Restore after the keyframe (issue 13 §1) -------------------------------------------------------------
#
# Over frames K+1 … K+r the re-simulated liquid is pulled back toward the frames it had before the edit
# (the "parent" here: the sequence the edit was applied to) by the same two terms as above, with the
# parent's frame j as the target of frame j and both coefficients scaled by a smoothstep ramp
# λ = F((j − K)/r) (F of §5.1 with end slope 0): the edit's own motion plays out over the first frames and
# the pull is full by K + r. The shape term's support is where the two surfaces differ.
#
# Splice rule. At each restored frame j the re-simulated state is compared with the parent's frame j
# (restore_distance): the largest offset between the two surfaces near them (|φ − φ_parent| averaged over
# the 3^d cells around each cell, which takes out the level sets' particle noise) and the RMS difference of
# their grid velocities on the faces both cover, as the distance it moves the liquid in one frame. When
# the offset is at most RESTORE_TOL cells and the velocity difference at most RESTORE_VELOCITY_TOL cells
# per frame (and the same particles are alive: the same count, and with ids the same ids, the run having
# numbered no more of them than the parent, so no id is reused after the splice), frame j and every frame
# after it are the parent's own frames. Why that is safe: from j on the output is a complete simulation
# (the parent's), so nothing after j is stale or unphysical; the only artefact is the jump at j, which
# moves no part of the surface by more than the tolerance and changes the motion by less than a tenth of
# a cell a frame. Without a splice by K + r the run goes on unguided to the end, as without restore, and
# the report says so (``splice`` None). Splashes count: a droplet the parent does not have keeps the
# offset large, so a splashy edit may not splice (the restore still pulls the main body back).

RESTORE_TOL = 0.5            # cells: the largest surface offset (3^d-averaged) the splice may jump
RESTORE_VELOCITY_TOL = 0.1   # cells per frame: the RMS velocity difference it may jump
C_RESTORE = 2000.0           # s⁻², the restore's shape spring at full strength (critically damped)


def restore_strength(j: int, K: int, r: int) -> float:
    """Ramp λ ∈ (0, 1] of restored frame K < j ≤ K + r: smoothstep F((j − K)/r), 1 at and past K + r."""
    from .propagate import fade

    return fade(min(1.0, (j - K) / r), 0.0)


def surface_offset(phi_a: torch.Tensor, phi_b: torch.Tensor, h: float) -> torch.Tensor:
    """|φ_a − φ_b| averaged over the 3^d cells around each cell (grid.shape, m): how far apart the two
    surfaces are near a cell, 0 where they agree (unlike |φ_b| on A's interface cells, which is about a
    third of a cell for identical surfaces, since cell centres do not lie on the surface). The average
    takes out most of the ±0.15-cell noise between level sets of different particle sets. Both level
    sets are clipped to a band of ±3 cells first: past it a particle level set holds no distance (its
    far value), and a surface farther than that from the other is simply far."""
    band = 3 * h
    return _local_mean(phi_a.clamp(-band, band) - phi_b.clamp(-band, band)).abs()


def near_surfaces(phi_a: torch.Tensor, phi_b: torch.Tensor, h: float) -> torch.Tensor:
    """Cells within half a cell diagonal of either zero level set (grid.shape, bool)."""
    return interface_cells(phi_a, h) | interface_cells(phi_b, h)


def difference_support(model: Model, phi_a: torch.Tensor, phi_b: torch.Tensor, moved: float = 0.25) -> torch.Tensor:
    """Locality weight (grid.shape) around the cells near either surface where the two surfaces are more
    than ``moved`` cells apart (:func:`surface_offset`): where the restore's shape term has work to do."""
    h = model.grid.dx
    cells = (near_surfaces(phi_a, phi_b, h) & (surface_offset(phi_a, phi_b, h) > moved * h)).nonzero()
    return support_weight(model, (cells.to(phi_a.dtype) + 0.5) * h)


def restore_distance(model: Model, state: State, phi_parent: torch.Tensor, x_parent: torch.Tensor,
                     v_parent: torch.Tensor, fps: float) -> dict:
    """How far ``state`` is from the parent's frame (x, v) and its level set φ (grid.shape, m).

    ``surface_max`` / ``surface_mean``: the largest / mean :func:`surface_offset` over the cells near
    either surface, cells; ``velocity_rms``: the RMS magnitude of the difference of the two grid
    velocities (P2G; each component's mean square on the faces both cover, summed), as the distance it
    moves the liquid in one frame (cells per frame).
    ``surface_max`` and ``velocity_rms`` are the splice rule's measures.
    """
    h = model.grid.dx
    phi = levelset(model, state.x)
    near = near_surfaces(phi, phi_parent, h)
    off = surface_offset(phi, phi_parent, h)[near] / h
    ua, wa = p2g(model.grid, state.x, state.v)
    ub, wb = p2g(model.grid, x_parent, v_parent)
    msq = 0.0               # mean square of each component's difference, summed: |Δu|² on average
    for a, b, ma, mb in zip(ua, ub, wa, wb):
        both = (ma > 0) & (mb > 0)
        msq += float(((a - b)[both] ** 2).mean()) if bool(both.any()) else 0.0
    return {"surface_max": float(off.max()) if off.numel() else 0.0,
            "surface_mean": float(off.mean()) if off.numel() else 0.0,
            "velocity_rms": math.sqrt(msq) / (h * fps)}


def _same_particles(state: State, ids_parent, next_id_parent: int) -> bool:
    if ids_parent is None:
        return state.id is None
    if state.id is None or state.id.shape != ids_parent.shape:
        return False
    return bool((torch.sort(state.id).values == torch.sort(ids_parent).values).all()) and state.next_id <= next_id_parent


def restore_window(model: Model, state: State, read_parent, K: int, r: int, last: int, fps: float,
                   parent_K: tuple, write=None, progress=None, moved: float = 0.25, open_cells: float = 3.0,
                   read_ids=None, tol: float = RESTORE_TOL, vtol: float = RESTORE_VELOCITY_TOL,
                   splice: bool = True, c_restore: float = C_RESTORE):
    """Re-simulate frames K < j ≤ min(K + r, last) from ``state`` (the edited run at K) under ghost forces
    toward the parent's frames, splicing back into the parent at the first frame within ``tol``.

    ``read_parent(j) -> (x, v)`` gives the parent's frame j (read before ``write(j, state, stats)`` replaces it);
    ``parent_K`` is its frame K (x, v) as it was before the edit. ``read_ids(j)`` as in
    :func:`resimulate_window`. With ``splice`` False the whole window is re-simulated (for measuring).
    Returns (state at the last re-simulated frame, report): ``splice`` (the first frame that is the
    parent's again, or None), and per frame the ramp and the two distances of :func:`restore_distance`.
    """
    from dataclasses import replace

    prev = parent_target(model, *parent_K)
    before = None
    rep = {"frames": r, "tolerance_cells": tol, "velocity_tolerance_cells_per_frame": vtol, "splice": None,
           "strength": [], "surface_max": [], "surface_mean": [], "velocity_rms": []}
    for j in range(K + 1, min(K + r, last) + 1):
        xp, vp = read_parent(j)
        nxt = parent_target(model, xp, vp)
        # the shape term acts where the liquid (at the interval's start) differs from the parent's target
        w = difference_support(model, levelset(model, state.x), prev.phi, moved)
        active = bool((w > 0).any())
        lam = restore_strength(j, K, r)
        c_shape = c_restore * lam
        force = GhostForce(replace(prev, weight=w, active=active), replace(nxt, weight=w, active=active),
                           (j - 1) / fps, 1.0 / fps, before=before, c_shape=c_shape,
                           c_velocity=2 * math.sqrt(2 * c_shape), open_cells=open_cells)
        state, stats = advance_frame(state, model, j / fps, forces=[force])
        dist = restore_distance(model, state, nxt.phi, xp, vp, fps)
        rep["strength"].append(lam)
        for key, value in dist.items():
            rep[key].append(value)
        ids_p, next_p = read_ids(j) if read_ids is not None else (None, 0)
        if (splice and dist["surface_max"] <= tol and dist["velocity_rms"] <= vtol and state.x.shape[0] == xp.shape[0]
                and _same_particles(state, ids_p, next_p)):
            rep["splice"] = j
            break
        if write:
            write(j, state, stats)
        if progress:
            progress("restore", j)
        before, prev = prev, nxt
    return state, rep
