"""A resumable edit run (``edit_sequence(..., resume=True)``, liquidctl/journal.py): interrupted in a
guided window or in the frames resumed after it, and taken up again, it writes the frames of a run never
interrupted, byte for byte, on a scene whose particles are matched by id (a source, a sink, a moving
paddle). The second edit re-simulates frames the first one wrote, so the frames it starts from must
survive its interruption."""
import json
import subprocess
import sys

import pytest

from liquidctl.edit import edit_sequence
from liquidctl.journal import JOURNAL
from liquidctl.session import load_session
from liquidctl.simulate import sequence_model
from sim.sequence import Sequence

from test_edit_motion import _one_thread, parent  # noqa: F401 (fixtures: one thread, the motion scene's sequence)

FIRST = {"frame": 4, "kind": "drag", "from": [0.3, 0.27], "to": [0.3, 0.35],
         "params": {"window": 2, "max_iter": 20}}
SECOND = {"frame": 7, "kind": "drag", "from": [0.25, 0.27], "to": [0.2, 0.34],
          "params": {"window": 3, "max_iter": 20}}
# by the sink: its window's frames hold other particle counts than the first edit's (the review's case)
BY_SINK = {"frame": 7, "kind": "drag", "from": [0.85, 0.2], "to": [0.95, 0.05],
           "params": {"window": 3, "max_iter": 20}}


def session(parent, tmp_path, edits):
    p = tmp_path / "s.json"
    p.write_text(json.dumps({"version": 1, "edits": edits}))
    seq = Sequence.open(parent)
    scene, model = sequence_model(seq)
    return load_session(p, model, seq.frames_written, scene.fps)


class Stop(KeyboardInterrupt):
    pass


def stop_at(stage, frame, seen):
    def progress(s, j):
        if s != "edit":
            seen.append((s, j))
        if (s, j) == (stage, frame):
            raise Stop
    return progress


def frame_bytes(seq):
    return [f.read_bytes() for f in sorted((seq / "frames").iterdir())]


def dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.mark.parametrize("second", [SECOND, BY_SINK], ids=["second", "by-sink"])
def test_an_interrupted_run_resumes_to_the_frames_of_one_never_interrupted(parent, tmp_path, second):
    seq = Sequence.open(parent)
    whole = edit_sequence(seq, session(parent, tmp_path, [FIRST, second]), tmp_path / "whole", "full")
    edit_sequence(seq, session(parent, tmp_path, [FIRST]), tmp_path / "first", "full")
    counts = [s["particles"] for s in Sequence.open(tmp_path / "whole").manifest["stats"]]
    out = tmp_path / "out"

    seen = []
    with pytest.raises(Stop):        # in the frames resumed after the first edit's window
        edit_sequence(seq, session(parent, tmp_path, [FIRST, second]), out, "full",
                      progress=stop_at("resimulate", 6, seen), resume=True)
    assert seen[-1] == ("resimulate", 6) and not out.exists()
    left = list(tmp_path.glob(".out.partial-*"))
    assert len(left) == 1 and (left[0] / JOURNAL).is_file()

    seen = []
    with pytest.raises(Stop):        # in the second edit's window, over frames the first edit wrote
        edit_sequence(seq, session(parent, tmp_path, [FIRST, second]), out, "full",
                      progress=stop_at("guided", 6, seen), resume=True)
    # the first edit's window was not simulated again; its resumed frames were, from its keyframe
    assert seen[:3] == [("kept", 3), ("kept", 4), ("resimulate", 5)] and seen[-1] == ("guided", 6)

    # what a kill can leave: a torn temporary, a torn copy of a parent frame in the final linking, and a
    # partial directory renamed by a run taking it up that was killed before it marked it as its own
    left = next(tmp_path.glob(".out.partial-*"))
    (left / ".journal.json.12345.abcd.tmp").write_text("{")
    (left / "frames" / "000000.npz").write_bytes(b"torn")
    left.rename(tmp_path / f".out.partial-{dead_pid()}")
    seen = []
    rep = edit_sequence(seq, session(parent, tmp_path, [FIRST, second]), out, "full",
                        progress=stop_at(None, None, seen), resume=True)
    # the first edit was done: its frames are counted as kept, then the second's window goes on
    assert seen == [("kept", k) for k in (3, 4, 5, 6, 7, 8, 5, 6)] + [("guided", 7), ("resimulate", 8)]
    if second is BY_SINK:        # the case where each edit's frames hold their own particle counts
        first = [s["particles"] for s in Sequence.open(tmp_path / "first").manifest["stats"]]
        assert counts[5:8] != first[5:8]
    # the report of an edit taken up says after which frame (the first edit's from the second run)
    assert [e.get("resumed_after_frame") for e in rep["edits"]] == [4, 6]
    assert not any("resumed_after_frame" in e for e in whole["edits"])
    assert [e["changed_frames"] for e in rep["edits"]] == [e["changed_frames"] for e in whole["edits"]]
    assert frame_bytes(out) == frame_bytes(tmp_path / "whole")
    assert not list(tmp_path.glob(".out.partial-*"))
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in (tmp_path / "whole").iterdir())
    saved = json.loads((out / "session.json").read_text())
    assert saved == json.loads((tmp_path / "whole" / "session.json").read_text())
    def untimed(seq):
        return [{k: v for k, v in st.items() if k != "seconds"} for st in Sequence.open(seq).manifest["stats"]]

    assert Sequence.open(out, require_complete=True) and untimed(out) == untimed(tmp_path / "whole")


def test_another_runs_partial_is_not_taken_up_and_an_error_leaves_nothing(parent, tmp_path):
    seq = Sequence.open(parent)
    with pytest.raises(Stop):
        edit_sequence(seq, session(parent, tmp_path, [FIRST]), tmp_path / "out", "full",
                      progress=stop_at("guided", 4, []), resume=True)
    assert len(list(tmp_path.glob(".out.partial-*"))) == 1
    seen = []
    # other edits: the interrupted run's frames are not theirs; its folder is removed as stale
    edit_sequence(seq, session(parent, tmp_path, [SECOND]), tmp_path / "out", "full",
                  progress=stop_at(None, None, seen), resume=True)
    assert seen[0] == ("guided", 5) and not list(tmp_path.glob(".out.partial-*"))

    def fail(s, j):
        raise RuntimeError("a bug")

    with pytest.raises(RuntimeError):
        edit_sequence(seq, session(parent, tmp_path, [FIRST]), tmp_path / "bad", "full", progress=fail,
                      resume=True)
    assert not list(tmp_path.glob(".bad.partial-*"))
