"""bench/pose_bench.py on a small grid: its baselines (face velocities, push-out) agree bit for bit and it writes its JSON; bad flags
are argparse's exit 2."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import pose_bench  # noqa: E402


def test_pose_bench_runs_on_a_small_washer(tmp_path):
    out = tmp_path / "pose.json"
    r = pose_bench.main(["--resolution", "30", "--repeat", "2", "--threads", "1", "--out", str(out)])
    assert json.loads(out.read_text())["grid"] == r["grid"] == [30, 20, 4]
    assert len(r["ms"]["pose"]) == 2 and r["baseline_over_face_velocity"] > 0
    assert r["particles"] > 0 and 0 < r["near_fraction"] < 1 and len(r["ms"]["push_out_all"]) == 2


@pytest.mark.parametrize("argv", [["--repeat", "0"], ["--scene", "dam3d", "--resolution", "16"]])
def test_pose_bench_bad_flags_are_exit_2(tmp_path, argv, capsys):
    with pytest.raises(SystemExit) as e:
        pose_bench.main(argv + ["--out", str(tmp_path / "p.json")])
    assert e.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("pose_bench.py: error: ")
    assert not (tmp_path / "p.json").exists()
