"""MAC grid geometry and the staggered difference operators.

Cells are indexed ``(i, j[, k])``; cell ``i`` spans ``[i*dx, (i+1)*dx)`` along
its axis, the world origin is the domain's minimum corner. Face ``k`` along
axis ``a`` lies between cells ``k-1`` and ``k``, so a face grid has one more
entry along its own axis than the cell grid. A face field is a list of ``d``
tensors, one per axis, holding the normal velocity component (m/s).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch

from . import native


@dataclass(frozen=True)
class Grid:
    """Static geometry of a MAC grid: ``shape`` cells of size ``dx`` metres."""

    shape: tuple[int, ...]
    dx: float

    def __post_init__(self):
        if len(self.shape) not in (2, 3) or min(self.shape) < 2:
            raise ValueError(f"grid shape must be 2 or 3 axes of >= 2 cells, got {self.shape}")
        if not self.dx > 0:
            raise ValueError(f"dx must be positive, got {self.dx}")

    @property
    def dim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> tuple[float, ...]:
        """Domain extent in metres."""
        return tuple(n * self.dx for n in self.shape)

    @property
    def cell_volume(self) -> float:
        return self.dx ** self.dim

    def face_shape(self, axis: int) -> tuple[int, ...]:
        s = list(self.shape)
        s[axis] += 1
        return tuple(s)

    def cell_of(self, x: torch.Tensor) -> torch.Tensor:
        """Row-major flat index (N,) int64 of the cell holding each point x (N, d) m (clamped to the grid)."""
        hi = torch.tensor(self.shape, device=x.device) - 1
        return flat_index((x / self.dx).floor().long().clamp_(min=0).minimum(hi), self.shape)

    def cell_values(self, field: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``field`` (*shape or flat, any dtype) at the cell holding each point x (N, d) m (:meth:`cell_of`): (N,).
        Compiled on the CPU in one pass (the five N×d integer tensors of the gather through
        :meth:`cell_of` took 2 s of a 10.7M-particle sub-step), the same values."""
        if native.usable(x) and field.device.type == "cpu" and self.dim in (2, 3) and x.shape[1] == self.dim:
            return native.cell_values(field.reshape(self.shape), x, self.dx)
        return field.reshape(-1)[self.cell_of(x)]

    def cell_centers(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """(*shape, d) metres."""
        return self._lattice(self.shape, [0.5] * self.dim, device, dtype)

    def face_centers(self, axis: int, device=None, dtype=torch.float32) -> torch.Tensor:
        """(*face_shape(axis), d) metres."""
        off = [0.5] * self.dim
        off[axis] = 0.0
        return self._lattice(self.face_shape(axis), off, device, dtype)

    def _lattice(self, shape, offset, device, dtype):
        axes = [(torch.arange(n, device=device, dtype=dtype) + o) * self.dx for n, o in zip(shape, offset)]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)

    def zeros_faces(self, device=None, dtype=torch.float32) -> list[torch.Tensor]:
        return [torch.zeros(self.face_shape(a), device=device, dtype=dtype) for a in range(self.dim)]


def flat_index(cell: torch.Tensor, shape) -> torch.Tensor:
    """Integer cells (P, d) → their row-major flat indices in a grid of ``shape`` cells."""
    flat = cell[:, 0]
    for a in range(1, cell.shape[1]):
        flat = flat * shape[a] + cell[:, a]
    return flat


def shifted(t: torch.Tensor, axis: int, k: int, fill: float = 0) -> torch.Tensor:
    """``out[..., i, ...] = t[..., i + k, ...]`` along ``axis``, ``fill`` where ``i + k`` is outside."""
    n = t.shape[axis]
    out = torch.full_like(t, fill)
    if abs(k) >= n:
        return out
    if k >= 0:
        out.narrow(axis, 0, n - k).copy_(t.narrow(axis, k, n - k))
    else:
        out.narrow(axis, -k, n + k).copy_(t.narrow(axis, 0, n + k))
    return out


def neighbour_views(t: torch.Tensor, fill: float = 0.0) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """For each axis, views of ``t`` shifted by −1 and +1 (``fill`` outside), from one padded copy."""
    d = t.dim()
    P = torch.nn.functional.pad(t, (1, 1) * d, value=fill)
    out = []
    for a in range(d):
        lo = tuple(slice(0, -2) if k == a else slice(1, -1) for k in range(d))
        hi = tuple(slice(2, None) if k == a else slice(1, -1) for k in range(d))
        out.append((P[lo], P[hi]))
    return out


def divergence(u: list[torch.Tensor], dx: float) -> torch.Tensor:
    """Cell-centred divergence (1/s) of a face field ``u`` (m/s)."""
    div = None
    for a, ua in enumerate(u):
        n = ua.shape[a] - 1
        term = ua.narrow(a, 1, n) - ua.narrow(a, 0, n)
        div = term if div is None else div + term
    return div / dx


def gradient(p: torch.Tensor, dx: float) -> list[torch.Tensor]:
    """Face gradient of a cell field; zero on the domain's boundary faces."""
    out = []
    for a in range(p.dim()):
        s = list(p.shape)
        s[a] += 1
        g = torch.zeros(s, dtype=p.dtype, device=p.device)
        n = p.shape[a]
        g.narrow(a, 1, n - 1).copy_((p.narrow(a, 1, n - 1) - p.narrow(a, 0, n - 1)) / dx)
        out.append(g)
    return out


def curl_to_faces(potential, dx: float) -> list[torch.Tensor]:
    """Discrete curl of a potential onto faces, divergence-free to round-off.

    2D: ``potential`` is a stream function ψ at grid nodes, shape (nx+1, ny+1);
    u = ∂ψ/∂y on x-faces, v = −∂ψ/∂x on y-faces.
    3D: ``potential`` is a list (Hx, Hy, Hz) on cell edges — Hx has shape
    (nx, ny+1, nz+1) and so on — and u = ∇×H lands on faces (Stokes' theorem
    per face, so the divergence telescopes to zero exactly).
    """
    if isinstance(potential, torch.Tensor):
        psi = potential
        u = (psi[:, 1:] - psi[:, :-1]) / dx
        v = -(psi[1:, :] - psi[:-1, :]) / dx
        return [u, v]
    hx, hy, hz = potential
    u = (hz[:, 1:, :] - hz[:, :-1, :] - hy[:, :, 1:] + hy[:, :, :-1]) / dx
    v = (hx[:, :, 1:] - hx[:, :, :-1] - hz[1:, :, :] + hz[:-1, :, :]) / dx
    w = (hy[1:, :, :] - hy[:-1, :, :] - hx[:, 1:, :] + hx[:, :-1, :]) / dx
    return [u, v, w]


def corner_offsets(dim: int, device=None) -> torch.Tensor:
    """(2**dim, dim) 0/1 offsets of a cell's corners, in a fixed order."""
    return torch.tensor(list(itertools.product((0, 1), repeat=dim)), device=device)
