"""Velocity edits (issue 13 §3): set the liquid's velocity over a brushed region of a keyframe.

The paper edits shapes only and names direct velocity control as future work (§8). Its guided
re-simulation (§5.2) already steers the liquid through *grid velocity targets* blended in smoothly and
kept physical by the simulator's own pressure projection; a velocity edit is that idea applied once, at
the keyframe: the user gives a target velocity T (m/s) over a region, and the keyframe's particle
velocities are changed so that

1. the liquid within ``radius`` cells of the brushed region moves at T, with a smooth fall-off
   (:func:`falloff`: weight 1 in the region's core, C²-smoothly down to 0 at ``radius`` cells);
2. the change is divergence-free in the liquid, with the scene's own free surface and solids: it is
   projected with exactly the pressure projection the FLIP step uses (:mod:`sim.pressure`: ghost-fluid
   free surface from the simulator's particle level set, solid cells of the model posed at the
   keyframe, closed faces kept at zero change).

A single blend-then-project loses part of the target where it compresses the liquid (a patch pushed
sideways through the middle of a body keeps about half of its push in 2D); so the change is found by
alternating the two conditions (projection onto convex sets, over-relaxed by λ = ``RELAX``):
Δu ← P(Δu + λ·w·(T − u − Δu)) on the MAC faces, with u the keyframe's velocity on the grid (P2G), w the
fall-off and P the projection (one Poisson matrix and multigrid hierarchy serves every round). Every
iterate is divergence-free. Started from Δu = 0, alternating projections onto two affine sets converge
to the point of their intersection nearest the start (von Neumann): the divergence-free change of least
kinetic energy that moves the core at T, so the liquid around the region is moved only as much as
incompressibility demands (in a connected body that is not nothing: a patch pushed right needs liquid to
follow it, and near a wall that liquid moves fast; ``far_velocity_change`` reports it). The loop stops once the region's mean particle velocity is within
``TOLERANCE`` of T (relative to the change asked for) or after ``MAX_ROUNDS`` projections; a target the
liquid cannot reach (pushing into a wall) ends at the closest divergence-free change it found, and the
report says how much of the change was achieved.

The grid change goes back to the particles as a FLIP-style increment, v ← v + Δu(x), not as a PIC
replacement v ← u + Δu(x): a PIC round trip would smooth every particle's velocity (P2G then G2P is not
the identity), also far outside the region, and throw away the sub-grid motion the particles carry; with
the increment a particle is changed only by the divergence-free field the edit made. That field reaches
beyond ``radius`` only through the pressure response (incompressible liquid pushed in one place moves
the liquid next to it: an irrotational flow that decays with distance); liquid not connected to the
region is unchanged to the pressure solver's tolerance.

Units: positions metres, velocities m/s, distances and ``radius`` cells (of the grid spacing h).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from sim.extrapolate import extrapolate_faces
from sim.flip import Model, _faces_touching
from sim.grid import divergence
from sim.levelset import fill_enclosed_air, particle_levelset
from sim.pressure import PoissonSystem, project
from sim.transfer import face_stencils, g2p, p2g

MAX_ROUNDS = 40          # projections of the alternating loop (each one reuses the same multigrid hierarchy)
TOLERANCE = 0.01         # stop when |mean v − T| ≤ this · |mean v_before − T| over the region's core
RELAX = 1.5             # over-relaxation of the blend step (measured: 1.5 needs 35-40 % fewer rounds than 1
                         # on the 2D and 3D tanks; 1.9 is faster in 2D but 4x slower in 3D)
CORE = 0.5               # the core (weight 1) is the liquid within CORE·radius cells of the brushed points


def falloff(s: torch.Tensor, radius: float) -> torch.Tensor:
    """Blend weight of the target at distance ``s`` (cells) from the brushed region: (same shape) in [0, 1].

    1 for s ≤ CORE·radius (the region's core), 0 for s ≥ radius, and between them 1 − S(t) with
    t = (s − CORE·radius)/((1 − CORE)·radius) and S(t) = 6t⁵ − 15t⁴ + 10t³ (the quintic smoothstep:
    S' and S'' vanish at both ends, so the weight and its first two derivatives are continuous — no
    kink for the projection to turn into a velocity jump at the rim).
    """
    if radius <= 0:
        raise ValueError(f"radius must be positive, got {radius}")
    c = CORE * radius
    t = ((s - c) / (radius - c)).clamp(0.0, 1.0)
    return 1.0 - t * t * t * (10.0 + t * (-15.0 + 6.0 * t))


def region_distance(q: torch.Tensor, region: torch.Tensor, reach: float | None = None) -> torch.Tensor:
    """Distance from points q (P, d) to the brushed region (M, d) (same units): (P,).

    The region is the brush's path: the polyline through its points in order (one point: that point),
    so the brushed area does not depend on how densely the mouse was sampled. ``reach``: points whose
    bounding-box distance exceeds it get +inf without the exact computation (loop over segments,
    vectorised over the points).
    """
    out = torch.full((q.shape[0],), float("inf"), dtype=q.dtype, device=q.device)
    region = region.to(q)
    idx = torch.arange(q.shape[0], device=q.device)
    if reach is not None:
        lo, hi = region.min(0).values - reach, region.max(0).values + reach
        idx = idx[((q >= lo) & (q <= hi)).all(1)]
    if idx.numel() == 0:
        return out
    p = q[idx]
    if region.shape[0] == 1:
        out[idx] = (p - region[0]).norm(dim=1)
        return out
    best = torch.full((p.shape[0],), float("inf"), dtype=q.dtype, device=q.device)
    for a, b in zip(region[:-1], region[1:]):
        ab = b - a
        L2 = float(ab @ ab)
        t = ((p - a) @ ab / L2).clamp(0.0, 1.0) if L2 > 0 else torch.zeros_like(best)
        best = torch.minimum(best, (p - a - t[:, None] * ab).norm(dim=1))
    out[idx] = best
    return out


def particle_weights(model: Model, x: torch.Tensor, region: torch.Tensor, radius: float) -> torch.Tensor:
    """:func:`falloff` at particles x (N, d) m for a region (M, d) m: (N,) in [0, 1]."""
    h = model.grid.dx
    return falloff(region_distance(x / h, region / h, reach=radius), radius)


@dataclass
class VelocityEditResult:
    v: torch.Tensor            # (N, d) m/s, the keyframe's new particle velocities
    du: list                   # face fields (m/s): the divergence-free grid change
    report: dict


def velocity_edit(model: Model, x: torch.Tensor, v: torch.Tensor, region: torch.Tensor, target, radius: float = 3.0,
                  max_rounds: int = MAX_ROUNDS, tol: float = TOLERANCE, relax: float = RELAX) -> VelocityEditResult:
    """Give the liquid near ``region`` the velocity ``target``, divergence-free (module docstring).

    model: the scene's model posed at the keyframe (``model.at(K / fps)``: its solids and closed faces);
    x, v: (N, d) the keyframe's particles (m, m/s); region: (M, d) m, the brushed points; target: (d,) m/s;
    radius: cells. Raises ValueError when no liquid lies in the region's core (nothing to set).
    Report: ``target``, ``region_particles`` (particles in the core), ``region_velocity_before`` /
    ``_after`` (their mean, m/s), ``achieved_fraction`` (1 − |after − T| / |before − T|; 1: on target),
    ``rounds`` (projections) and ``pressure_iterations`` (CG, all rounds), ``divergence_blend`` and
    ``divergence_after`` (max |∇·| over the liquid cells, 1/s, of the first unprojected blend and of the
    final change), ``max_velocity_change`` and ``far_velocity_change`` (m/s, largest change of a particle
    anywhere and of one beyond ``radius``; ``far_velocity_mean`` the mean over those), ``status`` (``converged`` or ``max_rounds``), ``velocity_ms``.
    """
    t0 = time.perf_counter()
    grid, p = model.grid, model.params
    d = grid.dim
    T = torch.as_tensor(target, dtype=v.dtype, device=v.device).reshape(d)
    region = torch.as_tensor(region, dtype=torch.float64).reshape(-1, d)
    h = grid.dx
    w_p = particle_weights(model, x.double(), region, radius)           # float64: the core is exactly w = 1
    core = w_p >= 1.0
    if not bool(core.any()):
        raise ValueError(f"no liquid within {CORE * radius:g} cells of the region (its core): nothing to set")
    before = v[core].mean(0)
    # the keyframe's grid velocity and free surface exactly as the next step will see them
    stencils = face_stencils(grid, x)
    u, wsum = p2g(grid, x, v, stencils)
    phi, weights = particle_levelset(grid, x, kernel="linear", return_weights=True)
    phi = fill_enclosed_air(phi, weights, model.solid_cells, p.rest_particles_per_cell())
    system = PoissonSystem(grid, phi, model.solid_cells, p.preconditioner)
    # the fall-off on the faces that carry liquid (a face no particle reached has no velocity to set) and
    # are open (a closed face's normal velocity is the solid's: the change there stays 0)
    w_f = []
    for a in range(d):
        fc = grid.face_centers(a, x.device, torch.float64).reshape(-1, d)
        wa = falloff(region_distance(fc / h, region / h, reach=radius), radius).reshape(grid.face_shape(a))
        w_f.append(torch.where((wsum[a] > 0) & ~model.closed_faces[a], wa.to(v.dtype), torch.zeros_like(u[a])))
    du = [torch.zeros_like(ua) for ua in u]
    rounds = cg = 0
    div_blend = None
    status = "max_rounds"
    fluid = system.fluid
    want = float((before - T).norm())
    after = before
    for rounds in range(1, max_rounds + 1):
        star = [da + relax * wa * (T[a] - ua - da) for a, (ua, da, wa) in enumerate(zip(u, du, w_f))]
        if div_blend is None:
            div_blend = float(divergence(star, h)[fluid].abs().max()) if bool(fluid.any()) else 0.0
        du, fluid, proj = project(grid, star, phi, model.solid_cells, p.pressure_tol, p.pressure_max_iter,
                                  system=system)
        cg += proj.iterations
        full = _to_particles(model, du, fluid)
        after = (v[core] + g2p(grid, full, x[core])).mean(0)
        if float((after - T).norm()) <= tol * want:
            status = "converged"
            break
    div_after = float(divergence(du, h)[fluid].abs().max()) if bool(fluid.any()) else 0.0
    dv = g2p(grid, full, x)
    change = dv.norm(dim=1)
    far = w_p <= 0
    rep = {"target": T.tolist(), "radius": radius, "region_particles": int(core.sum()),
           "region_velocity_before": before.tolist(), "region_velocity_after": after.tolist(),
           "achieved_fraction": 1.0 - float((after - T).norm()) / want if want > 0 else 1.0,
           "rounds": rounds, "pressure_iterations": cg, "status": status,
           "divergence_blend": div_blend, "divergence_after": div_after,
           "max_velocity_change": float(change.max()),
           "far_velocity_change": float(change[far].max()) if bool(far.any()) else 0.0,
           "far_velocity_mean": float(change[far].mean()) if bool(far.any()) else 0.0,
           "velocity_ms": (time.perf_counter() - t0) * 1e3}
    return VelocityEditResult(v + dv, du, rep)


def _to_particles(model: Model, du: list, fluid: torch.Tensor) -> list:
    """The projected change, valid on faces touching liquid, extrapolated as far as the step's own
    (``Params.layers()``) so particles just outside the fluid cells move with the liquid next
    to them, and zero on closed faces."""
    out = extrapolate_faces(du, _faces_touching(fluid), model.params.layers())
    return [torch.where(c, torch.zeros_like(da), da) for da, c in zip(out, model.closed_faces)]
