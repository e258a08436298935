"""Velocity extrapolation from the cells that carry liquid into the air around them."""
from __future__ import annotations

import torch

from . import native
from .grid import neighbour_views


def extrapolate(field: torch.Tensor, valid: torch.Tensor, layers: int | None = None,
                in_place: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Fill invalid samples with the mean of their valid axis neighbours, layer by layer.

    ``valid`` has the lattice's shape; ``field`` that shape or a stack
    (B, *shape) extrapolated alike. Each layer extends the valid region by one
    sample; ``layers`` None extends until everything reachable is filled; samples left unreached are 0.
    Returns the new field and validity mask. ``in_place``: the new field is ``field`` itself (at the
    paper's grids a copy of the face stacks is hundreds of MB). CPU fields take :mod:`sim.native`'s
    kernel (the same sums in the same order: bit for bit this).
    """
    if native.usable(field) and valid.dim() <= 3:
        single = field.dim() == valid.dim()
        direct = in_place and field.is_contiguous()
        out, grown = native.extrapolate(field[None] if single else field, valid, layers, direct)
        out = out[0] if single else out
        if in_place and not direct:
            out = field.copy_(out)
        return out, grown
    if in_place:
        out, grown = extrapolate(field, valid, layers)
        return field.copy_(out), grown
    field = torch.where(valid, field, torch.zeros_like(field))
    valid = valid.clone()
    batched = field.dim() == valid.dim() + 1
    n = max(valid.shape) * 2 if layers is None else layers
    for _ in range(n):
        if bool(valid.all()):
            break
        vf = valid.to(field.dtype)
        fv = field * vf
        if batched:
            total = torch.stack([sum(lo + hi for lo, hi in neighbour_views(f)) for f in fv])
        else:
            total = sum(lo + hi for lo, hi in neighbour_views(fv))
        count = sum(lo + hi for lo, hi in neighbour_views(vf))
        new = (~valid) & (count > 0)
        if not bool(new.any()):
            break
        field = torch.where(new, total / count.clamp_min(1), field)
        valid = valid | new
    return field, valid


def extrapolate_faces(u: list[torch.Tensor], valid: list[torch.Tensor], layers: int | None = None,
                      in_place: bool = False) -> list[torch.Tensor]:
    return [extrapolate(ua, va, layers, in_place)[0] for ua, va in zip(u, valid)]
