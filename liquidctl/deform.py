"""The deformation operator D of §4.2 and its inverse, in grid units (cells).

D advects along the steady field V for unit fictitious time; D⁻¹ is N_A
forward-Euler steps along −V (what the objective evaluates, on the few
control particles), and the post-warp applies D to every particle of the
frame with more, smaller (RK4) steps.
"""
from __future__ import annotations

from collections import OrderedDict

import torch

from sim import native
from sim.grid import Grid, curl_to_faces, flat_index
from sim.solids import Solids
from sim.transfer import face_offset, g2p, interpolate

from .basis import BasisField


def _advect_back(velocity, theta: torch.Tensor, L: torch.Tensor, n_a: int) -> torch.Tensor:
    """N_A forward-Euler steps of L (P, d) cells along −V (``velocity(y, θ)``), no Jacobian."""
    tau, y = 1.0 / n_a, L
    for _ in range(n_a):
        y = y - tau * velocity(y, theta)
    return y


def pull_back(field: BasisField, theta: torch.Tensor, L: torch.Tensor, n_a: int, with_jacobian: bool = True):
    """D⁻¹(L) = Adv^{N_A}(L, −V): L (P, d) cells → y (P, d) and ∂y/∂θ (P, d, N·k).

    The Jacobian is propagated forward with the steps (tangent-linear):
    Y ← Y − τ (∂V/∂x · Y + ∂V/∂θ), τ = 1/N_A.
    """
    if not with_jacobian:
        return _advect_back(field.velocity, theta, L, n_a), None
    tau = 1.0 / n_a
    y = L
    P, d = L.shape
    N, k = theta.shape
    # Y in the layout of BasisField.jet_blocks, (d, k, N, P): points last, so the per-point
    # 3×3 product Jx Y is d² contiguous multiply-adds instead of P tiny matrix products
    Y = torch.zeros(d, k, N, P, dtype=L.dtype, device=L.device)
    for _ in range(n_a):
        V, Jx, Jp = field.jet_blocks(y, theta)
        step = Jp
        for i in range(d):
            for m in range(d):
                step[i].addcmul_(Jx[i, m], Y[m])
        Y = Y.add_(step, alpha=-tau)
        y = y - tau * V
    return y, Y.permute(3, 0, 2, 1).reshape(P, d, N * k)


def pull_back_reference(field: BasisField, theta: torch.Tensor, L: torch.Tensor, n_a: int, with_jacobian: bool = True):
    """:func:`pull_back` as it was before issue 12: :meth:`BasisField.jet_reference`, dense
    (P, d, N·k) tangents and the ramped velocity everywhere (what the tests compare the solver's
    path with, and ``bench/edit_bench.py`` times as its reference)."""
    if not with_jacobian:
        return _advect_back(field.velocity_reference, theta, L, n_a), None
    tau = 1.0 / n_a
    y = L
    P, d = L.shape
    Y = torch.zeros(P, d, theta.numel(), dtype=L.dtype, device=L.device)
    for _ in range(n_a):
        V, Jx, Jp = field.jet_reference(y, theta)
        Y = Y - tau * (Jx @ Y + Jp.reshape(P, d, -1))
        y = y - tau * V
    return y, Y


def grid_velocity(field: BasisField, theta: torch.Tensor, grid: Grid, chunk: int = 65536) -> list[torch.Tensor]:
    """V discretised on the MAC grid (Algorithm 1, "Discretize V on the grid"): faces, cells per unit time.

    H_R is sampled at the grid nodes (3D: averaged onto the edges) and its
    discrete curl taken onto the faces (:func:`sim.grid.curl_to_faces`), so
    the face field is divergence-free to round-off and has no flux through
    the domain walls (tangential H_R vanishes there). The ramp matrices of
    the nodes near solids depend on the solids and the grid only, so they are
    kept from one call to the next (:func:`node_ramp`).
    """
    d = grid.dim
    nodes = _nodes(grid, theta.dtype, theta.device)
    H = torch.cat([field.potential_sum(nodes[i:i + chunk], theta) for i in range(0, nodes.shape[0], chunk)])
    near, M = node_ramp(field, grid, theta.dtype, theta.device, chunk)
    if near.numel():
        H[near] = (M @ H[near][:, :, None])[..., 0]
    H = H.view(*[n + 1 for n in grid.shape], field.c)
    if d == 2:
        return curl_to_faces(H[..., 0], 1.0)
    edges = [(H[1:, :, :, 0] + H[:-1, :, :, 0]) / 2, (H[:, 1:, :, 1] + H[:, :-1, :, 1]) / 2,
             (H[:, :, 1:, 2] + H[:, :, :-1, 2]) / 2]
    return curl_to_faces(edges, 1.0)


def _nodes(grid: Grid, dtype: torch.dtype, device) -> torch.Tensor:
    """The grid's nodes ((n + 1)^d, d) in cells, first axis slowest."""
    axes = [torch.arange(n + 1, dtype=dtype, device=device) for n in grid.shape]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, grid.dim)


#: the most matrix entries (nodes × c²) one entry of :func:`node_ramp`'s cache holds (16 Mi: 128 MB in
#: float64); above it the matrices are computed for each call, as without the cache
NODE_RAMP_MAX = 1 << 24
#: how many (solids, grid, dtype) entries the cache keeps, the most recently used
NODE_RAMP_KEEP = 4
_NODE_RAMPS: OrderedDict = OrderedDict()


def node_ramp(field: BasisField, grid: Grid, dtype: torch.dtype, device, chunk: int = 65536):
    """The grid nodes where the ramp of eq. 4 acts, (Q,) flat indices, and its matrices M (Q, c, c).

    They depend on the solids at their pose and the grid only, so they are kept (the
    :data:`NODE_RAMP_KEEP` most recent) per solids, pose, grid, ramp width, chunk and dtype: every
    solve, preview, blend-window frame and whole-frame warp of a keyframe after the first skips the
    CSG distances of the nodes near solids (a third of a grid_velocity). Sequences of one scene
    share an entry (the key is the solids' description, not the object). The values are those
    computed chunk by chunk without the cache, bit for bit."""
    s = field.solids
    key = (repr((s.shapes, s.size, s.alpha, s.motions, s.t)), tuple(grid.shape), float(grid.dx), float(field.h),
           float(field.epsilon), chunk, dtype, str(device))
    hit = _NODE_RAMPS.get(key)
    if hit is not None:
        _NODE_RAMPS.move_to_end(key)
        return hit
    nodes = _nodes(grid, dtype, device)
    near, M = [], []
    for i in range(0, nodes.shape[0], chunk):
        y = nodes[i:i + chunk]
        idx = field.near_solid(y).nonzero().squeeze(1)
        near.append(idx + i)
        M.append(field.ramp_matrix(y[idx]))
    out = (torch.cat(near), torch.cat(M))
    if out[1].numel() <= NODE_RAMP_MAX:
        _NODE_RAMPS[key] = out
        while len(_NODE_RAMPS) > NODE_RAMP_KEEP:
            _NODE_RAMPS.popitem(last=False)
    return out


#: Interpolation error (cells) up to which a particle takes its displacement from the node map:
#: below the 10-step RK4's own error on strongly sheared particles (~2e-2 cells against 80 steps).
MAP_TOL = 2e-3


def post_warp(field: BasisField, theta: torch.Tensor, x: torch.Tensor, steps: int, grid: Grid,
              solids: Solids | None = None, fraction: float = 1.0, map_tol: float = MAP_TOL,
              exact: bool = True, u: list[torch.Tensor] | None = None) -> torch.Tensor:
    """D(x) for particles x (N, d) metres: RK4 along the grid-discretised V for ``fraction`` of unit time.

    ``fraction`` < 1 is the attenuated warp of §5.1. V is evaluated once on
    the grid (:func:`grid_velocity`); a frame with many particles per grid
    node is warped through the node map of :func:`map_warp` (RK4 on the
    nodes, interpolated at the particles, exact RK4 where the map is not
    accurate to ``map_tol`` cells), a small one by RK4 of every particle.
    With ``solids``, any particle the discrete warp left inside a solid
    returns to where it started (V is tangent to solids, so this only
    catches discretisation error). ``exact``: see :func:`warp_velocity`; ``u``: its result, when the
    caller has it already.
    """
    if u is None:
        u = warp_velocity(field, theta, grid, x.dtype, exact)
    y = map_warp(u, x, steps, grid, fraction, map_tol)
    if solids is not None and y.shape[0]:
        y = torch.where((solids.sdf(y) < 0)[:, None], x, y)
    return y


def _pool(x: torch.Tensor, kernel: int, padding: int) -> torch.Tensor:
    """Max over a kernel^d window (stride 1) of a d-dimensional float tensor, ``padding`` samples of
    −inf on each side (``max_pool3d``'s result, exactly). Separable, one axis at a time: torch's CPU
    max_pool3d took 10–17 ms on the 67³ node lattice, a quarter of the whole-frame warp."""
    for a in range(x.dim()):
        if padding:
            side = list(x.shape)
            side[a] = padding
            pad = x.new_full(side, float("-inf"))
            x = torch.cat([pad, x, pad], a)
        n = x.shape[a] - kernel + 1
        out = x.narrow(a, 0, n)
        for k in range(1, kernel):
            out = torch.maximum(out, x.narrow(a, k, n))
        x = out
    return x


def _lattice(n: int, stride: int, dtype, device) -> torch.Tensor:
    """The map's node coordinates (cells) along an axis of n cells: the walls, the planes half a
    cell inside them, and every ``stride``-th grid node between (and n − 1): at stride 1, 0, ½, 1,
    2, …, n − 1, n − ½, n.

    The MAC interpolant of V is clamped at the walls, so its tangential components kink on the
    planes half a cell inside them; nodes on those planes keep the kinks on lattice planes, where
    multilinear interpolation follows them, so the wall cells' particles can use the map.
    """
    inner = list(range(1, n, stride))
    if inner[-1] != n - 1:
        inner.append(n - 1)
    return torch.tensor([0.0, 0.5] + inner + [n - 0.5, float(n)], dtype=dtype, device=device)


def _fine_position(c: torch.Tensor, n: int) -> torch.Tensor:
    """Positions c (cells) along an axis of n cells → fractional indices into the stride-1 :func:`_lattice`."""
    c = c.clamp(0, n)
    return c + 1 + (c - 1).clamp(max=0) + (c - (n - 1)).clamp(min=0)


def _fractional_index(q: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Positions q (P,) cells → fractional indices into the increasing coordinates c (K,), in [0, K − 1]."""
    q = q.clamp(float(c[0]), float(c[-1]))
    i = (torch.searchsorted(c, q, right=True) - 1).clamp(0, c.shape[0] - 2)
    return i + (q - c[i]) * (1 / (c[1:] - c[:-1]))[i]


def _interval_bound(D: torch.Tensor, coords: torch.Tensor, axis: int) -> torch.Tensor:
    """Per node, a bound (cells) on the error of linear interpolation of D (d, *nodes) along ``axis``
    over the intervals beside the node: max(L_l, L_r)² / 8 · |f''| with f'' the second divided
    difference of the three nodes at ``coords`` (uniform spacing 1: |Δ²D| / 8). 0 at the two end
    nodes: their one interval is covered by its other end's stencil."""
    L = coords[1:] - coords[:-1]
    left, right = L[:-1], L[1:]
    shape = [1] * (D.dim() - 1)
    shape[axis] = -1
    wl, wr = (2 / (left * (left + right))).view(shape), (2 / (right * (left + right))).view(shape)
    k = D.shape[axis + 1] - 2
    l, c, r = (D.narrow(axis + 1, i, k) for i in range(3))
    inner = (wl * l + wr * r - (wl + wr) * c).abs().amax(0) * (torch.maximum(left, right) ** 2 / 8).view(shape)
    end = torch.zeros_like(inner.narrow(axis, 0, 1))
    return torch.cat([end, inner, end], axis)


#: the map's lattice strides, coarsest first (:func:`map_warp`)
MAP_STRIDES = (4, 2, 1)


def map_warp(u: list[torch.Tensor], x: torch.Tensor, steps: int, grid: Grid, fraction: float = 1.0,
             tol: float = MAP_TOL, strides: tuple[int, ...] = MAP_STRIDES) -> torch.Tensor:
    """The warp of particles x (N, d) m through the flow map of V sampled on a lattice of nodes.

    V is steady, so its unit-time flow map D is a fixed function of position:
    RK4 (:func:`integrate`) of the nodes around the occupied cells gives D
    there, and multilinear interpolation of the node displacement gives every
    particle's — a few integrations per node instead of one per particle (a
    3D frame holds ~8 particles per cell). Where the liquid is strongly
    sheared, D bends within a cell and interpolation is not accurate, so its
    error is bounded per particle from the nodes' second divided differences,
    Σ_a t_a(1 − t_a)/2 · L_a² max|∂²_a D| (cells; t_a: the particle's place in
    its cell of sides L_a, the max over the cell's corners,
    :func:`_interval_bound`).
    The lattice (:func:`_lattice`) is refined where needed: each of
    ``strides``, coarsest first, integrates only the nodes around the
    particles the coarser ones left (reusing those it shares with them) and
    maps the particles of its cells within ``tol`` (at a coarse stride only
    where V itself is interpolated by its nodes to within ``tol`` around the
    cell, :func:`_coarse_flow_ok`: a feature narrower than the stride can hide
    between them); those of cells above ``tol`` at stride 1 are integrated
    directly. Frames with fewer particles
    than three times the stride-1 node count are all integrated directly (the
    map would cost more than it saves). On CPU tensors the per-particle steps
    (cells and places in a lattice, bound, take, interpolation) and RK4 run in
    the compiled kernels (:mod:`sim.native`); the torch code below is their
    reference and the CUDA path.
    """
    d, h = grid.dim, grid.dx
    n = list(grid.shape)
    if min(n) < 2:
        return integrate(u, x, steps, grid, fraction)
    fast = native.usable(x, *u) and d in (2, 3)
    x = x.contiguous()
    fine_coords = [_lattice(k, 1, x.dtype, x.device) for k in n]
    fine_cells = [k + 2 for k in n]
    if fast:
        fine_si, fine_flat = native.lattice_index(x, None, fine_coords, h)
    else:
        fine_si = torch.stack([_fine_position(x[:, a] / h, n[a]) for a in range(d)], 1)   # (N, d)
        fine_flat = flat_index(_cell_of(fine_si, fine_cells), fine_cells)
    # the nodes around the occupied cells are at least as many as those cells (each cell's lowest
    # corner is its own), so counting the cells first settles a small set (a preview) without the
    # node set's max-pools over the whole lattice; the decision is the same
    occupied = _occupied(fine_flat, fine_cells)
    if 3 * int(occupied.sum()) > x.shape[0] or 3 * int(_ring(occupied).sum()) > x.shape[0]:
        return integrate(u, x, steps, grid, fraction)
    shape = [c + 1 for c in fine_cells]
    # V at every stride-1 node (cells per unit time): a coarse stride's nodes may all lie outside a
    # flow feature narrower than the stride, so its D would look smooth there; V is known everywhere
    nodes = torch.stack(torch.meshgrid(*fine_coords, indexing="ij"), -1).reshape(-1, d)
    V = (g2p(grid, u, nodes * h) / h).T.reshape([d] + shape)
    D = torch.zeros([d] + shape, dtype=x.dtype, device=x.device)       # stride-1 lattice, cells
    have = torch.zeros(shape, dtype=torch.bool, device=x.device)
    inf = torch.tensor(float("inf"), dtype=x.dtype, device=x.device)
    y = x.clone()
    left = torch.arange(x.shape[0], device=x.device)                  # the particles not mapped yet
    for stride in strides:
        if not left.numel():
            break
        cs = [_lattice(k, stride, x.dtype, x.device) for k in n]
        cells = [c.shape[0] - 1 for c in cs]
        if fast:
            si, flat = (fine_si[left], fine_flat[left]) if stride == 1 else native.lattice_index(x, left, cs, h)
        else:
            si = fine_si[left] if stride == 1 else torch.stack(
                [_fractional_index(x[left, a] / h, cs[a]) for a in range(d)], 1)
            cell = _cell_of(si, cells)
            flat = flat_index(cell, cells)
        ix = tuple(_fine_position(cs[a], n[a]).round().long().view([-1 if b == a else 1 for b in range(d)])
                   for a in range(d))
        new = _ring(_occupied(flat, cells)) & ~have[ix]
        idx = new.nonzero()
        if idx.shape[0]:
            p = torch.stack([cs[a][idx[:, a]] for a in range(d)], 1) * h
            at = tuple(ix[a].reshape(-1)[idx[:, a]] for a in range(d))
            D[(slice(None),) + at] = ((integrate(u, p, steps, grid, fraction) - p) / h).T
            have[at] = True
        Dc, seen_c = D[(slice(None),) + ix], have[ix]
        worst = []
        for a in range(d):
            # no bound where a node's three-node stencil was not all integrated (the ring's outer nodes)
            k = seen_c.shape[a] - 2
            seen = seen_c.narrow(a, 0, k) & seen_c.narrow(a, 1, k) & seen_c.narrow(a, 2, k)
            edge = torch.ones_like(seen.narrow(a, 0, 1))
            seen = torch.cat([edge, seen, edge], a)
            worst.append(_pool(torch.where(seen, _interval_bound(Dc, cs[a], a), inf), 2, 0).reshape(-1))
        ok = None
        if stride > 1:
            ok = _coarse_flow_ok(V, Dc, fine_coords, cs, ix, cells, stride, tol / max(fraction, 1e-12)).reshape(-1)
        if fast:
            left = native.map_take(x, y, left, si, flat, h, worst, ok, Dc, tol)
            continue
        # linear interpolation at t errs by t(1 − t)/2 · L²|f''|: 4t(1 − t) of the interval's worst
        t = si - cell                                                   # (P, d) position in the cell
        bound = torch.zeros(left.shape, dtype=x.dtype, device=x.device)
        for a in range(d):
            bound = bound + 4 * t[:, a] * (1 - t[:, a]) * worst[a][flat]
        take = bound <= tol                                             # inf · 0 is NaN: not taken
        if ok is not None:
            take &= ok[flat]
        if bool(take.any()):
            rows = left[take]
            y[rows] = x[rows] + interpolate(Dc, si[take], 1.0, [0.0] * d).T * h
            left = left[~take]
    if left.numel():
        y[left] = integrate(u, x[left], steps, grid, fraction)
    return y


def _cell_of(si: torch.Tensor, cells: list[int]) -> torch.Tensor:
    """Fractional lattice indices si (P, d) → their cells (P, d) int64 in a lattice of ``cells`` cells per axis."""
    return torch.minimum(si.floor().long(), torch.tensor(cells, device=si.device) - 1)


def _coarse_flow_ok(V: torch.Tensor, Dc: torch.Tensor, fine_coords: list, cs: list, ix: tuple, cells: list,
                    stride: int, vtol: float) -> torch.Tensor:
    """Per cell of a coarse lattice (``cells`` bool): whether its flow is seen by its nodes, so the
    coarse map's own bound holds there. V (d, *fine nodes, cells per unit time) must differ from its
    multilinear interpolant through the coarse nodes by at most ``vtol`` at every stride-1 node of
    the cell and of its neighbours (where its particles can go while they move at most ``stride``
    cells, the other condition: the corners' displacement Dc)."""
    d = V.shape[0]
    Vc = V[(slice(None),) + ix]
    at = torch.stack(torch.meshgrid(*[_fractional_index(fine_coords[a], cs[a]) for a in range(d)],
                                    indexing="ij"), -1)            # the fine nodes in coarse indices
    miss = (V - interpolate(Vc, at.reshape(-1, d), 1.0, [0.0] * d).reshape(V.shape)).abs().amax(0)
    flat = flat_index(_cell_of(at.reshape(-1, d), cells), cells)
    worst = torch.zeros(cells, dtype=V.dtype, device=V.device).reshape(-1)
    worst = worst.scatter_reduce(0, flat, miss.reshape(-1), "amax").reshape(cells)
    far = _pool(Dc.norm(dim=0), 2, 0) > stride                      # corners moved past the neighbours
    return (_pool(worst, 3, 1) <= vtol) & ~far


def _occupied(flat: torch.Tensor, shape: list[int]) -> torch.Tensor:
    """The cells (``shape``, float32 0/1) holding any of the flat cell indices ``flat`` (P,)."""
    occupied = torch.zeros(shape, dtype=torch.float32, device=flat.device)
    occupied.view(-1)[flat] = 1
    return occupied


def _ring(occupied: torch.Tensor) -> torch.Tensor:
    """The lattice nodes ((shape + 1)^d bool) at the corners of the occupied cells, and one ring more
    (for the second differences)."""
    return _pool(_pool(occupied, 2, 1), 3, 1) > 0


def warp_velocity(field: BasisField, theta: torch.Tensor, grid: Grid, dtype: torch.dtype,
                  exact: bool = True) -> list[torch.Tensor]:
    """V on the MAC faces in m per unit fictitious time (list of d face tensors).

    ``exact``: V in float64 whatever θ's dtype, so a replay from JSON reproduces the solve bit for bit;
    otherwise in θ's dtype (an editor's previews: ~25 % less time, float32 rounding)."""
    th = theta.double() if exact else theta
    return [ua.to(dtype) * grid.dx for ua in grid_velocity(field, th, grid)]


def integrate(u: list[torch.Tensor], x: torch.Tensor, steps: int, grid: Grid, fraction: float = 1.0) -> torch.Tensor:
    """RK4 of points x (N, d) m through the face velocity u for ``fraction`` of unit time."""
    dt = fraction / steps
    if native.usable(x, *u) and grid.dim in (2, 3):
        return native.integrate_faces(u, x, grid.dx, [face_offset(grid.dim, a) for a in range(grid.dim)], steps, dt)
    y = x
    for _ in range(steps):
        k1 = g2p(grid, u, y)
        k2 = g2p(grid, u, y + 0.5 * dt * k1)
        k3 = g2p(grid, u, y + 0.5 * dt * k2)
        k4 = g2p(grid, u, y + dt * k3)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


def jacobian_volume_change(u: list[torch.Tensor], x: torch.Tensor, steps: int, grid: Grid,
                           max_points: int = 20_000) -> float:
    """The map's own volume change: mean over particles of det(∂D/∂x) − 1 (dimensionless).

    Particles sample the liquid's volume evenly, so the mean Jacobian determinant of D over them
    is the ratio of the deformed to the original volume, without the level set's resolution
    error (a coarse grid's level-set volume moves by several per cent under a deformation that
    keeps the volume to a few tenths of one). det ∂D/∂x comes from Liouville's formula,
    d(log det)/dt = ∇·V along each path, integrated by the same RK4 stages as the path itself
    (:func:`integrate`), on at most ``max_points`` evenly strided particles. ∇·V is the
    divergence of the MAC interpolant that moves the particles: zero for the continuous field of
    §4.2, and what is left of it is the discretisation's compression. Unlike finite differences
    of the end points, this stays meaningful where a large edit stretches the liquid by orders
    of magnitude (a 0.05-cell difference across a folded, thousandfold-stretched map measured
    det −19 on the washer's stroke at 40 cells, where Liouville gives +8 %).
    """
    if x.shape[0] == 0:
        return 0.0
    # float64: the 1e-4-cell differences of divergence_at would drown in float32 positions
    u = [ua.double() for ua in u]
    pts = x[::max(1, -(-x.shape[0] // max_points))].double()
    dt = 1.0 / steps
    y, log_det = pts, torch.zeros(pts.shape[0], dtype=torch.float64, device=x.device)
    for _ in range(steps):
        k1 = g2p(grid, u, y)
        k2 = g2p(grid, u, y + 0.5 * dt * k1)
        k3 = g2p(grid, u, y + 0.5 * dt * k2)
        k4 = g2p(grid, u, y + dt * k3)
        stages = (y, y + 0.5 * dt * k1, y + 0.5 * dt * k2, y + dt * k3)
        log_det = log_det + dt / 6 * sum(c * divergence_at(u, q, grid) for c, q in zip((1, 2, 2, 1), stages))
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return float(log_det.exp().mean() - 1)


def divergence_at(u: list[torch.Tensor], y: torch.Tensor, grid: Grid) -> torch.Tensor:
    """∇·V of the MAC interpolant of face velocities u (m per unit time) at points y (P, d) m → (P,).

    Each component is linear along its own axis between two faces, so a ±10⁻⁴-cell central
    difference of it is its exact slope there (the mean of the two slopes on a face)."""
    eps = 1e-4 * grid.dx
    div = torch.zeros(y.shape[0], dtype=y.dtype, device=y.device)
    for a, ua in enumerate(u):
        step = torch.zeros(grid.dim, dtype=y.dtype, device=y.device)
        step[a] = eps
        off = face_offset(grid.dim, a)
        div = div + (interpolate(ua, y + step, grid.dx, off) - interpolate(ua, y - step, grid.dx, off)) / (2 * eps)
    return div
