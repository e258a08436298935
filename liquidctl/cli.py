"""The ``liquidctl`` command line (see README and docs/cli.md).

Exit codes: 0 success, 2 bad input (one line naming the file and field),
1 internal error.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path

# no torch at import: `liquidctl -h`, `scenes` and a bad flag answer without loading it (each
# command imports what it needs)
from sim.allocator import keep_freed_memory
from sim.builtins import builtin_description, builtin_grid, builtin_names
from sim.errors import SceneError, SimulationError
from sim.sequence import Sequence, SequenceError, frame_name

from .errors import InputError, PatchError, SessionError, Terminated
from .outputs import OutputError, check_out

MAX_IMAGE = 8192            # --width / --height, pixels (the offscreen renderer's buffers)


def check_device(name: str) -> str:
    """``cpu``, ``cuda`` or ``cuda:N`` of a GPU that is there (InputError otherwise)."""
    import torch

    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        raise InputError(f"--device: unknown device {name!r}; use cpu or cuda[:N]") from None
    if dev.type == "cpu":
        return name
    if dev.type != "cuda":
        raise InputError(f"--device: {name!r} is not supported; use cpu or cuda[:N]")
    if not torch.cuda.is_available():
        raise InputError(f"--device: {name} requested but CUDA is not available")
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise InputError(f"--device: {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return name


def _progress_bar(total: int, initial: int, desc: str):
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, desc=desc, unit="frame", disable=not sys.stderr.isatty(),
                leave=False)


def cmd_scenes(args) -> int:
    for name in builtin_names():
        grid = "x".join(map(str, builtin_grid(name)))
        print(f"{name:10s} {grid:12s} {builtin_description(name)}")
    return 0


def cmd_simulate(args) -> int:
    import time

    import torch

    from sim.scene import load_scene

    from .simulate import check_resume, simulate

    if args.resolution is not None and args.resolution < 2:
        raise InputError(f"--resolution: must be >= 2, got {args.resolution}")
    if args.frames is not None and args.frames < 1:
        raise InputError(f"--frames: must be >= 1, got {args.frames}")
    resuming = args.resume and (Path(args.out) / "manifest.json").exists()
    frames = args.frames
    if resuming and frames is None:          # the run's own length: only an explicit --frames changes it
        frames = Sequence.open(args.out).manifest["frames"]
    # the overrides apply before the scene is validated: a built-in at the paper's grid may not fit here
    scene = load_scene(args.scene, args.resolution, frames)
    check_device(args.device)
    check_out(args.out)
    if not resuming:                         # refused before the scene's summary, not after it
        Sequence.check_new(args.out)
    else:
        check_resume(scene, Path(args.out))
    from sim.scene import seed_particles
    n = seed_particles(scene).x.shape[0]
    print(f"{scene.name}: {scene.dim}D grid {'x'.join(map(str, scene.shape))} "
          f"({int(torch.tensor(scene.shape).prod())} cells, dx {scene.dx:g} m), "
          f"{n} particles, {scene.frames} frames at {scene.fps:g} fps")
    start = Sequence.open(args.out).frames_written if resuming else 0
    bar = _progress_bar(scene.frames, start, scene.name)
    t0 = time.perf_counter()
    iters, secs = [], []

    def progress(i, st):
        bar.update(1)
        iters.extend(st["pressure_iterations"])
        if i > 0:
            secs.append(st["seconds"])
        bar.set_postfix(s_per_frame=f"{st['seconds']:.2f}", cg=max(st["pressure_iterations"], default=0))

    try:
        simulate(scene, Path(args.out), args.device, args.resume, progress)
    finally:                                 # a refusal's one line comes after a closed bar
        bar.close()
    mean_it = sum(iters) / len(iters) if iters else 0
    spf = sum(secs) / len(secs) if secs else 0
    done = scene.frames - start
    resumed = f" (resumed at frame {start}; {done} simulated)" if start else ""
    print(f"wrote {args.out}: {scene.frames} frames{resumed}, {done} in {time.perf_counter() - t0:.1f} s, "
          f"{spf:.2f} s/frame, {len(iters)} sub-steps, pressure CG iterations mean {mean_it:.1f} max {max(iters, default=0)}")
    return 0


def cmd_info(args) -> int:
    if _is_levelset_dir(args.seq):
        return cmd_info_levelset(args)
    import json

    from .camera import default_camera
    from .simulate import sequence_model

    seq = Sequence.open(args.seq)
    m = seq.manifest
    scene, _ = sequence_model(seq)                   # the scene it names must be valid and match the grid
    missing = seq.missing_frames()
    if missing:
        raise SequenceError(seq.path / "frames" / frame_name(missing[0]), "frame",
                            f"missing ({len(missing)} of the {seq.frames_written} frames the manifest lists)")
    print(f"{args.seq}: {m['dim']}D {m.get('scene_name', '?')}, grid {'x'.join(map(str, m['grid_shape']))}, "
          f"dx {m['dx']:g} m, {m['frames_written']}/{m['frames']} frames at {m['fps']:g} fps"
          f"{'' if m['complete'] else ' (incomplete)'}")
    if m.get("parent"):
        print(f"parent: {m['parent']}")
        edits = _edit_count(seq)
        if edits is not None:
            print(f"edits: {edits} ({m.get('edit_mode', '?')} mode; `liquidctl report {args.seq}` for their numbers)")
    if seq.frames_written:
        f = seq.read_frame(seq.frames_written - 1)
        print(f"particles (last frame): {f['x'].shape[0]}")
    def number(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    stats = [(k, s) for k, s in enumerate(m.get("stats", [])) if k and s and number(s.get("seconds"))]
    if stats:
        spf = sum(s["seconds"] for _, s in stats) / len(stats)
        its = [i for _, s in stats if isinstance(s.get("pressure_iterations"), list)
               for i in s["pressure_iterations"] if number(i)]
        # the most sub-steps a frame took, and where: a fast splash (or a violent edit's re-simulated
        # frames, which record their own) is where a sequence's time goes
        steps = [(s["substeps"], k) for k, s in stats if number(s.get("substeps"))]
        most = ""
        if steps:
            n, k = max(steps, key=lambda nk: (nk[0], -nk[1]))          # the first frame with the most
            most = f", sub-steps mean {sum(c for c, _ in steps) / len(steps):.1f} (most {n}, frame {k})"
        print(f"simulation: {spf:.2f} s/frame{most}, pressure iterations mean {sum(its) / max(len(its), 1):.1f}")
    if m["dim"] == 3:                # what a hand-written screen stroke needs (docs/formats.md)
        print("camera (render's default; a session's screen edits take it): "
              + json.dumps(default_camera(3, scene.size).to_json()))
    return 0


def _edit_count(seq: Sequence) -> int | None:
    """How many edits made an edited sequence (its report.json), None where that file is absent or unreadable
    (``info`` describes the frames; ``report`` is the command that checks the report)."""
    import json

    try:
        edits = json.loads((seq.path / "report.json").read_text()).get("edits")
    except (OSError, ValueError, AttributeError):
        return None
    return len(edits) if isinstance(edits, list) else None


def _is_levelset_dir(path) -> bool:
    from .highres import is_levelset_dir
    return is_levelset_dir(path)


def cmd_info_levelset(args) -> int:
    from .highres import open_levelset_dir

    m = open_levelset_dir(args.seq)
    print(f"{args.seq}: level-set volumes ({m.get('dim', len(m['grid_shape']))}D {m.get('scene_name', '?')}), grid "
          f"{'x'.join(map(str, m['grid_shape']))}, dx {m['dx']:g} m, {m['frames_written']}/{m['frames']} frames "
          f"at {m['fps']:g} fps{'' if m['complete'] else ' (incomplete)'}")
    print(f"scale: {m['scale']} x the guide, band {m.get('band', '?')} guide cells, strength {m.get('strength', '?')} /s")
    print(f"guide: {m['guide']}")
    stats = [s for s in m.get("stats", []) if s]
    if stats:
        moving = stats[1:] or stats
        print(f"simulation: {sum(s['simulate_seconds'] for s in moving) / len(moving):.2f} s/frame, distance to the "
              f"guide's surface mean {sum(s['guide_distance_cells'] for s in stats) / len(stats):.2f} guide cells")
    return 0


def cmd_highres(args) -> int:
    import time

    import torch

    from .highres import highres, parse_scale, prepare

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"--device: {args.device} requested but CUDA is not available")
    if not args.band >= 0:
        raise InputError(f"--band: must be >= 0 guide cells, got {args.band}")
    if not args.strength >= 0:
        raise InputError(f"--strength: must be >= 0 (1/s), got {args.strength}")
    scale = parse_scale(args.scale)
    seq, coarse, fine, previous = prepare(args.seq, scale, args.out, args.device, args.resume)
    start = previous["frames_written"] if previous else 0
    from .highres import run_frames
    frames = run_frames(seq, args.frames)
    print(f"{seq.manifest.get('scene_name', coarse.name)}: guide {'x'.join(map(str, coarse.shape))} -> {'x'.join(map(str, fine.shape))} "
          f"(scale {scale}, dx {fine.dx:g} m), {frames} frames, band {args.band:g} guide cells, "
          f"strength {args.strength:g}/s")
    bar = _progress_bar(frames, start, f"highres x{scale}")
    t0 = time.perf_counter()
    secs, dist = [], []

    def progress(i, st):
        bar.update(1)
        if i > 0:
            secs.append(st["simulate_seconds"])
        dist.append(st["guide_distance_cells"])
        bar.set_postfix(s_per_frame=f"{st['seconds']:.2f}", guide_cells=f"{st['guide_distance_cells']:.2f}")

    if args.chunk_frames is None:
        if args.overlap is not None or args.workers or args.scheduler:
            raise InputError("--chunk-frames: --overlap, --workers and --scheduler need --chunk-frames")
        highres(args.seq, scale, args.out, band=args.band, strength=args.strength, device=args.device,
                resume=args.resume, progress=progress, frames=args.frames, particles=args.particles)
    else:
        if args.particles:
            # a cross-faded seam frame is a blend of two chunks' level sets: no particle set makes it
            raise InputError("--particles: not with --chunk-frames (the seams' frames blend two chunks' level "
                             "sets, which no one set of particles gives); run without chunks to keep particles")
        from .highres_chunks import highres_chunked
        if args.workers and args.scheduler:
            raise InputError("--workers: give either --workers N or --scheduler tcp://HOST:PORT")
        overlap = min(5, max(args.chunk_frames - 1, 0)) if args.overlap is None else args.overlap
        highres_chunked(args.seq, scale, args.out, args.chunk_frames, overlap,
                        workers=args.workers, scheduler=args.scheduler, band=args.band, strength=args.strength,
                        device=args.device, resume=args.resume, progress=progress, frames=args.frames)
    bar.close()
    resumed = f" (resumed at frame {start})" if previous else ""
    spf = sum(secs) / len(secs) if secs else 0.0
    print(f"wrote {args.out}: {frames} level sets{resumed} in {time.perf_counter() - t0:.1f} s, {spf:.2f} s/frame, "
          f"distance to the guide's surface mean {sum(dist) / max(len(dist), 1):.2f} guide cells")
    return 0


def parse_range(text: str, n: int) -> range:
    """'A:B[:S]' (python slice of frame indices) or 'K' → range, validated against n frames."""
    try:
        parts = [int(p) if p else None for p in text.split(":")]
    except ValueError:
        raise InputError(f"--frames: expected A:B[:STEP] or K, got {text!r}") from None
    if len(parts) == 1:
        parts = [parts[0], parts[0] + 1]
    if len(parts) > 3:
        raise InputError(f"--frames: expected A:B[:STEP] or K, got {text!r}")
    if len(parts) == 3 and parts[2] == 0:
        raise InputError(f"--frames: the step of {text!r} must not be 0")
    r = range(n)[slice(*parts)]
    if len(r) == 0:
        raise InputError(f"--frames: {text!r} selects no frame of 0..{n - 1}")
    return r


def cmd_render(args) -> int:
    from .render_sequence import render_levelset, render_sequence

    from sim.limits import memory_problem

    given = _camera_json(args)
    # the image size: the flags, else the size a --camera object carries (the image its pixels were
    # picked on), else 960 × 540
    for key in ("width", "height"):
        flag = f"--{key}"
        if getattr(args, key) is None:
            v = given.get(key, 960 if key == "width" else 540)
            if key in given:
                flag = f"--camera: {key}"
            if not isinstance(v, int) or isinstance(v, bool):
                raise InputError(f"{flag}: must be a whole number of pixels, got {v!r}")
            setattr(args, key, v)
        if not 1 <= getattr(args, key) <= MAX_IMAGE:
            raise InputError(f"{flag}: must be in 1..{MAX_IMAGE} pixels, got {getattr(args, key)}")
    problem = memory_problem(64.0 * args.width * args.height, f"a {args.width}x{args.height} image")
    if problem:
        raise InputError(f"--width: {problem}")
    out = Path(args.out)
    if out.suffix.lower() not in ("", ".png", ".mp4") and not out.is_dir():
        raise InputError(f"--out: {out}: unknown extension {out.suffix!r}; give a directory (PNG frames), "
                         f"FILE.png or FILE.mp4")
    levelset = _is_levelset_dir(args.seq)
    if levelset:
        from .highres import open_levelset_dir

        m = open_levelset_dir(args.seq)
        if args.mode != "surface":
            raise InputError(f"--mode: {args.seq} holds level sets, not particles; only surface renders it")
        n, dim, src = int(m["frames_written"]), len(m["grid_shape"]), Path(args.seq)
    else:
        seq = Sequence.open(args.seq)
        n, dim, src = seq.frames_written, int(seq.manifest["dim"]), seq.path
    check_out(out, directory=out.suffix.lower() not in (".png", ".mp4"), inputs=[src])
    if n == 0:
        raise InputError(f"{args.seq}: frames: the sequence has no frames")
    frames = parse_range(args.frames, n) if args.frames else range(n)
    if out.suffix.lower() == ".png" and len(frames) != 1:
        raise InputError(f"--frames: {out.name} holds one frame but "
                         + (f"{args.frames!r} selects {len(frames)}" if args.frames else
                            f"the sequence has {len(frames)}; pick one with --frames K")
                         + " (or give a directory or FILE.mp4)")
    camera = render_camera(args, dim, given)
    bar = _progress_bar(len(frames), 0, "render")
    try:
        if levelset:
            out = render_levelset(src, m, out, frames, width=args.width, height=args.height, camera=camera,
                                  progress=lambda i: bar.update(1))
        else:
            out = render_sequence(seq, out, frames, mode=args.mode, width=args.width, height=args.height,
                                  camera=camera, progress=lambda i: bar.update(1))
    finally:
        bar.close()
    print(f"wrote {out} ({len(frames)} frame{'s' if len(frames) != 1 else ''})")
    if out.suffix.lower() not in (".png", ".mp4"):
        _note_earlier(out, r"\d{6}\.png", [f"{i:06d}.png" for i in frames])
    return 0


def _note_earlier(out, pattern: str, written) -> None:
    from .outputs import earlier_files, earlier_note

    note = earlier_note(out, earlier_files(out, pattern, written))
    if note:
        print(note)


def _camera_json(args) -> dict:
    """The object of ``render --camera`` (inline JSON or a file), {} without one."""
    import json

    if not args.camera:
        return {}
    text = args.camera
    if not text.lstrip().startswith(("{", "[")):      # inline JSON, else a file
        try:
            text = Path(text).read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(f"--camera: {args.camera}: cannot read: {e}") from None
    try:
        given = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"--camera: not JSON ({e})") from None
    if not isinstance(given, dict):
        raise InputError("--camera: must be a JSON object with eye, target, up, fov_deg")
    return given


def render_camera(args, dim: int, given: dict):
    """The camera of ``render``: the --camera object ``given`` (as in sessions) and/or --eye/--target/
    --up/--fov over it, or None for the default view (see README). Its size is --width × --height."""
    from .camera import Camera
    from .session import _camera

    given = dict(given)
    for key, flag in (("eye", args.eye), ("target", args.target), ("up", args.up)):
        if flag is not None:
            given[key] = flag
    if args.fov is not None:
        given["fov_deg"] = args.fov
    if not given:
        return None
    if dim != 3:
        raise InputError("--camera: 2D sequences are drawn straight on; a camera is for 3D")
    given.setdefault("up", [0.0, 1.0, 0.0])
    given["width"], given["height"] = args.width, args.height
    missing = [k for k in ("eye", "target") if k not in given]
    if missing:
        raise InputError(f"--camera: needs {' and '.join(missing)} (metres)")
    try:
        return Camera(**_camera("--camera", "camera", given))
    except SessionError as e:
        raise InputError(f"--camera: {e.where.removeprefix('camera.')}: {e.message}") from None


def cmd_export(args) -> int:
    from .export import check_format, export_files, export_usd, open_source

    fmt = args.format.lower()
    out = Path(args.out)
    src = open_source(args.seq)
    check_format(fmt, out, src, args.surface)
    check_out(out, directory=fmt != "usd", inputs=[src.path])
    frames = parse_range(args.frames, src.frames) if args.frames else range(src.frames)
    bar = _progress_bar(len(frames), 0, f"export {fmt}")
    try:
        if fmt == "usd":
            export_usd(src, out, frames, args.surface, progress=lambda i: bar.update(1))
            what = "one USD stage"
        else:
            names = export_files(src, fmt, out, frames, args.surface, progress=lambda i: bar.update(1))
            what = f"{len(names)} file{'s' if len(names) != 1 else ''}"
    finally:
        bar.close()
    print(f"wrote {out} ({what}, {len(frames)} frame{'s' if len(frames) != 1 else ''})")
    if fmt != "usd":
        _note_earlier(out, rf"(points|surface|solids)(_\d{{6}})?\.{fmt}", names)
    return 0


def cmd_edit(args) -> int:
    from .edit import edit_sequence, planned_frames, sequence_model
    from .session import load_session

    seq = Sequence.open(args.seq, require_complete=True)
    _, model = sequence_model(seq)
    session = load_session(args.session, model, seq.frames_written, float(seq.manifest["fps"]))
    if Path(args.out).exists():
        raise SequenceError(args.out, "out", "exists (an edit never overwrites; choose a new --out)")
    check_out(args.out, inputs=[seq.path])
    for k in range(seq.frames_written):              # every input frame is checked before any work
        seq.read_frame(k)
    mode = "keyframe" if args.keyframe_only else "preview" if args.no_resimulate else "full"
    n_edits = len(session.edits)
    # the bar counts the frames the edits write (keyframes, re-simulated window and resumed frames)
    bar = _progress_bar(planned_frames(session, seq.frames_written, mode), 0, f"edit 1/{n_edits}")
    done = [0]

    def progress(stage, rep):
        if stage in ("guided", "kept", "restore", "resimulate"):
            bar.update(1)
            return
        if mode != "full":
            start, key = rep.get("window", [0, 1])
            bar.update(1 if mode == "keyframe" else max(1, key - start))
        done[0] += 1
        bar.set_description(f"edit {min(done[0] + 1, n_edits)}/{n_edits}")
        extra = ""
        if "guided_distance_to_keyframe" in rep:
            real = rep.get("realised_fraction")
            extra = (f", guided keyframe within {rep['guided_distance_to_keyframe']:.2f} cells of the edit "
                     f"(parent {rep['parent_distance_to_keyframe']:.2f})"
                     + ("" if real is None else f", {100 * real:.0f}% of the designed change realised"))
        rr = rep.get("restore")
        if rr is not None and rr["surface_max"]:          # (none when the keyframe is the last frame)
            extra += (f", restored to the parent from frame {rr['splice']} (surface within "
                      f"{rr['surface_max'][-1]:.2f} cells)" if rr["splice"] is not None else
                      f", not restored within {rr['frames']} frames (surface {rr['surface_max'][-1]:.2f} cells off, "
                      f"tolerance {rr['tolerance_cells']:g}): re-simulated to the end")
        if rep.get("resolved_on_new_frames"):
            extra += ", re-solved on the frame an edit applied before it re-simulated"
        if rep["kind"] == "velocity":
            vec = lambda c: "(" + ", ".join(f"{a:.3g}" for a in c) + ")"
            print(f"edit {rep['edit']} (frame {rep['frame']}, velocity): {rep['status']}, {rep['rounds']} projections, "
                  f"{rep['region_particles']} particles in the region moving {vec(rep['region_velocity_before'])} -> "
                  f"{vec(rep['region_velocity_after'])} m/s (target {vec(rep['target'])}, "
                  f"{100 * rep['achieved_fraction']:.0f}% of the change), divergence-free to "
                  f"{rep['divergence_after']:.2g}/s (blend {rep['divergence_blend']:.2g}/s), "
                  f"{rep['velocity_ms']:.0f} ms{extra}", flush=True)
            return
        if rep.get("status") == "replayed":
            solve = "replayed from its stored solution (no solve)"
        else:
            solve = (f"{rep.get('status')}, {rep.get('iterations', 0)} iterations, objective "
                     f"{rep.get('objective_before', 0):.4g} -> {rep.get('objective_after', 0):.4g}, "
                     f"solve {rep.get('solve_ms', 0):.0f} ms")
        if rep.get("design_grid"):
            solve += f" on the {rep['design_grid']} design grid" + (
                f" ({rep['design_particles']} particles)" if "design_particles" in rep else "")
        print(f"edit {rep['edit']} (frame {rep['frame']}, {rep['kind']}): {solve}, "
              f"warp {rep['warp_ms']:.0f} ms, volume change {100 * rep['volume_change']:+.2f}%{extra}", flush=True)

    report = edit_sequence(seq, session, Path(args.out), mode, progress, require_success=True, resume=args.resume)
    bar.close()
    failed = [r["edit"] for r in report["edits"] if str(r.get("status", "")).startswith("failed")]
    n = len(report["edits"])
    print(f"wrote {args.out} ({n} edit{'s' if n != 1 else ''}, {len(failed)} failed"
          f"{': ' + ', '.join(f'edits[{i}]' for i in failed) if failed else ''})")
    return 0


def cmd_import(args) -> int:
    from sim.scene import load_scene

    from .cache_import import import_cache, list_frames

    scene = load_scene(args.scene)
    files = list_frames(args.src)
    bar = _progress_bar(len(files), 0, "import")
    try:
        seq = import_cache(args.src, scene, args.fps, Path(args.out), progress=lambda i: bar.update(1))
    finally:
        bar.close()
    m = seq.manifest
    counts = [s["particles"] for s in m["stats"]]
    print(f"wrote {args.out}: {len(files)} frames at {m['fps']:g} fps from {args.src} ({files[0].suffix[1:]}), "
          f"{m['dim']}D grid {'x'.join(map(str, m['grid_shape']))} of {m['scene_name']}, "
          f"{min(counts)}{'' if min(counts) == max(counts) else '-' + str(max(counts))} particles, "
          f"velocities {'from the files' if m['imported']['velocities'] == 'files' else 'estimated from positions'}"
          f"{', particle ids kept' if 'id' in seq.read_frame(0) else ''}")
    return 0


def cmd_report(args) -> int:
    from .report import load_report, plot_report, report_table

    seq, rep = load_report(args.seq)
    if args.plot is not None:
        plot = Path(args.plot)
        if plot.suffix.lower() != ".png":
            raise InputError(f"--plot: {plot}: give a FILE.png")
        check_out(plot, "--plot", directory=False, inputs=[seq.path])
    parent = seq.manifest.get("parent")
    print(f"{args.seq}: {len(rep['edits'])} edit{'s' if len(rep['edits']) != 1 else ''} "
          f"({rep.get('mode', seq.manifest.get('edit_mode', '?'))} mode){f' of {parent}' if parent else ''}; "
          "times in ms")
    print(report_table(rep))
    if args.plot is not None:
        plot_report(rep, args.plot, title=str(args.seq))
        print(f"wrote {args.plot}")
    return 0


def cmd_reproduce(args) -> int:
    import time

    from . import reproduce as rp

    names = rp.check_request(args.name, args.all, args.resolution, args.full, args.frames, args.width)
    out = Path(args.out)
    check_out(out)
    if args.gallery:
        check_out(args.gallery, "--gallery")
    for name in names:                       # every scene and session is checked before any work
        rp.load(rp.SCENES[name], args.full, args.resolution, args.frames)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in names:
        t0 = time.perf_counter()
        rows += rp.reproduce(name, out, args.full, args.resolution, args.frames, args.width,
                             video=not args.no_video, gallery=args.gallery, progress=args.progress or args.full)
        print(f"{name}: done in {time.perf_counter() - t0:.1f} s ({out / name})", flush=True)
        rp.write_table(out, rows)
    print(rp.format_table(rows))
    print(f"wrote {out / 'table.json'}")
    short = rp.shortfall_lines(out, names) if args.check else []
    for line in short:
        print(f"check: {line}", file=sys.stderr)
    return 1 if short else 0


def cmd_gui(args) -> int:
    try:
        from gui.app import main as gui_main          # only this sub-command imports the GUI
    except ImportError as e:
        raise InputError(f"gui: the editor is not available ({e})") from None
    return gui_main(args.target, args.session)


class _Parser(argparse.ArgumentParser):
    """argparse with the CLI's contract: a usage error is one line and exit 2 (``liquidctl CMD -h`` has the usage)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} -h)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="liquidctl", description="Simulate and edit liquid animations.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("scenes", help="list the built-in scenes")
    s.set_defaults(func=cmd_scenes)
    s = sub.add_parser("simulate", help="simulate a scene into a sequence directory")
    s.add_argument("scene", help="built-in scene name or scene .toml file")
    s.add_argument("--out", required=True, help="output sequence directory")
    s.add_argument("--frames", type=int, help="number of frames (default: the scene's)")
    s.add_argument("--resolution", type=int, help="cells along the longest axis (overrides dx)")
    s.add_argument("--device", default="cpu", help="torch device: cpu (default) or cuda")
    s.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    s.set_defaults(func=cmd_simulate)
    s = sub.add_parser("info", help="describe a sequence")
    s.add_argument("seq")
    s.set_defaults(func=cmd_info)
    s = sub.add_parser("render", help="render a sequence or a level-set directory to PNG frames or an mp4")
    s.add_argument("seq", help="a sequence directory, or a level-set directory (liquidctl highres output)")
    s.add_argument("--out", required=True, help="a directory for PNGs, or FILE.mp4 / FILE.png")
    s.add_argument("--frames", help="frames A:B[:STEP] (B excluded), or one frame K (default: all; "
                                    "FILE.png needs exactly one)")
    s.add_argument("--mode", choices=("surface", "particles"), default="surface",
                   help="surface (default): the liquid's level set; particles: points coloured by speed")
    s.add_argument("--width", type=int, default=None,
                   help="image width, pixels (default: the --camera object's width, else 960)")
    s.add_argument("--height", type=int, default=None,
                   help="image height, pixels (default: the --camera object's height, else 540)")
    s.add_argument("--camera", help="3D: the view as a JSON object or file with eye, target, up, fov_deg "
                                    "(metres, degrees; the session's camera format; width/height come from "
                                    "--width/--height). Default: a three-quarter view of the whole domain")
    s.add_argument("--eye", type=float, nargs=3, metavar=("X", "Y", "Z"), help="3D: camera position, m")
    s.add_argument("--target", type=float, nargs=3, metavar=("X", "Y", "Z"), help="3D: point looked at, m")
    s.add_argument("--up", type=float, nargs=3, metavar=("X", "Y", "Z"), help="3D: up direction (default 0 1 0)")
    s.add_argument("--fov", type=float, help="3D: vertical field of view, degrees (default 45)")
    s.set_defaults(func=cmd_render)
    s = sub.add_parser("edit", help="apply an edit session to a sequence, writing a new sequence")
    s.add_argument("seq")
    s.add_argument("session", help="edit session JSON (docs/formats.md)")
    s.add_argument("--out", required=True, help="new sequence directory (never the input)")
    s.add_argument("--resume", action="store_true",
                   help="keep the run's work when it is interrupted, and take up an interrupted --resume run "
                        "of the same input, session and mode into --out where it stopped")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--keyframe-only", action="store_true", help="edit the keyframes only (no propagation)")
    g.add_argument("--no-resimulate", action="store_true",
                   help="preview: the keyframes and their blended windows, no re-simulation")
    s.set_defaults(func=cmd_edit)
    s = sub.add_parser("highres", help="guided high-resolution simulation of a sequence, writing EXR level sets")
    s.add_argument("seq", help="the guide: a complete (low-resolution) sequence")
    s.add_argument("--scale", required=True, help="integer refinement S >= 2 (the fine grid is S x finer)")
    s.add_argument("--out", required=True, help="new level-set directory")
    s.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    s.add_argument("--frames", type=int, help="only the guide's first N frames (default: all)")
    s.add_argument("--band", type=float, default=2.0,
                   help="free layer under the guide's surface, in guide cells (default 2)")
    s.add_argument("--strength", type=float, default=30.0,
                   help="rate (1/s) at which the bulk follows the guide's velocity (default 30)")
    s.add_argument("--device", default="cpu", help="torch device: cpu (default) or cuda")
    s.add_argument("--chunk-frames", type=int, help="simulate chunks of F frames independently")
    s.add_argument("--overlap", type=int, help="frames each chunk after the first starts early; its neighbour and it are cross-faded in "
                        "phi over them (default 5, at most chunk-frames - 1)")
    s.add_argument("--particles", action="store_true",
                   help="also keep each frame's fine particles as DIR/particles/NNNNNN.npz (not with chunks)")
    s.add_argument("--workers", type=int, default=0, help="run the chunks on a local dask cluster of N processes")
    s.add_argument("--scheduler", help="run the chunks on a dask scheduler at tcp://HOST:PORT")
    s.set_defaults(func=cmd_highres)
    s = sub.add_parser("import", help="import a directory of per-frame particle files (PLY, npy, npz) as a sequence")
    s.add_argument("src", help="directory of particle files numbered like frames (one format)")
    s.add_argument("--scene", required=True, help="scene name or .toml giving the domain and the solids")
    s.add_argument("--fps", required=True, type=float, help="frame rate of the files (frame k is time k/fps)")
    s.add_argument("--out", required=True, help="new sequence directory")
    s.set_defaults(func=cmd_import)
    s = sub.add_parser("report", help="the edit report of an edited sequence, as a table (and a plot)")
    s.add_argument("seq", help="a sequence written by `liquidctl edit`")
    s.add_argument("--plot", help="also draw the report into FILE.png (objective per LM iteration, time per "
                                  "stage, volume change per edit)")
    s.set_defaults(func=cmd_report)
    s = sub.add_parser("export", help="export a sequence or level-set directory as USD, PLY or OBJ")
    s.add_argument("seq", help="a sequence directory, or a level-set directory (liquidctl highres output)")
    s.add_argument("--format", required=True, help="usd (one stage), ply or obj (one file per frame)")
    s.add_argument("--out", required=True, help="usd: FILE.usd/.usda/.usdc; ply, obj: a directory")
    s.add_argument("--frames", help="frames A:B[:STEP] (B excluded), or one frame K (default: all)")
    s.add_argument("--surface", action="store_true",
                   help="also the liquid surface mesh per frame (always for level sets and obj)")
    s.set_defaults(func=cmd_export)
    s = sub.add_parser("reproduce", help="simulate, edit and render one of the paper's scenes (Table 1)")
    s.add_argument("name", nargs="?", help="washer, lighthouse, waterfall or spirits")
    s.add_argument("--all", action="store_true", help="all four scenes")
    s.add_argument("--full", action="store_true", help="the paper's Table 1 grids (default: a preview scale)")
    s.add_argument("--resolution", type=int, help="cells along the longest axis (default: the preview's)")
    s.add_argument("--frames", type=int, help="simulate only the first N frames (more than the last keyframe)")
    s.add_argument("--out", default="reproduce", help="output directory (default: ./reproduce)")
    s.add_argument("--width", type=int, default=640, help="width of each rendered view, pixels (default 640)")
    s.add_argument("--no-video", action="store_true", help="skip the side-by-side mp4")
    s.add_argument("--gallery", help="also write a small before/after PNG per scene into this directory")
    s.add_argument("--progress", action="store_true",
                   help="a line per frame simulated or edited, with its seconds (on with --full: hours of frames)")
    s.add_argument("--check", action="store_true",
                   help="exit 1 if an edit did not change its scene's measure the way it means (summary.json's "
                        "falls_short)")
    s.set_defaults(func=cmd_reproduce)
    s = sub.add_parser("gui", help="open the interactive editor on a sequence or a scene")
    s.add_argument("target", nargs="?", help="sequence directory, scene name or scene .toml")
    s.add_argument("--session", help="session JSON that Ctrl+S writes and each accepted edit autosaves")
    s.set_defaults(func=cmd_gui)
    return p


def _on_signal(signum, frame):
    """SIGINT / SIGTERM: stop further signals from interrupting the clean-up, then unwind."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt if signum == signal.SIGINT else Terminated


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    in_main = __name__ == "__main__" or argv is None
    if in_main:
        signal.signal(signal.SIGTERM, _on_signal)
        signal.signal(signal.SIGINT, _on_signal)
        keep_freed_memory()                     # paper-grid sub-steps' big temporaries (sim/allocator.py)
    try:
        rc = args.func(args)
        sys.stdout.flush()                      # a closed pipe shows here, not at interpreter exit
        return rc
    except (SceneError, SequenceError, SessionError, InputError, OutputError, PatchError) as e:
        print(f"liquidctl: error: {e}", file=sys.stderr)
        return 2
    except SimulationError as e:                # not the input's fault: exit 1, in one line, frames kept
        print(f"liquidctl: error: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:                     # `liquidctl info SEQ | head -1`: the reader left; so do we
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except OSError:
            pass
        return 141
    except OSError as e:
        if e.filename is None:
            raise
        print(f"liquidctl: error: {e.filename}: {e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("liquidctl: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print("liquidctl: terminated", file=sys.stderr)
        return 143


if __name__ == "__main__":
    sys.exit(main())
