"""Ghost forces of §5.2 (eq. 11–15): guide a re-simulation toward the edited shapes.

At each sub-step, on the main body of the simulated liquid, the boundary
data on its free-surface cells are

    f_shape    = −C_shape ∇(φ̃²) = −2 C_shape φ̃ ∇φ̃                     (eq. 11)
    f_velocity = C_velocity (v̄ − P*(v))·n n                          (eq. 12–15)

with φ̃ the target shape (the blended frame being simulated toward), v̄ its
normal surface velocity (φ̃_prev − φ̃)/Δt (eq. 13) and P*(v) = v there
(eq. 15). Both are extended into the liquid by one merged Laplace solve
(summed right-hand sides, as the paper does) and added to the FLIP step as
a force hook. The velocity term acts along the target's normal only, so the
parent's tangential motion is kept (the paper's eq. 14 as printed would
also damp it, and its sign reads reversed; this is the intended pull toward
the target).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from sim.flip import Model, State
from sim.grid import shifted
from sim.levelset import opening, particle_levelset, redistance
from sim.pressure import harmonic_extension


def levelset(model: Model, x: torch.Tensor) -> torch.Tensor:
    return redistance(particle_levelset(model.grid, x), model.grid.dx, 8)


def central_gradient(phi: torch.Tensor, dx: float) -> torch.Tensor:
    """(*shape, d) central differences (one-sided at the ends)."""
    g = []
    for a in range(phi.dim()):
        hi, lo = shifted(phi, a, 1), shifted(phi, a, -1)
        n = phi.shape[a]
        d = (hi - lo) / (2 * dx)
        d.narrow(a, 0, 1).copy_(((hi - phi) / dx).narrow(a, 0, 1))
        d.narrow(a, n - 1, 1).copy_(((phi - lo) / dx).narrow(a, n - 1, 1))
        g.append(d)
    return torch.stack(g, -1)


@dataclass
class GhostForce:
    """A FLIP force hook toward target level sets ``phi_target`` (now) and ``phi_prev`` (one frame earlier)."""

    phi_target: torch.Tensor
    phi_prev: torch.Tensor
    frame_dt: float
    c_shape: float = 500.0
    c_velocity: float = 20.0
    tol: float = 1e-3
    body: torch.Tensor | None = None

    def cell_force(self, state: State, model: Model, u) -> torch.Tensor:
        grid = model.grid
        h = grid.dx
        phi = levelset(model, state.x)
        if self.body is None:       # main body (no forces on splashes), once per frame: it moves < a cell
            self.body = opening(phi, h, 3) < 0
        body = self.body
        fluid = (phi < 0) & ~model.solid_cells
        surface = fluid & ~torch.stack([shifted(fluid, a, k, fill=True) for a in range(grid.dim)
                                        for k in (-1, 1)]).all(0)
        surface &= body
        n = central_gradient(self.phi_target, h)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        f_shape = -2 * self.c_shape * self.phi_target[..., None] * n
        # velocity at cell centres from the face field
        vc = torch.stack([(ua.narrow(a, 0, grid.shape[a]) + ua.narrow(a, 1, grid.shape[a])) / 2
                          for a, ua in enumerate(u)], -1)
        v_target = (self.phi_prev - self.phi_target) / self.frame_dt
        vn = (vc * n).sum(-1)
        f_vel = self.c_velocity * (v_target - vn)[..., None] * n
        data = (f_shape + f_vel).movedim(-1, 0)             # (d, *shape)
        f, _ = harmonic_extension(data, surface, fluid & body, model.solid_cells, tol=self.tol)
        return f.movedim(0, -1) * (fluid & body)[..., None]

    def __call__(self, state: State, model: Model, u, dt: float):
        f = self.cell_force(state, model, u)
        out = []
        for a in range(model.grid.dim):
            n = model.grid.shape[a]
            fa = f[..., a]
            face = torch.zeros(model.grid.face_shape(a), dtype=fa.dtype, device=fa.device)
            face.narrow(a, 1, n - 1).copy_((fa.narrow(a, 0, n - 1) + fa.narrow(a, 1, n - 1)) / 2)
            out.append(dt * face)
        return out
