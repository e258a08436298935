"""The deformation operator D of §4.2 and its inverse, in grid units (cells).

D advects along the steady field V for unit fictitious time; D⁻¹ is N_A
forward-Euler steps along −V (what the objective evaluates, on the few
control particles), and the post-warp applies D to every particle of the
frame with more, smaller (RK4) steps.
"""
from __future__ import annotations

import torch

from sim.solids import Solids

from .basis import BasisField


def pull_back(field: BasisField, theta: torch.Tensor, L: torch.Tensor, n_a: int, with_jacobian: bool = True):
    """D⁻¹(L) = Adv^{N_A}(L, −V): L (P, d) cells → y (P, d) and ∂y/∂θ (P, d, N·k).

    The Jacobian is propagated forward with the steps (tangent-linear):
    Y ← Y − τ (∂V/∂x · Y + ∂V/∂θ), τ = 1/N_A.
    """
    tau = 1.0 / n_a
    y = L
    if not with_jacobian:
        for _ in range(n_a):
            y = y - tau * field.velocity(y, theta)
        return y, None
    P, d = L.shape
    Y = torch.zeros(P, d, theta.numel(), dtype=L.dtype, device=L.device)
    for _ in range(n_a):
        V, Jx, Jp = field.jet(y, theta)
        Y = Y - tau * (Jx @ Y + Jp.reshape(P, d, -1))
        y = y - tau * V
    return y, Y


def post_warp(field: BasisField, theta: torch.Tensor, x: torch.Tensor, steps: int,
              solids: Solids | None = None, fraction: float = 1.0) -> torch.Tensor:
    """D(x) for particles x (N, d) metres: RK4 along V for ``fraction`` of the unit time.

    ``fraction`` < 1 is the attenuated warp of §5.1. Particles the bases
    cannot reach (E < 1e-9 at every centre) are not touched. With ``solids``,
    any particle that the discrete warp left inside a solid returns to where
    it started (V is tangent to solids, so this only catches round-off).
    The warp runs in the particles' dtype (float32 frames: 2× faster than
    float64 and exact to ~1e-5 cells).
    """
    h = field.h
    d = field.dim
    theta = theta.to(x.dtype)
    C = theta[:, :d]
    rate = theta[:, -1] ** 2 + field.f0
    y0 = x / h
    reach = (torch.cdist(y0, C) * rate[None]).min(dim=1).values < 21.0
    y = y0[reach]
    dt = fraction / steps
    for _ in range(steps):
        k1 = field.velocity(y, theta)
        k2 = field.velocity(y + 0.5 * dt * k1, theta)
        k3 = field.velocity(y + 0.5 * dt * k2, theta)
        k4 = field.velocity(y + dt * k3, theta)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    out = x.clone()
    moved = y * h
    if solids is not None and moved.shape[0]:
        bad = solids.sdf(moved) < 0
        moved = torch.where(bad[:, None], x[reach], moved)
    out[reach] = moved
    return out
