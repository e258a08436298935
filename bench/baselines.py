"""The code that session 28's bit-for-bit faster versions replaced, kept as the baselines that
bench/large_grid_bench.py times them against and the tests compare them with."""
from __future__ import annotations

import torch

from sim import native
from sim.grid import shifted
from sim.levelset import FAR, _interface_distance, godunov_update
from sim.transfer import face_offset


def p2g_where(grid, x, v) -> list[torch.Tensor]:
    """The baseline of ``p2g``: the compiled splat's sums divided by torch.where, as p2g did before."""
    out = []
    for a in range(grid.dim):
        num, den = native.splat(x, v[:, a:a + 1], grid.dx, face_offset(grid.dim, a), grid.face_shape(a))
        out.append(torch.where(den > 0, num / den.clamp_min(1e-12), torch.zeros_like(num)))
    return out


def levelset_finish(grid, wsum: torch.Tensor, sums: torch.Tensor, radius: float) -> torch.Tensor:
    """The particle level set's |c − x̄| − r·dx over every cell from the splat's weight sums wsum
    (*shape) and position sums (*shape, d), +FAR·dx where no particle reaches."""
    mean = sums / wsum.clamp_min(1e-12)[..., None]
    phi = (grid._lattice(grid.shape, [0.5] * grid.dim, sums.device, sums.dtype) - mean).norm(dim=-1) - radius * grid.dx
    return torch.where(wsum > 0, phi, torch.full_like(phi, FAR * grid.dx))


def levelset_whole(grid, x) -> torch.Tensor:
    """The baseline of ``levelset``: the linear particle level set finished over every cell."""
    sums = native.splat(x, x, grid.dx, [0.5] * grid.dim, grid.shape)
    return levelset_finish(grid, sums[-1], torch.movedim(sums[:-1], 0, -1), 0.38)


def dense_redistance(phi, dx, iterations=None):
    """The baseline of ``redistance``: Jacobi sweeps over every cell (sim.levelset.redistance before
    session 28)."""
    if iterations is None:
        iterations = max(phi.shape) + 2
    sign = torch.where(phi < 0, -1.0, 1.0).to(phi.dtype)
    at, d0 = _interface_distance(phi, dx)
    big = FAR * dx
    d = torch.where(at, d0, torch.full_like(phi, big))
    other_side = [(shifted(sign, a, -1, fill=0) != sign, shifted(sign, a, 1, fill=0) != sign) for a in range(phi.dim())]
    for _ in range(iterations):
        a_list = []
        for a, (lo_off, hi_off) in enumerate(other_side):
            lo = shifted(d, a, -1, fill=big).masked_fill_(lo_off, big)
            hi = shifted(d, a, 1, fill=big).masked_fill_(hi_off, big)
            a_list.append(torch.minimum(lo, hi))
        u = godunov_update(a_list, dx)
        new = torch.where(at, d, torch.minimum(d, u.clamp_max(big)))
        if torch.equal(new, d):
            break
        d = new
    return sign * d
