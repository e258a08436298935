"""Measures of how local an edit stays and how much of it is realised (§5.2).

All distances are in cells. Particles are matched by index (a sequence
without sources or sinks keeps its order).
"""
from __future__ import annotations

import torch
from scipy.spatial import cKDTree


def interface_cells(phi: torch.Tensor, h: float) -> torch.Tensor:
    """Cells whose centre is within half a cell diagonal of the zero level set."""
    return phi.abs() < 0.5 * h * phi.dim() ** 0.5


#: cells from the surface within which the particle level sets the guidance and these measures use are
#: distances (``liquidctl.guided.levelset`` redistances that far; past it they read ±FAR cells, "no
#: information"): the measures count a surface farther than that from the other as BAND cells away
BAND = 8


def surface_distance(phi_a: torch.Tensor, phi_b: torch.Tensor, h: float, mask: torch.Tensor | None = None) -> float:
    """Mean distance (cells) between two liquid surfaces: |φ_b| on A's interface cells and vice versa, each
    at most :data:`BAND` cells."""

    def one_way(pa, pb):
        at = interface_cells(pa, h)
        if mask is not None:
            at = at & mask
        return pb[at].abs().clamp_max(BAND * h).mean() / h if bool(at.any()) else torch.tensor(0.0)

    return float((one_way(phi_a, phi_b) + one_way(phi_b, phi_a)) / 2)


def _local_mean(f: torch.Tensor) -> torch.Tensor:
    """Mean over the 3^d cells around each cell (fewer at the grid's ends)."""
    pool = torch.nn.functional.avg_pool3d if f.dim() == 3 else torch.nn.functional.avg_pool2d
    return pool(f[None, None], 3, stride=1, padding=1, count_include_pad=False)[0, 0]


def realised_change(phi_parent: torch.Tensor, phi_design: torch.Tensor, phi_out: torch.Tensor, h: float) -> dict:
    """How much of a designed surface change an output realises at the keyframe.

    On the designed surface's interface cells where the design moved the
    surface by more than a cell (|φ_parent − φ_design| > h there), compare
    the output's and the parent's offset from the designed surface, both as
    differences of distance fields (a surface's offset from the design near
    it), averaged over the 3^d cells around each: ``fraction`` =
    1 − mean|φ_out − φ_design| / mean|φ_parent − φ_design| (1: the output
    lies on the design, 0: it is as far as the parent). The averaging is
    there because particle level sets of different particle sets differ by
    ±0.15 cells of noise (the design and the parent share their particles, a
    re-simulated output does not); the offset that matters for an edit that
    moves the surface by cells is the one at the scale of a few cells.
    Returns the mean offsets in cells, the cell count and the fraction (None
    when the design moved no surface by more than a cell). The level sets are
    clipped to ±:data:`BAND` cells first (past it they hold no distance).
    """
    band = BAND * h
    phi_parent, phi_design, phi_out = (f.clamp(-band, band) for f in (phi_parent, phi_design, phi_out))
    off_parent = _local_mean(phi_parent - phi_design).abs()
    moved = interface_cells(phi_design, h) & (off_parent > h)
    n = int(moved.sum())
    if n == 0:
        return {"moved_cells": 0, "parent_cells": 0.0, "out_cells": 0.0, "fraction": None}
    p = float(off_parent[moved].mean() / h)
    o = float(_local_mean(phi_out - phi_design)[moved].abs().mean() / h)
    return {"moved_cells": n, "parent_cells": p, "out_cells": o, "fraction": 1 - o / p}


def far_displacement(x_parent: torch.Tensor, x_design: torch.Tensor, x_out: torch.Tensor, h: float,
                     radius: float = 10.0, moved: float = 0.5) -> dict:
    """Displacement of the liquid far from a designed change, vs the parent (cells).

    The designed change is the set of particles the keyframe design moved by
    more than ``moved`` cells; "far" particles are more than ``radius`` cells
    (in the parent frame) from every one of them. Returns the mean and 90th
    percentile of |x_out − x_parent| over far particles, and their count.
    """
    d_design = (x_design - x_parent).norm(dim=1) / h
    src = x_parent[d_design > moved].double().numpy()
    if len(src) == 0:
        far = torch.ones(len(x_parent), dtype=torch.bool)
    else:
        dist, _ = cKDTree(src).query(x_parent.double().numpy(), k=1)
        far = torch.from_numpy(dist / h > radius)
    d = (x_out - x_parent).norm(dim=1)[far] / h
    if d.numel() == 0:
        return {"far_particles": 0, "mean": 0.0, "p90": 0.0}
    return {"far_particles": int(far.sum()), "mean": float(d.mean()), "p90": float(torch.quantile(d.double(), 0.9))}
