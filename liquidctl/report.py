"""The edit report of an edited sequence (``liquidctl report``): a table and a picture.

``liquidctl edit`` writes ``report.json`` into the sequence it makes: per edit the LM solve (iterations,
objective before and after and, since this command exists, after every accepted step), the milliseconds of
each stage (preprocess + lifting, solve, post-warp, blend, guided re-simulation, resumed simulation), the
deformation's own volume change (mean Jacobian determinant − 1), the level set's volume change and, for a
full edit, how much of the designed change the guided keyframe realises; for a velocity edit (issue 13 §3)
its target, the region's mean velocity before and after, the fraction of the asked-for change achieved and
the divergence left (liquidctl/velocity_edit.py). This module reads and checks it
(:class:`~liquidctl.errors.InputError` naming the file and field), prints it as a table and plots it
(matplotlib, Agg backend: no display needed).
"""
from __future__ import annotations

import io
import json
import math
from pathlib import Path

from sim.sequence import Sequence, atomic_write_bytes

from .errors import InputError

# (key in report.json, column title, format) of the table
STAGES = (("preprocess_ms", "preprocess"), ("solve_ms", "solve"), ("warp_ms", "warp"), ("blend_ms", "blend"),
          ("velocity_ms", "velocity"), ("guided_ms", "guided"), ("resimulate_ms", "resimulate"))
NUMBERS = ("iterations", "objective_before", "objective_after", "gradient_norm", "volume_change",
           "levelset_volume_change", "realised_fraction", "total_ms", "achieved_fraction", "rounds",
           "divergence_blend", "divergence_after", "max_velocity_change", "far_velocity_change",
           "far_velocity_mean") + \
    tuple(k for k, _ in STAGES)
NULLABLE = ("realised_fraction",)         # null when the design moved no surface by more than a cell
VECTORS = ("target", "region_velocity_before", "region_velocity_after")      # a velocity edit's (m/s)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def load_report(path) -> tuple[Sequence, dict]:
    """The sequence at ``path`` and its checked ``report.json``: {"mode", "edits": [dict, …]} with every
    number field (when present) a finite number (or null where the edit writes one, :data:`NULLABLE`) and
    ``objective_history`` a list of them."""
    seq = Sequence.open(path)
    rpath = seq.path / "report.json"
    if not rpath.is_file():
        raise InputError(f"{rpath}: report.json: missing: {seq.path} has no edits (it is not the output of "
                         "`liquidctl edit`)")
    try:
        rep = json.loads(rpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{rpath}: report.json: unreadable: {e}") from None
    if not isinstance(rep, dict) or not isinstance(rep.get("edits"), list):
        raise InputError(f"{rpath}: edits: missing or not a list")
    if not rep["edits"]:
        raise InputError(f"{rpath}: edits: the report lists no edits")
    for i, e in enumerate(rep["edits"]):
        if not isinstance(e, dict):
            raise InputError(f"{rpath}: edits[{i}]: must be an object")
        for key in ("edit", "frame"):
            if not (isinstance(e.get(key), int) and not isinstance(e.get(key), bool)):
                raise InputError(f"{rpath}: edits[{i}].{key}: missing or not an integer")
        for key in NUMBERS:
            if key in e and not _is_num(e[key]) and not (e[key] is None and key in NULLABLE):
                raise InputError(f"{rpath}: edits[{i}].{key}: must be a finite number, got {e[key]!r}")
        hist = e.get("objective_history")
        if hist is not None and not (isinstance(hist, list) and all(_is_num(h) for h in hist)):
            raise InputError(f"{rpath}: edits[{i}].objective_history: must be a list of finite numbers")
    return seq, rep


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def report_table(rep: dict) -> str:
    """The report as an aligned text table, one row per edit in the order they were applied: LM iterations,
    the objective E before and after the solve, the stages' times (ms), the deformation's and the level
    set's volume change, the realised fraction and, for a velocity edit, the achieved fraction of the
    velocity change it asked for and its target (m/s), all per cent; ``-`` where the edit has no such number
    (a column that no edit has, such as the velocity ones in a session without velocity edits, is left out)."""
    head = ["edit", "frame", "kind", "status", "iterations", "E_before", "E_after"] + [t for _, t in STAGES] + \
           ["total", "volume%", "levelset%", "realised%", "achieved%", "target"]
    rows = []
    for e in rep["edits"]:
        pct = [None if e.get(k) is None else 100 * e[k] for k in ("volume_change", "levelset_volume_change",
                                                                    "realised_fraction", "achieved_fraction")]
        target = "-" if e.get("target") is None else "(" + ",".join(f"{c:.3g}" for c in e["target"]) + ")"
        rows.append([str(e["edit"]), str(e["frame"]), str(e.get("kind", "-")), str(e.get("status", "-")),
                     _fmt(e.get("iterations"), "d"), _fmt(e.get("objective_before"), ".4g"),
                     _fmt(e.get("objective_after"), ".4g")]
                    + [_fmt(e.get(k), ".0f") for k, _ in STAGES]
                    + [_fmt(e.get("total_ms"), ".0f"), _fmt(pct[0], "+.2f"), _fmt(pct[1], "+.2f"), _fmt(pct[2], ".0f"),
                       _fmt(pct[3], ".0f"), target])
    keep = [j for j, t in enumerate(head) if t in ("edit", "frame", "kind", "status") or any(r[j] != "-" for r in rows)]
    head, rows = [head[j] for j in keep], [[r[j] for j in keep] for r in rows]
    widths = [max(len(r[c]) for r in [head] + rows) for c in range(len(head))]
    left = {j for j, t in enumerate(head) if t in ("kind", "status", "target")}     # text columns
    lines = ["  ".join(c.ljust(w) if j in left else c.rjust(w) for j, (c, w) in enumerate(zip(r, widths)))
             for r in [head] + rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def plot_report(rep: dict, out, title: str = "") -> None:
    """Three panels into the PNG ``out`` (written atomically): the LM objective per iteration of each solved
    edit (log scale), the time of each stage per edit (stacked bars, s), and the volume change per edit
    (the deformation's and the level set's, %)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    from matplotlib.figure import Figure         # no pyplot: no global state, no display

    edits = rep["edits"]
    labels = [f"{e['edit']}: {e.get('kind', '?')} @{e['frame']}" for e in edits]
    fig = Figure(figsize=(13, 4), dpi=100, layout="constrained")
    ax_obj, ax_time, ax_vol = fig.subplots(1, 3)
    solved = False
    for e, lab in zip(edits, labels):
        hist = e.get("objective_history")
        if hist:
            ax_obj.plot(range(len(hist)), hist, marker="o", ms=3, label=lab)
            solved = True
    ax_obj.set(title="LM objective", xlabel="iteration", ylabel="E(θ)")
    if solved:
        ax_obj.set_yscale("log")
        ax_obj.legend(fontsize=8)
    else:
        ax_obj.text(0.5, 0.5, "no per-iteration objective recorded\n(replayed edits, or an older report)",
                    ha="center", va="center", transform=ax_obj.transAxes)
    pos = range(len(edits))
    bottom = [0.0] * len(edits)
    for key, name in STAGES:
        secs = [(e.get(key) or 0.0) / 1e3 for e in edits]
        if any(secs):
            ax_time.bar(pos, secs, bottom=bottom, label=name)
            bottom = [b + s for b, s in zip(bottom, secs)]
    ax_time.set(title="time per stage", ylabel="s", xticks=list(pos))
    ax_time.set_xticklabels(labels, rotation=20, ha="right", fontsize=8)
    ax_time.legend(fontsize=8)
    w = 0.4
    for off, key, name in ((-w / 2, "volume_change", "deformation (Jacobian)"),
                           (w / 2, "levelset_volume_change", "level set")):
        ax_vol.bar([p + off for p in pos], [100 * (e.get(key) or 0.0) for e in edits], width=w, label=name)
    ax_vol.axhline(0.0, color="k", lw=0.8)
    ax_vol.set(title="volume change per edit", ylabel="%", xticks=list(pos))
    ax_vol.set_xticklabels(labels, rotation=20, ha="right", fontsize=8)
    ax_vol.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(Path(out), buf.getvalue())
