"""bench/large_grid_bench.py on small grids: its baselines (a pose built afresh, face weights over the whole
grid) agree bit for bit with what the simulator does, and it writes its JSON;
bad flags are argparse's exit 2."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import large_grid_bench  # noqa: E402


@pytest.mark.parametrize("scene, grid", [("waterfall", [24, 40, 16]), ("washer", [30, 20, 4])])
def test_large_grid_bench_runs_on_small_grids(tmp_path, scene, grid):
    out = tmp_path / "large_grid.json"
    r = large_grid_bench.main(["--scene", scene, "--resolution", str(max(grid)), "--repeat", "2", "--threads", "1",
                             "--out", str(out)])
    assert json.loads(out.read_text())["grid"] == r["grid"] == grid
    assert len(r["ms"]["pose_afresh"]) == 2 and 0 < r["fluid_cells"] < r["cells"] and r["particles"] > 0
    assert all(len(r["ms"][f"{k}_now"]) == 2 and r[f"{k}_before_over_now"] > 0 for k in large_grid_bench.PAIRS)
    # the waterfall's liquid sits in the top box and takes a window, the washer's fills its grid
    assert (r["window"] is not None) == (scene == "waterfall") == (len(r["ms"].get("step_window", [])) == 2)


@pytest.mark.parametrize("argv", [["--repeat", "0"], ["--scene", "dam3d", "--resolution", "16"]])
def test_large_grid_bench_bad_flags_are_exit_2(tmp_path, argv, capsys):
    with pytest.raises(SystemExit) as e:
        large_grid_bench.main(argv + ["--out", str(tmp_path / "b.json")])
    assert e.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("large_grid_bench.py: error: ")
    assert not (tmp_path / "b.json").exists()
