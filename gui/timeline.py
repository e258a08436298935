"""The strip under the timeline's slider: what each frame of the sequence shown is, in colour.

Open3D's slider draws one track colour, so the strip beside it carries what the
slider cannot: the frames an accept in progress is about to replace (stale,
:func:`gui.state.is_stale`), the keyframes of the accepted edits and the frame
of the edit in progress. It spans the slider's frame, frame i taking the
columns ``[i·W/n, (i+1)·W/n)``; a keyframe is drawn at least
:data:`MIN_MARK_PX` wide so that it stays visible on long sequences.
"""
from __future__ import annotations

import numpy as np

from . import state as S

EMPTY = (38, 38, 40)            # no sequence loaded
WRITTEN = (84, 110, 150)        # a frame of the sequence shown
STALE = (255, 153, 26)          # being re-simulated by the accept in progress (the stale label's colour)
ACCEPTED = (70, 200, 100)       # the keyframe of an accepted edit
PENDING = (245, 215, 60)        # the keyframe of the edit in progress
MIN_MARK_PX = 3
HEIGHT_EM = 0.5


def marks(state: S.EditorState) -> tuple:
    """What the strip shows of ``state``: (frames, stale_from, accepted keyframes, pending keyframe)."""
    if not state.loaded:
        return (0, None, (), None)
    n = state.n_frames
    stale = state.stale_from if state.stale_from is not None and state.stale_from < n else None
    keys = tuple(sorted({int(a.edit["frame"]) for a in state.accepted if int(a.edit["frame"]) < n}))
    pending = state.edit.frame if state.edit is not None and state.edit.frame < n else None
    return (n, stale, keys, pending)


def strip(what: tuple, width: int, height: int) -> np.ndarray:
    """The strip's pixels, (height, width, 3) uint8, for ``what`` = :func:`marks`."""
    n, stale, keys, pending = what
    width, height = max(int(width), 1), max(int(height), 1)
    row = np.empty((width, 3), np.uint8)
    if n == 0:
        row[:] = EMPTY
        return np.broadcast_to(row, (height, width, 3)).copy()
    frame = np.arange(width) * n // width          # the frame each column shows
    row[:] = WRITTEN
    if stale is not None:
        row[frame >= stale] = STALE
    for k, colour in [(k, ACCEPTED) for k in keys] + ([(pending, PENDING)] if pending is not None else []):
        a, b = k * width // n, (k + 1) * width // n
        if b - a < MIN_MARK_PX:                    # centred on the frame's columns, inside the strip
            a = min(max((a + b - MIN_MARK_PX) // 2, 0), max(width - MIN_MARK_PX, 0))
            b = a + MIN_MARK_PX
        row[a:b] = colour
    return np.broadcast_to(row, (height, width, 3)).copy()
