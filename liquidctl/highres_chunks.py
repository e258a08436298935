"""Chunked guided high-res runs: frame ranges simulated independently, on a dask.distributed cluster.

A run of ``frames`` frames is cut into chunks of F frames, chunk k writing
frames [k·F, min((k+1)·F, frames)). Chunk 0 starts from the scene's
initial liquid, exactly as the sequential run (liquidctl.highres). Chunk
k > 0 cannot wait for its predecessor's fine particles, so it starts O
frames earlier, at s = k·F − O, from the guide's frame s resampled at the
fine spacing (``highres.resample_guide``): over the O overlap frames the
free band under the guide's surface regrows its own fine detail.

Seams are cross-faded in φ. The overlap frames i = s … k·F − 1 are
simulated by both neighbours: chunk k − 1 (frames with detail grown since
its own start, its *tail*) and chunk k (detail regrowing, its *head*).
Both write them to staging files (``DIR/chunks/tail_NNNNNN.exr``,
``head_NNNNNN.exr``); once both chunks are done the driver writes

    φ(i) = redistance((1 − αᵢ)·φ_tail(i) + αᵢ·φ_head(i)),   αᵢ = (i − s + 1) / (O + 1),

so the written surface moves from chunk k − 1's to chunk k's in O + 1
equal steps (a blend of two distance fields has the zero set in between;
redistancing restores |∇φ| = 1), and frame k·F, chunk k's first own frame,
is one step past the last blend: no frame pops. With O = 0 there is no
blend: the seam is a hard cut between chunks.

Each chunk is one task: it writes its EXRs and, after each, its own
checkpoint ``DIR/checkpoints/chunk_NNNNNN.npz`` (particles and the stats of
its written frames), so an interrupted chunk resumes where it stopped. The
driver alone writes ``manifest.json`` and the blended seam frames:
``chunks_done`` lists the finished chunks' first frames, ``seams_done`` the
blended seams (the first frame of the chunk after each), ``frames_written``
counts the contiguous prefix of final frames. Tasks run on a ``distributed.LocalCluster`` of ``workers``
processes (one torch thread each, so the bytes do not depend on the
machine's core count), on an existing scheduler (``tcp://HOST:PORT``), or
in this process when neither is given.
"""
from __future__ import annotations

import json
import time
import zipfile
from pathlib import Path

import numpy as np
import torch

from sim.flip import State, advance_to
from sim.scene import seed_particles
from sim.sequence import Sequence, atomic_write_bytes, atomic_write_json, npz_bytes

from sim.levelset import redistance

from .exr import write_levelset
from .highres import (DEFAULT_BAND, DEFAULT_STRENGTH, FORMAT, VERSION, Guide, GuideForce, HighresError,
                      fine_scene, frame_stats, guide_scene, levelset_name, parse_scale, prepare, resample_guide,
                      run_frames, write_frame)

__all__ = ["ChunkStopped", "chunk_plan", "highres_chunked", "run_chunk"]


class ChunkStopped(RuntimeError):
    """Raised by :func:`run_chunk` when told to stop after a frame (tests interrupt a chunk with it)."""


def chunk_plan(frames: int, chunk_frames: int, overlap: int) -> list[tuple[int, int, int]]:
    """[(start, first, end)]: each chunk simulates from frame ``start`` and writes frames first..end−1."""
    return [(max(a - overlap, 0), a, min(a + chunk_frames, frames)) for a in range(0, frames, chunk_frames)]


def checkpoint_path(out: Path, first: int) -> Path:
    return Path(out) / "checkpoints" / f"chunk_{first:06d}.npz"


def staging_path(out: Path, kind: str, i: int) -> Path:
    """The staged φ of overlap frame i from the chunk before the seam (``tail``) or after it (``head``)."""
    return Path(out) / "chunks" / f"{kind}_{i:06d}.exr"


def crossfade_weight(i: int, seam: int, overlap: int) -> float:
    """αᵢ of the module docstring: the later chunk's share of frame i in the seam before frame ``seam``."""
    return (i - (seam - overlap) + 1) / (overlap + 1)


def run_chunk(guide_path: str, scale: int, out: str, band: float, strength: float, device: str,
              start: int, first: int, end: int, threads: int | None = None,
              stop_after: int | None = None, overlap: int | None = None, frames: int | None = None) -> list[dict]:
    """Simulate one chunk (see the module docstring); returns the stats of frames first..end−1.

    Frames start..first−1 (the head) and, when a chunk follows, the last ``overlap`` frames (the tail,
    default first − start) go to staging files for the driver's cross-fade; the rest to ``levelset/``.
    ``frames``: the run's frame count (default: the guide's). ``threads``: torch threads for this task (workers use 1). ``stop_after``: raise ChunkStopped
    once that frame is written (a test's interruption)."""
    if threads is not None:
        torch.set_num_threads(threads)
    out = Path(out)
    seq = Sequence.open(guide_path, require_complete=True)
    coarse = guide_scene(seq)
    fine = fine_scene(coarse, scale)
    guide = Guide(seq, coarse.model(device), fine.model(device), scale)
    force = GuideForce(guide, band, strength)
    fps = guide.fps
    origin = [0.0] * coarse.dim
    overlap = first - start if overlap is None else overlap
    tail_from = end - overlap if end < (seq.frames_written if frames is None else frames) else end
    ck = checkpoint_path(out, first)
    stats: list[dict] = []
    if ck.is_file():
        try:
            with np.load(ck) as z:
                c, x, v = int(z["frame"]), z["x"], z["v"]
                stats = json.loads(str(z["stats"]))
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as e:
            raise HighresError(ck, "checkpoint", f"unreadable: {e}") from None
        state = State(torch.from_numpy(x).to(device), torch.from_numpy(v).to(device), c / fps)
        begin = c + 1
    else:
        state = seed_particles(fine, device) if start == 0 else resample_guide(guide, fine, start)
        begin = start
    for i in range(begin, end):
        t0 = time.perf_counter()
        infos = []
        if i > start:
            state, infos = advance_to(state, guide.fine, i / fps, forces=(force,))
        sim_s = time.perf_counter() - t0
        staged = staging_path(out, "head", i) if i < first else staging_path(out, "tail", i) if i >= tail_from else None
        st = write_frame(out, i, state, guide, origin, staged)
        st.update(seconds=time.perf_counter() - t0, simulate_seconds=sim_s, substeps=len(infos))
        if i >= first:
            stats.append(st)
        atomic_write_bytes(ck, npz_bytes(frame=np.int64(i), x=state.x.cpu().numpy(), v=state.v.cpu().numpy(),
                                         stats=np.array(json.dumps(stats))))
        if stop_after is not None and i == stop_after:
            raise ChunkStopped(f"stopped after frame {i}")
    return stats


def crossfade(tail: np.ndarray, head: np.ndarray, alpha: float, dx: float) -> torch.Tensor:
    """redistance((1 − α)·φ_tail + α·φ_head): two distance fields (same cell grid, m) → the blend's
    signed distance (torch, the same shape, m)."""
    return redistance(torch.from_numpy((1 - alpha) * np.asarray(tail, np.float32)
                                       + alpha * np.asarray(head, np.float32)), dx)


def blend_seam(out: Path, guide: Guide, seam: int, overlap: int, origin) -> list[dict]:
    """Cross-fade the staged tail and head of the seam before frame ``seam`` into ``levelset/`` (module
    docstring); returns the blended frames' stats. Staging files are removed by the caller once the
    manifest records the seam (a re-run of this blend writes the same bytes)."""
    from .exr import read_levelset

    fgrid = guide.fine.grid
    stats = []
    for i in range(seam - overlap, seam):
        a = crossfade_weight(i, seam, overlap)
        tail = read_levelset(staging_path(out, "tail", i))[0]
        head = read_levelset(staging_path(out, "head", i))[0]
        phi = crossfade(tail.reshape(fgrid.shape), head.reshape(fgrid.shape), a, fgrid.dx)
        write_levelset(out / "levelset" / levelset_name(i), phi.numpy(), fgrid.dx, origin)
        st = frame_stats(phi, 0, guide, i)
        del st["particles"]                            # two chunks' particles made this frame
        st["crossfade"] = a
        stats.append(st)
    return stats


def highres_chunked(guide_path, scale, out, chunk_frames: int, overlap: int = 5, workers: int = 0,
                    scheduler: str | None = None, band: float = DEFAULT_BAND, strength: float = DEFAULT_STRENGTH,
                    device: str = "cpu", resume: bool = False, progress=None, stop_after: int | None = None,
                    frames: int | None = None) -> dict:
    """Run the guided fine simulation in chunks (module docstring); returns the final manifest.

    ``progress(i, stats)`` is called for each frame of a chunk as the chunk finishes."""
    scale = parse_scale(scale)
    if not (isinstance(chunk_frames, int) and chunk_frames >= 1):
        raise HighresError("--chunk-frames", "chunk_frames", f"must be an integer >= 1, got {chunk_frames!r}")
    if not (isinstance(overlap, int) and overlap >= 0):
        raise HighresError("--overlap", "overlap", f"must be an integer >= 0, got {overlap!r}")
    if overlap >= chunk_frames:
        raise HighresError("--overlap", "overlap", f"must be less than --chunk-frames ({chunk_frames}), got {overlap}")
    if workers < 0:
        raise HighresError("--workers", "workers", f"must be >= 0, got {workers}")
    seq, coarse, fine, previous = prepare(guide_path, scale, out, device, resume)
    out = Path(out)
    frames = run_frames(seq, frames)
    if previous is not None:
        m = previous
        for key, value in (("band", float(band)), ("strength", float(strength)), ("chunk_frames", chunk_frames),
                           ("overlap", overlap), ("frames", frames)):
            if m.get(key) != value:
                raise HighresError(out / "manifest.json", key, f"the run has {m.get(key)}, not {value}")
    else:
        m = {"format": FORMAT, "version": VERSION, "dim": coarse.dim, "grid_shape": list(fine.shape),
             "dx": fine.dx, "origin": [0.0] * coarse.dim, "fps": seq.manifest["fps"], "frames": frames,
             "frames_written": 0, "complete": False, "guide": str(seq.path.resolve()), "scale": scale,
             "band": float(band), "strength": float(strength),
             "scene_name": seq.manifest.get("scene_name", coarse.name),
             "guide_grid_shape": list(coarse.shape), "chunk_frames": chunk_frames, "overlap": overlap,
             "seeding": "chunk 0: scene initial liquid at the fine spacing; chunk k: guide frame k*F-O resampled",
             "device": device, "chunks_done": [], "seams_done": [], "stats": [None] * frames}
        (out / "levelset").mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "manifest.json", m)
    plan = [c for c in chunk_plan(frames, chunk_frames, overlap) if c[1] not in m["chunks_done"]]
    args = (str(seq.path), scale, str(out), float(band), float(strength), device)

    plan_all = chunk_plan(frames, chunk_frames, overlap)
    seams = [f for s, f, e in plan_all if f > 0 and overlap > 0]
    in_seam = {i: f for f in seams for i in range(f - overlap, f)}
    blend_guide = []

    def finished(chunk, stats):
        _, first, end = chunk
        m["stats"][first:end] = stats
        m["chunks_done"] = sorted(set(m["chunks_done"]) | {first})
        m.setdefault("seams_done", [])
        for seam in seams:                                 # a seam is blended once both its chunks are done
            prev = max(f for s, f, e in plan_all if f < seam)
            if seam in m["seams_done"] or not {prev, seam} <= set(m["chunks_done"]):
                continue
            if not blend_guide:
                blend_guide.append(Guide(seq, coarse.model(device), fine.model(device), scale))
            m["stats"][seam - overlap:seam] = [dict(m["stats"][i], **st) for i, st in zip(
                range(seam - overlap, seam), blend_seam(out, blend_guide[0], seam, overlap, m["origin"]))]
            m["seams_done"] = sorted(set(m["seams_done"]) | {seam})
        done = set()
        for s, f, e in plan_all:
            if f in m["chunks_done"]:
                done.update(i for i in range(f, e) if i not in in_seam or in_seam[i] in m["seams_done"])
        m["frames_written"] = next(i for i in range(frames + 1) if i not in done)
        m["complete"] = m["frames_written"] == frames
        atomic_write_json(out / "manifest.json", m)
        for seam in m["seams_done"]:                       # recorded: the staged halves are no longer needed
            for i in range(seam - overlap, seam):
                for kind in ("tail", "head"):
                    staging_path(out, kind, i).unlink(missing_ok=True)
        if progress is not None:
            for i in range(first, end):
                progress(i, m["stats"][i])

    if workers == 0 and scheduler is None:
        for chunk in plan:
            finished(chunk, run_chunk(*args, *chunk, stop_after=stop_after, overlap=overlap, frames=frames))
        return m
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0")
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        futures = {client.submit(run_chunk, *args, *chunk, threads=1, overlap=overlap, frames=frames, pure=False): chunk
                   for chunk in plan}
        for fut in as_completed(futures):
            finished(futures[fut], fut.result())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return m
