"""Deformation bases of §4.2: curl and wind potentials, the solid ramp, V = ∇×H.

Everything here works in *grid units*: positions, centres and distances are
in cells (metres / h), so V is in cells per unit of fictitious time and the
central-difference curl of §6 uses a spacing of one cell.

A basis n has parameters θ_n = [C (d), A_c (c), A_w (d), f] where c = 1 in 2D
and 3 in 3D, and potential (eq. 5–7, both force types at one centre)

    H_n(X) = (A_c + A_w × (X − C)) · E,   E = exp(−(f² + f0)·‖X − C‖)

A_w = 0 gives the paper's curl force H_C = A E (eq. 5), A_c = 0 its wind
force H_W = A × (X − C) E (eq. 6); carrying both lets one centre swirl and
push, which a drag needs. In 2D H is the scalar stream function and
A_w × (X − C) the z component of the cross product. ‖X − C‖ is regularised
as sqrt(‖X − C‖² + 0.1²) so derivatives exist at the centre.

The ramp of eq. 4 with the solid's smooth R-function distance φ (§6) makes
V tangent to solids: H_R = R(φ/ε) H + (1 − R(φ/ε)) N (N·H) in 3D and
H_R = R(φ/ε) H in 2D. H_R is linear in H, so the velocity is a sum of
per-basis velocities V = Σ_n V_n(X; θ_n) — the structure the solver uses to
get its Jacobian for (parameters per basis) evaluations instead of (all
parameters) evaluations.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from sim.solids import Solids

CENTRE_EPS = 0.1  # cells


def ramp(psi: torch.Tensor) -> torch.Tensor:
    """R(ψ) of eq. 4: 1 for ψ ≥ 1, −1 for ψ ≤ −1, the quintic 15/8ψ − 10/8ψ³ + 3/8ψ⁵ between."""
    p = psi.clamp(-1.0, 1.0)
    return (15 * p - 10 * p ** 3 + 3 * p ** 5) / 8


def n_params(dim: int) -> int:
    """Parameters per basis: centre, curl axis, wind direction, fade f."""
    return dim + (1 if dim == 2 else 3) + dim + 1


@dataclass
class BasisField:
    """The velocity field of a set of bases in a scene's solid geometry.

    solids: the scene's solids (metres); h: cell size (m); f0: the user's
    locality (1/cells); epsilon: ramp thickness (cells).
    """

    solids: Solids
    h: float
    dim: int
    f0: float = 0.1
    epsilon: float = 2.0

    @property
    def c(self) -> int:
        return 1 if self.dim == 2 else 3

    def _split(self, theta):
        d, c = self.dim, self.c
        return theta[:, :d], theta[:, d:d + c], theta[:, d + c:2 * d + c], theta[:, -1]

    def _cross(self, a: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """a × r (…, c): the z component in 2D."""
        if self.dim == 2:
            return (a[..., 0] * r[..., 1] - a[..., 1] * r[..., 0])[..., None]
        return torch.linalg.cross(a.expand_as(r), r, dim=-1)

    def potentials(self, y: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """Per-basis potentials H_n (eq. 5–7) at points y (Q, d) cells, θ (N, k) → (Q, N, c)."""
        C, Ac, Aw, f = self._split(theta)
        r = y[:, None, :] - C[None]                                   # (Q, N, d)
        dist = torch.sqrt((r * r).sum(-1) + CENTRE_EPS ** 2)
        E = torch.exp(-(f * f + self.f0)[None] * dist)                # (Q, N)
        return (Ac[None] + self._cross(Aw[None], r)) * E[..., None]

    def near_solid(self, y: torch.Tensor) -> torch.Tensor:
        """(Q,) points (cells) where the ramp acts; elsewhere M = I exactly."""
        return self.solids.sdf(y * self.h) < (self.epsilon + 1.5) * self.h

    def ramp_matrix(self, y: torch.Tensor) -> torch.Tensor:
        """M(y) with H_R = M H: R·I + (1 − R)·N Nᵀ in 3D, R in 2D; (Q, c, c)."""
        x = y * self.h
        R = ramp(self.solids.sdf(x) / self.h / self.epsilon)
        if self.dim == 2:
            return R[:, None, None]
        n = self.solids.normal(x, 0.25 * self.h)
        eye = torch.eye(3, dtype=y.dtype, device=y.device)
        return R[:, None, None] * eye + (1 - R)[:, None, None] * n[:, :, None] * n[:, None, :]

    def _offsets(self, x: torch.Tensor) -> torch.Tensor:
        """The 2d central-difference points around each x: (P·2d, d), ordered (+e0, −e0, +e1, …)."""
        d = self.dim
        eye = torch.eye(d, dtype=x.dtype, device=x.device)
        offs = torch.stack([s * eye[a] for a in range(d) for s in (1.0, -1.0)])
        return (x[:, None, :] + offs[None]).reshape(-1, d)

    def _curl(self, T: torch.Tensor) -> torch.Tensor:
        """Central-difference curl: T (P, 2d, c, …) potentials at the offsets → (P, d, …)."""
        d = self.dim
        D = [(T[:, 2 * a] - T[:, 2 * a + 1]) / 2 for a in range(d)]                # ∂/∂x_a: (P, c, …)
        if d == 2:
            return torch.stack([D[1][:, 0], -D[0][:, 0]], dim=1)
        return torch.stack([D[1][:, 2] - D[2][:, 1], D[2][:, 0] - D[0][:, 2], D[0][:, 1] - D[1][:, 0]], dim=1)

    def ramped_potential(self, y: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """Total H_R at points y (Q, d) cells → (Q, c)."""
        HR = self.potentials(y, theta).sum(1)
        near = self.near_solid(y).nonzero().squeeze(1)
        if near.numel():
            HR[near] = (self.ramp_matrix(y[near]) @ HR[near][:, :, None])[..., 0]
        return HR

    def velocity(self, x: torch.Tensor, theta: torch.Tensor, chunk: int = 32768) -> torch.Tensor:
        """V = ∇×H_R at points x (P, d) cells → (P, d), cells per unit fictitious time."""
        if x.shape[0] > chunk:
            return torch.cat([self.velocity(x[i:i + chunk], theta, chunk) for i in range(0, x.shape[0], chunk)])
        HR = self.ramped_potential(self._offsets(x), theta)
        return self._curl(HR.view(x.shape[0], 2 * self.dim, self.c))

    def jet(self, x: torch.Tensor, theta: torch.Tensor, delta: float = 1e-4):
        """V (P, d), ∂V/∂x (P, d, d) and ∂V/∂θ (P, d, N, k), analytically.

        With r = X − C, s = f² + f0, G = A_c + A_w × r and E = exp(−s‖r‖):
        ∂H/∂X = (∂G/∂r) E − s E G ⊗ r/‖r‖, ∂H/∂C = −∂H/∂X, ∂H/∂A_c = E·I,
        ∂H/∂A_w = E·∂(A_w × r)/∂A_w, ∂H/∂f = −2 f ‖r‖ E G. The ramp matrix M
        depends on position only; its gradient is a central difference at
        ``delta`` cells (it is constant away from solids; use float64).
        """
        P, d = x.shape
        N, k = theta.shape
        c = self.c
        C, Ac, Aw, f = self._split(theta)
        y = self._offsets(x)                                                          # (Q, d)
        r = y[:, None, :] - C[None]
        dist = torch.sqrt((r * r).sum(-1) + CENTRE_EPS ** 2)
        s = (f * f + self.f0)[None]
        E = torch.exp(-s * dist)                                                      # (Q, N)
        G = Ac[None] + self._cross(Aw[None], r)                                       # (Q, N, c)
        H = G * E[..., None]
        eye_d = torch.eye(d, dtype=x.dtype, device=x.device)
        # ∂(A_w × r)/∂r per basis (N, c, d) and ∂(A_w × r)/∂A_w per point and basis (Q, N, c, d)
        dGdr = torch.stack([self._cross(Aw, eye_d[a].expand_as(Aw)) for a in range(d)], dim=-1)
        dGdAw = torch.stack([self._cross(eye_d[a].expand_as(r), r) for a in range(d)], dim=-1)
        dEdy = -(s * E / dist)[..., None] * r                                         # (Q, N, d)
        dHdy = dGdr[None] * E[..., None, None] + G[..., :, None] * dEdy[..., None, :]  # (Q, N, c, d)
        dHdAc = E[..., None, None] * torch.eye(c, dtype=x.dtype, device=x.device)
        dHdAw = dGdAw * E[..., None, None]
        dHdf = (G * (-2 * f[None] * dist * E)[..., None])[..., None]
        dHdth = torch.cat([-dHdy, dHdAc, dHdAw, dHdf], dim=-1)                        # (Q, N, c, k)
        Hs = H.sum(1)
        HR = Hs.clone()                                                               # (Q, c)
        dHRdy = dHdy.sum(1)                                                           # (Q, c, d)
        dHRdth = dHdth.permute(0, 2, 1, 3).contiguous()                               # (Q, c, N, k)
        near = self.near_solid(y).nonzero().squeeze(1)
        if near.numel():                                  # the ramp only acts within ε of a solid
            yn = y[near].double()                         # the difference quotient needs float64
            e64 = eye_d.double()
            M = self.ramp_matrix(yn).to(y.dtype)                                      # (q, c, c)
            dM = torch.stack([(self.ramp_matrix(yn + delta * e64[a]) - self.ramp_matrix(yn - delta * e64[a]))
                              / (2 * delta) for a in range(d)], dim=1).to(y.dtype)    # (q, d, c, c)
            HR[near] = (M @ Hs[near][:, :, None])[..., 0]
            dHRdy[near] = torch.einsum("qij,qjd->qid", M, dHRdy[near]) + torch.einsum("qdij,qj->qid", dM, Hs[near])
            dHRdth[near] = torch.einsum("qij,qjnk->qink", M, dHRdth[near])
        V = self._curl(HR.view(P, 2 * d, c))
        Jx = self._curl(dHRdy.view(P, 2 * d, c, d))
        Jp = self._curl(dHRdth.view(P, 2 * d, c, N, k))
        return V, Jx, Jp
