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

    def potential_sum(self, y: torch.Tensor, theta: torch.Tensor, chunk: int = 8192) -> torch.Tensor:
        """Σ_n H_n at points y (Q, d) cells → (Q, c): :meth:`potentials` summed over the bases, computed
        one component at a time on contiguous (N, chunk) tensors (what the grid discretisation of
        V evaluates at every node: ~4× faster than forming the (Q, N, c) tensor; the same values
        to rounding, tests/test_keyframe.py)."""
        d = self.dim
        C, Ac, Aw, f = self._split(theta)
        C, Ac, Aw = C.T[..., None], Ac.T[..., None], Aw.T[..., None]                # (d | c, N, 1)
        s = (f * f + self.f0)[:, None]
        out = torch.empty(y.shape[0], self.c, dtype=y.dtype, device=y.device)
        yt = y.T
        for i in range(0, y.shape[0], chunk):
            r = [yt[a, None, i:i + chunk] - C[a] for a in range(d)]                   # d × (N, chunk)
            E = torch.exp(-s * torch.sqrt(sum(ra * ra for ra in r) + CENTRE_EPS ** 2))
            if y.dtype == torch.float64:
                # Σ_n (A_c + A_w × (y − C)) E = (A_c − A_w × C)·E + y × (A_w·E): one (c + d, N) @ (N, chunk)
                # product instead of 4c elementwise passes; the cancellation of y against C costs
                # a few ulps of the ~70-cell coordinates, 1e-14 relative in float64 (not used in float32)
                B = (Ac - self._cross(Aw.transpose(0, 2), C.transpose(0, 2)).transpose(0, 2))[..., 0]  # (c, N)
                S = torch.cat([B, Aw[..., 0]]) @ E                                           # (c + d, chunk)
                yc = yt[:, i:i + chunk]
                out[i:i + chunk] = (S[:self.c] + self._cross(S[self.c:].T, yc.T).T).T
                continue
            if d == 2:
                G = [Ac[0] + Aw[0] * r[1] - Aw[1] * r[0]]
            else:
                G = [Ac[j] + Aw[(j + 1) % 3] * r[(j + 2) % 3] - Aw[(j + 2) % 3] * r[(j + 1) % 3] for j in range(3)]
            out[i:i + chunk] = torch.stack([(g * E).sum(0) for g in G], 1)
        return out

    def near_solid(self, y: torch.Tensor) -> torch.Tensor:
        """(Q,) points (cells) where the ramp acts; elsewhere M = I exactly."""
        return self.solids.sdf(y * self.h) < (self.epsilon + 1.5) * self.h

    def ramp_matrix(self, y: torch.Tensor) -> torch.Tensor:
        """M(y) with H_R = M H: R·I + (1 − R)·N Nᵀ in 3D, R in 2D; (Q, c, c)."""
        x = y * self.h
        if self.dim == 2:
            return ramp(self.solids.sdf(x) / self.h / self.epsilon)[:, None, None]
        phi, n = self.solids.sdf_and_normal(x, 0.25 * self.h)
        R = ramp(phi / self.h / self.epsilon)
        eye = torch.eye(3, dtype=y.dtype, device=y.device)
        return R[:, None, None] * eye + (1 - R)[:, None, None] * n[:, :, None] * n[:, None, :]

    def _ramp_jet(self, y: torch.Tensor, delta: float) -> tuple[torch.Tensor, list]:
        """M (Q, c, c) and ∂M/∂y_a (d × (Q, c, c)) at points y (Q, d) cells, ∂M by a float64 central
        difference at ``delta`` cells (as :meth:`jet_reference`). Only points within the ramp's band
        (distance < ε plus a margin far above ``delta``) are evaluated further: elsewhere R = 1 at
        y ± delta, so M = I and ∂M = 0 exactly — and the CSG solids' distance, a few dozen small ops
        per shape, is most of a jet near solids."""
        Q, d = y.shape
        c = self.c
        yq = y.double()
        M = torch.eye(c, dtype=y.dtype, device=y.device).repeat(Q, 1, 1)
        dM = [torch.zeros(Q, c, c, dtype=y.dtype, device=y.device) for _ in range(d)]
        band = (self.solids.sdf(yq * self.h) < (self.epsilon + 0.05) * self.h).nonzero().squeeze(1)
        if band.numel():
            yb = yq[band]
            e64 = torch.eye(d, dtype=torch.float64, device=y.device) * delta
            Ms = self.ramp_matrix(torch.cat([yb[None], yb[None] + e64[:, None], yb[None] - e64[:, None]])
                                  .reshape(-1, d)).view(2 * d + 1, -1, c, c)           # one CSG evaluation
            M[band] = Ms[0].to(y.dtype)
            for a in range(d):
                dM[a][band] = ((Ms[1 + a] - Ms[1 + d + a]) / (2 * delta)).to(y.dtype)
        return M, dM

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
        HR = self.potential_sum(y, theta)
        near = self.near_solid(y).nonzero().squeeze(1)
        if near.numel():
            HR[near] = (self.ramp_matrix(y[near]) @ HR[near][:, :, None])[..., 0]
        return HR

    def velocity(self, x: torch.Tensor, theta: torch.Tensor, chunk: int = 32768) -> torch.Tensor:
        """V = ∇×H_R at points x (P, d) cells → (P, d), cells per unit fictitious time."""
        if x.shape[0] > chunk:
            return torch.cat([self.velocity(x[i:i + chunk], theta, chunk) for i in range(0, x.shape[0], chunk)])
        P, d = x.shape
        y = self._offsets(x)
        near = self.near_solid(y).view(P, 2 * d).any(1)
        if not bool(near.any()):
            return self._velocity_free(x, theta)
        if bool(near.all()):
            return self._curl(self.ramped_potential(y, theta).view(P, 2 * d, self.c))
        V = torch.empty(P, d, dtype=x.dtype, device=x.device)
        close, far = near.nonzero().squeeze(1), (~near).nonzero().squeeze(1)
        V[close] = self._curl(self.ramped_potential(self._offsets(x[close]), theta).view(-1, 2 * d, self.c))
        V[far] = self._velocity_free(x[far], theta)
        return V

    def velocity_reference(self, x: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """:meth:`velocity` as before issue 12: the (Q, N, c) potentials summed, then ramped, at every point."""
        y = self._offsets(x)
        HR = self.potentials(y, theta).sum(1)
        near = self.near_solid(y).nonzero().squeeze(1)
        if near.numel():
            HR[near] = (self.ramp_matrix(y[near]) @ HR[near][:, :, None])[..., 0]
        return self._curl(HR.view(x.shape[0], 2 * self.dim, self.c))

    def _velocity_free(self, x: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """V at points x (P, d) whose difference points are all away from solids (M = I), in the
        layout of :meth:`_jet_free` (contiguous (N, P·2d) components): the same values as the
        ramped path to float rounding, ~3× faster for the solver's few hundred points."""
        P, d = x.shape
        y, r, dist, E, G = self._free_potential_parts(x, theta)
        return torch.stack(self._curl_list([self._diff((g * E).sum(0), P) for g in G]), 1)

    def _free_potential_parts(self, x: torch.Tensor, theta: torch.Tensor):
        """At the difference points of x (P, d), offset-major (+e0, −e0, +e1, …; Q = 2d·P): the points
        y (d, Q), r = y − C as d × (N, Q), ‖r‖ (regularised) and E (N, Q), G = A_c + A_w × r as c × (N, Q)."""
        P, d = x.shape
        C, Ac, Aw, f = self._split(theta)
        C, Ac, Aw, f = C.T[..., None], Ac.T[..., None], Aw.T[..., None], f[:, None]  # (d | c, N, 1), f (N, 1)
        eye = torch.eye(d, dtype=x.dtype, device=x.device)
        y = (x.T[:, None, None, :] + torch.stack([eye, -eye], -1)[..., None]).reshape(d, 2 * d * P)
        r = [y[a][None] - C[a] for a in range(d)]
        dist = torch.sqrt(sum(ra * ra for ra in r) + CENTRE_EPS ** 2)
        E = torch.exp(-(f * f + self.f0) * dist)
        if d == 2:
            G = [Ac[0] + Aw[0] * r[1] - Aw[1] * r[0]]
        else:
            G = [Ac[j] + Aw[(j + 1) % 3] * r[(j + 2) % 3] - Aw[(j + 2) % 3] * r[(j + 1) % 3] for j in range(3)]
        return y, r, dist, E, G

    @staticmethod
    def _diff(T: torch.Tensor, P: int) -> torch.Tensor:
        """Central differences D_a T = (T(x + e_a) − T(x − e_a))/2 from values (…, Q) at offset-major
        difference points → (…, d, P)."""
        T = T.reshape(*T.shape[:-1], -1, 2, P)
        return (T[..., 0, :] - T[..., 1, :]) / 2

    def _curl_of_differences(self, D: torch.Tensor) -> torch.Tensor:
        """The curl from already differenced potentials D (P, d, …, c), D[:, a, …, j] = ∂_a H_j → (P, d, …)."""
        if self.dim == 2:
            return torch.stack([D[:, 1, ..., 0], -D[:, 0, ..., 0]], dim=1)
        return torch.stack([D[:, 1, ..., 2] - D[:, 2, ..., 1], D[:, 2, ..., 0] - D[:, 0, ..., 2],
                            D[:, 0, ..., 1] - D[:, 1, ..., 0]], dim=1)

    def jet(self, x: torch.Tensor, theta: torch.Tensor, delta: float = 1e-4):
        """V (P, d), ∂V/∂x (P, d, d) and ∂V/∂θ (P, d, N, k): :meth:`jet_reference`'s values, per block.

        :meth:`jet_blocks` in the reference's layout (tests compare the two; the solver uses
        ``jet_blocks`` directly)."""
        V, Jx, Jp = self.jet_blocks(x, theta, delta)
        return V, Jx.permute(2, 0, 1), Jp.permute(3, 0, 2, 1)

    def jet_blocks(self, x: torch.Tensor, theta: torch.Tensor, delta: float = 1e-4):
        """V (P, d), ∂V/∂x as (d, d, P) and ∂V/∂θ as (d, k, N, P): points last, parameters type-major.

        Where none of a point's 2d difference points is near a solid (M = I) the curl is linear,
        and each parameter block of ∂V_n/∂θ_n has a small closed form (with D_a T = (T(x + e_a) −
        T(x − e_a))/2 the central difference of §6, r = X − C, W = r E, and V = ∇×H_R of
        eq. 4–7):

        - ∂V/∂C = −curl D(∂H_n/∂y), so ∂V/∂x = −Σ_n ∂V/∂C_n;
        - ∂V/∂A_c,l = curl D(E e_l);
        - ∂V/∂A_w,l = curl (e_l × D W) in 3D, curl (D W_1) and curl (−D W_0) in 2D;
        - ∂V/∂f = curl D(−2 f ‖r‖ E G).

        Each is computed on (N, P) tensors, one potential component at a time, so every
        elementwise operation runs over contiguous memory: :meth:`jet_reference` forms the
        (P·2d, N, c, k) tensor of all potential derivatives at all difference points with
        broadcasts over axes of length 3, ~5× slower on the CPU for the same values. Points with a
        difference point near a solid go through :meth:`jet_reference`. Equal to it to float
        rounding (tests/test_keyframe.py).
        """
        P, d = x.shape
        N, k = theta.shape
        near = self.near_solid(self._offsets(x)).view(P, 2 * d).any(1)
        if not bool(near.any()):
            return self._jet_free(x, theta)
        V = torch.empty(P, d, dtype=x.dtype, device=x.device)
        Jx = torch.empty(d, d, P, dtype=x.dtype, device=x.device)
        Jp = torch.empty(d, k, N, P, dtype=x.dtype, device=x.device)
        close = near.nonzero().squeeze(1)
        V[close], Jx[..., close], Jp[..., close] = self._jet_near(x[close], theta, delta)
        if not bool(near.all()):
            far = (~near).nonzero().squeeze(1)
            V[far], Jx[..., far], Jp[..., far] = self._jet_free(x[far], theta)
        return V, Jx, Jp

    def _jet_free(self, x: torch.Tensor, theta: torch.Tensor):
        """:meth:`jet_blocks` at points x (P, d) cells whose difference points are all away from solids."""
        P, d = x.shape
        N, k = theta.shape
        _, r, dist, E, G = self._free_potential_parts(x, theta)
        _, _, Aw, f = self._split(theta)
        Aw, f = Aw.T[..., None], f[:, None]                                          # (d, N, 1), (N, 1)
        s = f * f + self.f0
        Z = -s * E / dist                                                            # ∂E/∂y = Z r
        dGdr = self._dGdr(Aw)

        def diff(T):
            return self._diff(T, P)

        DE = diff(E)                                                                 # (N, d, P)
        GZ = [g * Z for g in G]
        # D_a ∂H_j/∂y_l = dGdr_jl D_a E + D_a(G_j Z r_l), per basis
        JC = [[-v for v in self._curl_list([dGdr[j][l][..., None] * DE + diff(GZ[j] * r[l]) for j in range(self.c)])]
              for l in range(d)]                                                     # [l][i] (N, P)
        V = torch.stack(self._curl_list([diff((g * E).sum(0)) for g in G]), 1)       # (P, d)
        Jx = -torch.stack([torch.stack(JC[l]).sum(1) for l in range(d)], 1)          # (d(i), d(l), P)
        JAc = [self._curl_list([DE if j == l else None for j in range(self.c)]) for l in range(self.c)]
        DW = [diff(ra * E) for ra in r]                                              # D_a(r_m E)
        if d == 2:                                   # ∂(A_w × W)/∂A_w,l: (W_1) and (−W_0)
            dAw = [[DW[1]], [-DW[0]]]
        else:                                        # e_l × W
            dAw = [[None if j == l else DW[3 - j - l] if (l - j) % 3 == 1 else -DW[3 - j - l] for j in range(3)]
                   for l in range(3)]
        JAw = [self._curl_list(dAw[l]) for l in range(d)]
        F = -2 * f * dist * E
        Jf = self._curl_list([diff(g * F) for g in G])
        cols = JC + JAc + JAw + [Jf]                                                 # k × [i] (N, P)
        Jp = torch.stack([torch.stack([col[i] for col in cols]) for i in range(d)])  # (d, k, N, P)
        return V, Jx, Jp

    def _dGdr(self, Aw: torch.Tensor) -> list:
        """∂G_j/∂r_l of G = A_c + A_w × r per basis: [j][l] (N, 1), from A_w as (d, N, 1)."""
        if self.dim == 2:
            return [[-Aw[1], Aw[0]]]
        zero = torch.zeros_like(Aw[0])
        return [[Aw[(j + 1) % 3] if l == (j + 2) % 3 else -Aw[(j + 2) % 3] if l == (j + 1) % 3 else zero
                 for l in range(3)] for j in range(3)]

    def _jet_near(self, x: torch.Tensor, theta: torch.Tensor, delta: float = 1e-4):
        """:meth:`jet_blocks` at points x (P, d) cells with difference points near a solid.

        The ramp H_R = M H (eq. 4) acts per difference point before the central differences, so
        the potential's derivatives are formed undifferenced at the 2d·P points, one component at
        a time on (N, Q) tensors, combined by M there (and by ∂M/∂y, a float64 central difference
        at ``delta`` cells as in :meth:`jet_reference`, for ∂V/∂x), then differenced and curled:
        the reference's values without its (Q, N, c, k) broadcasts.
        """
        P, d = x.shape
        N, k = theta.shape
        c = self.c
        y, r, dist, E, G = self._free_potential_parts(x, theta)                     # y (d, Q); (N, Q)
        _, _, Aw, f = self._split(theta)
        Aw, f = Aw.T[..., None], f[:, None]
        Z = -(f * f + self.f0) * E / dist                                            # ∂E/∂y = Z r
        dGdr = self._dGdr(Aw)
        if d == 2:                                                                   # ∂H/∂A_w,l: [l][j]
            W = [[r[1] * E], [-r[0] * E]]
        else:
            W = [[None if j == l else (1 if (l - j) % 3 == 1 else -1) * r[3 - j - l] * E for j in range(3)]
                 for l in range(3)]
        dHdy = [[dGdr[j][l] * E + G[j] * Z * r[l] for j in range(c)] for l in range(d)]      # [l][j] (N, Q)
        F = -2 * f * dist * E
        cols = ([[-t for t in dHdy[l]] for l in range(d)]                            # ∂H_j/∂θ: k × [j]
                + [[E if j == l else None for j in range(c)] for l in range(c)] + W + [[g * F for g in G]])
        M, dM = self._ramp_jet(y.T, delta)

        def ramped(T, Mq=M):                          # (M T)_i = Σ_j M_ij T_j at each point, T: [j] (…, Q)
            return [sum(Mq[:, i, j] * T[j] for j in range(c) if T[j] is not None) for i in range(c)]

        def curl(T):                                  # [j] (…, Q) potentials → d × (…, P)
            return self._curl_list([self._diff(t, P) for t in T])

        H = [(g * E).sum(0) for g in G]                                              # (Q,)
        V = torch.stack(curl(ramped(H)), 1)                                          # (P, d)
        # ∂H_R/∂y_l = M ∂H/∂y_l + (∂M/∂y_l) H: [l][i] (Q,)
        dHR = [[a + b for a, b in zip(ramped([t.sum(0) for t in dHdy[l]]), ramped(H, dM[l]))] for l in range(d)]
        Jx = torch.stack([torch.stack(curl(dHR[l])) for l in range(d)], 1)          # (d(i), d(l), P)
        Jp = torch.stack([torch.stack(curl(ramped(col))) for col in cols], 1)        # (d, k, N, P)
        return V, Jx, Jp

    def _curl_list(self, D: list) -> list:
        """The curl from differenced potential components: D[j] (…, d, P) = D_a H_j, or None for zero → d × (…, P)."""
        def at(j, a):
            return None if D[j] is None else D[j][..., a, :]

        if self.dim == 2:
            pairs = [(at(0, 1), None), (None, at(0, 0))]
        else:
            pairs = [(at(2, 1), at(1, 2)), (at(0, 2), at(2, 0)), (at(1, 0), at(0, 1))]
        like = next(t for t in D if t is not None)[..., 0, :]
        return [torch.zeros_like(like) if p is None and m is None else -m if p is None else p if m is None else p - m
                for p, m in pairs]

    def jet_reference(self, x: torch.Tensor, theta: torch.Tensor, delta: float = 1e-4):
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
