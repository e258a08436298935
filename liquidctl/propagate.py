"""Local subsequence update of §5.1 (Algorithm 2): blend an edit into the frames before it."""
from __future__ import annotations

import torch

from sim.extrapolate import extrapolate_faces
from sim.flip import Model
from sim.transfer import g2p, p2g

from .keyframe import EditParams, design_dx, warp


def fade(t: float, slope: float) -> float:
    """The cubic ramp F of §5.1: F(0) = 0, F'(0) = 0, F(1) = 1, F'(1) = ``slope``.

    F(t) = (s − 2) t³ + (3 − s) t²; monotone on [0, 1] for 0 ≤ s ≤ 3. A larger
    end slope puts more of the deformation into the last frames before the
    keyframe, which injects more energy (Fig. 10).
    """
    return (slope - 2) * t ** 3 + (3 - slope) * t ** 2


def fluid_velocity(model: Model, x: torch.Tensor, v: torch.Tensor) -> list[torch.Tensor]:
    """A frame's grid velocity (faces, m/s), extrapolated to the whole domain (§5.1)."""
    u, w = p2g(model.grid, x, v)
    return extrapolate_faces(u, [wa > 0 for wa in w], layers=None, in_place=True)


def advect_centres(model: Model, theta: torch.Tensor, x: torch.Tensor, v: torch.Tensor, frame_dt: float,
                   h: float | None = None) -> torch.Tensor:
    """Move the bases' centres one frame back in time along frame's fluid velocity (RK2). θ's centres
    are in cells of ``h`` metres (the design grid's, :func:`liquidctl.keyframe.design_model`; default
    the simulation's); the velocity is the simulation grid's."""
    grid = model.grid
    d = grid.dim
    h = grid.dx if h is None else h
    u = fluid_velocity(model, x, v)
    C = theta[:, :d] * h
    mid = C - 0.5 * frame_dt * g2p(grid, u, C.to(u[0].dtype)).to(C.dtype)
    C = C - frame_dt * g2p(grid, u, mid.to(u[0].dtype)).to(C.dtype)
    out = theta.clone()
    out[:, :d] = C / h
    return out


def window_start(K: int, params: EditParams) -> int:
    """First frame whose particles the edit leaves alone: K − w, clipped at 0."""
    return max(0, K - params.window)


def blend_window(model: Model, params: EditParams, theta: torch.Tensor, K: int, read_frame, fps: float):
    """Yield (frame index, warped particles) for K − 1 down to K − w + 1 (Algorithm 2).

    ``read_frame(i) -> (x, v)`` gives the parent's frame i (m, m/s). Frame
    K − i is post-warped by F(1 − i/w) of the keyframe's deformation, with
    the force centres carried back along the simulated flow so the growing
    deformation acts on about the same liquid as at frame K. A window that
    would reach before frame 0 is shortened to w = K, so the ramp still
    starts from no deformation at the window's first frame (frame 0) rather
    than jumping to F(1 − K/w) at frame 1.

    Each frame is warped with the solids at its own pose (time k / fps), and
    on its own particles: with sources or sinks a particle born inside the
    window is blended from its first frame on, one removed inside it simply
    ends (the warp is a field, nothing is carried from frame to frame but the
    centres).
    """
    w = K - window_start(K, params)
    th = theta
    h = design_dx(model, params)
    for i in range(1, w):
        k = K - i
        if k < 0:
            break
        x, v = read_frame(k)
        th = advect_centres(model, th, x, v, 1.0 / fps, h)
        yield k, warp(model.at(k / fps), params, th, x, fraction=fade(1 - i / w, params.ramp_slope))
