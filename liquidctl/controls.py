"""User controls → control particles L (§4 "From User Sketch to Control Particles").

Strokes are resampled at the grid spacing h; each control carries what its
part of the objective needs. Positions here are in cells (metres / h).
Lifting screen strokes into 3D is :mod:`liquidctl.lift` (not built yet);
3D strokes arrive here as 3D curves.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Control:
    """One control: ``kind`` stroke|drag|patch, its control particles ``points`` (P, d) cells.

    stroke/patch: ``target`` names the particle subset (free_surface, boundary,
    medial) whose distance field the pulled-back points should reach;
    ``laplacian`` is the (P, P) sparse neighbour-averaging operator of eq. 9
    (rows: Σ_j w_ij δ_j − δ_i); ``weights`` (P,) optionally scales each
    point's Θ residual (a 3D stroke's depth fall-off). drag: ``points`` is
    the target t (1, d) and ``source`` the start s (1, d).
    """

    kind: str
    points: torch.Tensor
    target: str | None = None
    source: torch.Tensor | None = None
    laplacian: torch.Tensor | None = None
    weights: torch.Tensor | None = None


def resample_polyline(points: torch.Tensor, spacing: float = 1.0) -> torch.Tensor:
    """Points at equal arc length ``spacing`` along a polyline (P, d), endpoints kept."""
    seg = (points[1:] - points[:-1]).norm(dim=-1)
    s = torch.cat([seg.new_zeros(1), seg.cumsum(0)])
    total = float(s[-1])
    n = max(2, int(round(total / spacing)) + 1)
    t = torch.linspace(0, total, n, dtype=points.dtype, device=points.device)
    i = torch.searchsorted(s, t, right=True).clamp(1, len(points) - 1) - 1
    frac = ((t - s[i]) / seg[i].clamp_min(1e-12)).clamp(0, 1)[:, None]
    return points[i] + frac * (points[i + 1] - points[i])


def neighbour_laplacian(points: torch.Tensor, radius: float = 2.0) -> torch.Tensor:
    """Sparse (P, P) operator δ ↦ Σ_{j∈N(i)} w_ij (δ_j − δ_i), w_ij = 1/|N(i)| (eq. 9).

    N(i): the other control particles within ``radius`` cells.
    """
    P = points.shape[0]
    D = torch.cdist(points, points)
    nb = (D <= radius) & ~torch.eye(P, dtype=torch.bool, device=points.device)
    count = nb.sum(1).clamp_min(1).to(points.dtype)
    W = nb.to(points.dtype) / count[:, None]
    W = W - torch.diag((nb.sum(1) > 0).to(points.dtype))
    return W.to_sparse()


def stroke(points_cells: torch.Tensor, target: str) -> Control:
    L = resample_polyline(points_cells, 1.0)
    return Control("stroke", L, target=target, laplacian=neighbour_laplacian(L))


def drag(source_cells: torch.Tensor, target_cells: torch.Tensor) -> Control:
    return Control("drag", target_cells.reshape(1, -1), source=source_cells.reshape(1, -1))


def basis_centres(controls: list[Control], n_bases: int) -> torch.Tensor:
    """Up to ``n_bases`` centres on the control samples, spread by farthest-point sampling (§7)."""
    cand = []
    for c in controls:
        cand.append(c.points)
        if c.source is not None:
            cand.append((c.points + c.source) / 2)
            cand.append(c.source)
    pts = torch.cat(cand)
    n = min(n_bases, pts.shape[0])
    chosen = [0]
    dist = (pts - pts[0]).norm(dim=-1)
    for _ in range(n - 1):
        j = int(dist.argmax())
        chosen.append(j)
        dist = torch.minimum(dist, (pts - pts[j]).norm(dim=-1))
    return pts[chosen]
