"""End-to-end tests through the ``liquidctl`` command line."""
import json
import os
import stat
import subprocess
import sys

import numpy as np
import pytest

from liquidctl.cli import main
from liquidctl.simulate import simulate
from sim.scene import load_scene
from sim.sequence import Sequence


def cli(*args):
    """Run the real console entry point in a subprocess: (returncode, stdout, stderr)."""
    p = subprocess.run([sys.executable, "-m", "liquidctl.cli", *map(str, args)], capture_output=True, text=True)
    return p.returncode, p.stdout, p.stderr


def test_scenes_lists_builtins(capsys):
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out
    for name in ("dam2d", "dam3d", "tank2d", "tank3d", "drop3d"):
        assert name in out


def test_simulate_info_round_trip(tmp_path):
    out = tmp_path / "seq"
    rc, stdout, err = cli("simulate", "tank2d", "--frames", "4", "--resolution", "16", "--out", out)
    assert rc == 0, err
    assert "cells" in stdout and "particles" in stdout and "s/frame" in stdout and "iterations" in stdout
    seq = Sequence.open(out, require_complete=True)
    m = json.loads((out / "manifest.json").read_text())
    assert m["format"] == "liquidctl-sequence" and m["frames"] == 4 and m["grid_shape"] == [16, 16]
    f = seq.read_frame(3)
    assert f["x"].dtype == np.float32 and f["x"].shape[1] == 2 and f["v"].shape == f["x"].shape
    rc, stdout, _ = cli("info", out)
    assert rc == 0 and "4/4 frames" in stdout and "camera" not in stdout     # 2D is drawn straight on
    # frames 1-3's sub-steps (frame 0 is the seeding): their mean, and the first frame with the most
    steps = [s["substeps"] for s in m["stats"][1:]]
    most = max(steps)
    line = next(ln for ln in stdout.splitlines() if ln.startswith("simulation:"))
    assert f"sub-steps mean {sum(steps) / 3:.1f} (most {most}, frame {steps.index(most) + 1})" in line, line


def test_info_of_a_3d_sequence_gives_the_default_camera_a_screen_stroke_takes(tmp_path):
    """The camera line is render's default as JSON: render --camera with it draws the same image, and a
    session takes it for a screen stroke."""
    from liquidctl.camera import default_camera
    from liquidctl.session import parse_session
    from liquidctl.simulate import sequence_model

    out = tmp_path / "t3"
    simulate(load_scene("tank3d").with_resolution(12).with_frames(1), out)
    rc, stdout, err = cli("info", out)
    line = next(ln for ln in stdout.splitlines() if ln.startswith("camera"))
    cam = json.loads(line[line.index("{"):])
    assert rc == 0 and cam == default_camera(3, (1.0, 1.0, 1.0)).to_json(), err
    for name, extra in (("default", []), ("given", ["--camera", json.dumps(cam)])):
        rc, _, err = cli("render", out, "--frames", "0", "--width", "160", "--height", "90",
                         "--out", tmp_path / f"{name}.png", *extra)
        assert rc == 0, err
    assert (tmp_path / "default.png").read_bytes() == (tmp_path / "given.png").read_bytes()
    stroke = {"frame": 0, "kind": "stroke", "target": "free_surface", "camera": cam,
              "pixels": [[300, 300], [500, 280], [700, 300]]}
    assert parse_session({"version": 1, "edits": [stroke]}, "s", sequence_model(Sequence.open(out))[1], 1).edits[0].camera


BAD_SCENES = {
    "malformed": ("dim = 2\nsize = [1.0,", "toml"),
    "missing": ("dim = 2\nsize = [1.0, 1.0]\nresolution = 8\nfps = 30\n[[liquid]]\nbox = { min = [0.0, 0.0], max = [1.0, 0.5] }\n", "frames"),
    "negative": ("dim = 2\nsize = [1.0, -1.0]\nresolution = 8\nfps = 30\nframes = 3\n", "size[1]"),
    "outside": ("dim = 2\nsize = [1.0, 1.0]\nresolution = 8\nfps = 30\nframes = 3\n[[liquid]]\nbox = { min = [2.0, 2.0], max = [3.0, 3.0] }\n", "liquid[0]"),
    "shape": ("dim = 2\nsize = [1.0, 1.0]\nresolution = 8\nfps = 30\nframes = 3\n[[liquid]]\ncone = { r = 1 }\n", "liquid[0]"),
}


@pytest.mark.parametrize("case", sorted(BAD_SCENES))
def test_bad_scene_exits_2_with_one_line(tmp_path, case):
    text, fieldname = BAD_SCENES[case]
    f = tmp_path / f"{case}.toml"
    f.write_text(text)
    rc, stdout, err = cli("simulate", f, "--out", tmp_path / "out")
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(f) in lines[0] and fieldname in lines[0], err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_unknown_scene_and_not_a_sequence(tmp_path):
    rc, _, err = cli("simulate", "nosuchscene", "--out", tmp_path / "o")
    assert rc == 2 and "nosuchscene" in err and len(err.strip().splitlines()) == 1
    rc, _, err = cli("info", tmp_path)
    assert rc == 2 and "manifest.json" in err


def test_torn_frame_is_reported_not_crashed(tmp_path):
    out = tmp_path / "seq"
    simulate(load_scene("tank2d").with_resolution(12).with_frames(3), out)
    (out / "frames" / "000002.npz").write_bytes(b"PK\x03\x04 torn")
    rc, _, err = cli("render", out, "--out", tmp_path / "img", "--frames", "2")
    assert rc == 2 and "000002.npz" in err and "Traceback" not in err


def test_existing_output_is_never_overwritten(tmp_path):
    out = tmp_path / "seq"
    simulate(load_scene("tank2d").with_resolution(12).with_frames(2), out)
    before = (out / "frames" / "000001.npz").read_bytes()
    rc, stdout, err = cli("simulate", "tank2d", "--resolution", "12", "--frames", "2", "--out", out)
    assert rc == 2 and "--resume" in err
    assert stdout == ""                    # refused before the scene's summary: nothing reads as a start
    assert (out / "frames" / "000001.npz").read_bytes() == before


def test_resume_after_interruption_gives_identical_frames(tmp_path):
    scene = load_scene("dam2d").with_resolution(24).with_frames(6)
    simulate(scene, tmp_path / "full")

    class Stop(Exception):
        pass

    def stop_at_3(i, stats):
        if i == 3:
            raise Stop

    with pytest.raises(Stop):
        simulate(scene, tmp_path / "part", progress=stop_at_3)
    part = Sequence.open(tmp_path / "part")
    assert part.frames_written == 4 and not part.manifest["complete"]
    with pytest.raises(Exception, match="incomplete"):
        Sequence.open(tmp_path / "part", require_complete=True)
    rc, out, err = cli("simulate", "dam2d", "--resolution", "20", "--frames", "6", "--out", tmp_path / "part", "--resume")
    assert rc == 2 and "different scene" in err and "resolution: the sequence has 24, this run asks for 20" in err
    assert out == ""                                             # refused before the scene's summary line
    rc, out, err = cli("simulate", "dam2d", "--resolution", "24", "--frames", "6", "--out", tmp_path / "part", "--resume")
    assert rc == 0, err
    assert "resumed at frame 4; 2 simulated" in out
    full, part = Sequence.open(tmp_path / "full"), Sequence.open(tmp_path / "part", require_complete=True)
    for i in range(6):
        assert np.array_equal(full.read_frame(i)["x"], part.read_frame(i)["x"]), f"frame {i}"
        assert np.array_equal(full.read_frame(i)["v"], part.read_frame(i)["v"]), f"frame {i}"


def test_resume_with_more_frames_extends_a_finished_run(tmp_path):
    """--resume with a larger --frames goes on from a finished run's last frame: the frames are those
    of one longer run; fewer frames than are written are refused and change nothing."""
    simulate(load_scene("dam2d").with_resolution(16).with_frames(6), tmp_path / "long")
    short = tmp_path / "short"
    args = ("simulate", "dam2d", "--resolution", "16", "--out", short)
    assert cli(*args, "--frames", "3")[0] == 0
    rc, out, err = cli(*args, "--frames", "6", "--resume")
    assert rc == 0, err
    assert "resumed at frame 3; 3 simulated" in out
    long, ext = Sequence.open(tmp_path / "long"), Sequence.open(short, require_complete=True)
    assert ext.manifest["frames"] == 6 and ext.manifest["scene"] == long.manifest["scene"]
    for i in range(6):
        assert np.array_equal(long.read_frame(i)["x"], ext.read_frame(i)["x"]), f"frame {i}"
        assert np.array_equal(long.read_frame(i)["v"], ext.read_frame(i)["v"]), f"frame {i}"
    before = (short / "manifest.json").read_bytes()
    rc, out, err = cli(*args, "--frames", "4", "--resume")
    assert rc == 2 and err.count("\n") == 1 and "frames" in err and "6 frames written" in err, err
    assert (short / "manifest.json").read_bytes() == before
    # without --frames a resume keeps the run's own length (not the scene file's 60 frames)
    rc, out, err = cli(*args, "--resume")
    assert rc == 0 and "6 frames" in out, err
    assert (short / "manifest.json").read_bytes() == before
    # a resume that is refused after the length check leaves the manifest as it was
    last = short / "frames" / "000005.npz"
    last.write_bytes(b"not an npz")
    rc, out, err = cli(*args, "--frames", "8", "--resume")
    assert rc == 2 and err.count("\n") == 1 and "000005" in err, err
    assert (short / "manifest.json").read_bytes() == before


def test_sequence_files_honour_the_umask(tmp_path):
    """Atomic writes go through mkstemp (0600); the published files get the umask's permissions."""
    old = os.umask(0o022)
    try:
        simulate(load_scene("tank2d").with_frames(2).with_resolution(8), tmp_path / "s")
    finally:
        os.umask(old)
    for f in [tmp_path / "s" / "manifest.json", *sorted((tmp_path / "s" / "frames").iterdir())]:
        assert stat.S_IMODE(f.stat().st_mode) == 0o644, f


def test_a_folder_named_like_a_builtin_does_not_hide_it(tmp_path):
    (tmp_path / "tank2d").mkdir()
    p = subprocess.run([sys.executable, "-m", "liquidctl.cli", "simulate", "tank2d", "--frames", "2",
                        "--resolution", "8", "--out", "again"], capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert Sequence.open(tmp_path / "again").manifest["scene_name"] == "tank2d"


def test_render_keeps_stdout_for_its_own_lines(tmp_path):
    out = tmp_path / "seq"
    simulate(load_scene("tank2d").with_resolution(12).with_frames(2), out)
    rc, stdout, err = cli("render", out, "--out", tmp_path / "one.png", "--frames", "1")
    assert rc == 0, err
    assert stdout.splitlines() == [f"wrote {tmp_path / 'one.png'} (1 frame)"]   # no Open3D / Filament banner
    for frames, says in ((["--frames", "0:2"], "'0:2' selects 2"), ([], "pick one with --frames K")):
        rc, _, err = cli("render", out, "--out", tmp_path / "two.png", *frames)
        assert rc == 2 and says in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "two.png").exists()
    rc, _, err = cli("render", out, "--out", tmp_path / "c.png", "--frames", "1", "--eye", "1", "1", "1",
                     "--target", "0", "0", "0")
    assert rc == 2 and "--camera" in err and "3D" in err


@pytest.fixture(scope="module")
def seq3d(tmp_path_factory):
    out = tmp_path_factory.mktemp("r3") / "seq"
    simulate(load_scene("dam3d").with_resolution(16).with_frames(3), out)
    return out


def test_render_camera_flags_and_json_give_the_same_view(seq3d, tmp_path):
    cam = {"eye": [1.0, 0.8, 3.0], "target": [1.0, 0.2, 0.5], "up": [0, 1, 0], "fov_deg": 40}
    (tmp_path / "cam.json").write_text(json.dumps(cam))
    size = ["--width", "160", "--height", "100", "--frames", "2"]
    runs = {"json": ["--camera", tmp_path / "cam.json"], "inline": ["--camera", json.dumps(cam)],
            "flags": ["--eye", "1", "0.8", "3", "--target", "1", "0.2", "0.5", "--fov", "40"], "default": []}
    for name, flags in runs.items():
        rc, _, err = cli("render", seq3d, "--out", tmp_path / f"{name}.png", *size, *flags)
        assert rc == 0, err
    png = {k: (tmp_path / f"{k}.png").read_bytes() for k in runs}
    assert png["json"] == png["inline"] == png["flags"] != png["default"]
    rc, _, err = cli("render", seq3d, "--out", tmp_path / "bad.png", *size, "--camera", '{"eye": [1, 1, 1]}')
    assert rc == 2 and "needs target" in err


def test_render_takes_the_image_size_of_a_camera_object(seq3d, tmp_path):
    """A session's camera carries the size of the image its pixels were picked on: render draws that
    image unless --width/--height say otherwise."""
    import imageio.v3 as iio
    cam = {"eye": [1.0, 0.8, 3.0], "target": [1.0, 0.2, 0.5], "up": [0, 1, 0], "fov_deg": 40,
           "width": 160, "height": 100}
    rc, _, err = cli("render", seq3d, "--out", tmp_path / "own.png", "--frames", "2", "--camera", json.dumps(cam))
    assert rc == 0, err
    assert iio.imread(tmp_path / "own.png").shape[:2] == (100, 160)
    rc, _, err = cli("render", seq3d, "--out", tmp_path / "flag.png", "--frames", "2", "--camera", json.dumps(cam),
                     "--width", "96", "--height", "64")
    assert rc == 0, err
    assert iio.imread(tmp_path / "flag.png").shape[:2] == (64, 96)
    rc, _, err = cli("render", seq3d, "--out", tmp_path / "bad.png", "--frames", "2",
                     "--camera", json.dumps(dict(cam, width="wide")))
    assert rc == 2 and "--camera: width" in err and not (tmp_path / "bad.png").exists()
    rc, _, err = cli("render", seq3d, "--out", tmp_path / "bad.png", "--frames", "2",
                     "--camera", json.dumps(dict(cam, height=0)))
    assert rc == 2 and "--camera: height: must be in 1.." in err and not (tmp_path / "bad.png").exists()


@pytest.mark.parametrize("flags, where", [
    (["--eye", "1", "1", "1", "--target", "1", "1", "1"], "eye"),
    (["--eye", "1", "1", "3", "--target", "1", "0", "0", "--fov", "0"], "fov_deg"),
    (["--eye", "1", "1", "3", "--target", "1", "0", "0", "--up", "0", "0", "0"], "up"),
    (["--eye", "1", "3", "0", "--target", "1", "0", "0", "--up", "0", "1", "0"], "up"),
    (["--camera", "/nonexistent/cam.json"], "cannot read"),
    (["--camera", "{bad"], "not JSON"),
    (["--camera", "[1, 2]"], "JSON object"),
    (["--camera", '{"eye": [1, 1, "x"], "target": [0, 0, 0]}'], "eye"),
])
def test_bad_render_cameras_exit_2(seq3d, tmp_path, flags, where):
    rc, _, err = cli("render", seq3d, "--out", tmp_path / "c.png", "--frames", "1", *flags)
    assert rc == 2 and "--camera" in err and where in err and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err and not (tmp_path / "c.png").exists()


def test_render_shows_a_progress_bar_on_a_terminal(seq3d, tmp_path):
    """On a terminal (a pty here) render draws a bar on stderr; in a pipe it stays quiet (the other tests)."""
    import fcntl
    import pty
    import struct
    import termios

    main_fd, worker_fd = pty.openpty()
    fcntl.ioctl(worker_fd, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))   # a terminal has a size
    p = subprocess.Popen([sys.executable, "-m", "liquidctl.cli", "render", seq3d, "--out", tmp_path / "v",
                          "--width", "96", "--height", "64"], stdout=subprocess.PIPE, stderr=worker_fd)
    os.close(worker_fd)
    chunks = []
    while True:
        try:
            data = os.read(main_fd, 4096)
        except OSError:
            break
        if not data:
            break
        chunks.append(data)
    p.wait()
    os.close(main_fd)
    err = b"".join(chunks).decode(errors="replace")
    assert p.returncode == 0, err
    assert "render:" in err and "0/3" in err and "frame" in err


def test_python_m_liquidctl_is_the_command_line(tmp_path):
    p = subprocess.run([sys.executable, "-m", "liquidctl", "scenes"], capture_output=True, text=True)
    assert p.returncode == 0 and "dam3d" in p.stdout
    p = subprocess.run([sys.executable, "-m", "liquidctl", "info", str(tmp_path / "nowhere")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.strip().endswith("does not exist") and len(p.stderr.splitlines()) == 1
