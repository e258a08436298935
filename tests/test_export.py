"""`liquidctl export` (liquidctl.export) and level-set rendering: USD/PLY/OBJ read back equal, bad input exit 2."""
import json
import shutil

import numpy as np
import pytest

from liquidctl.cli import main
from liquidctl.exr import write_levelset
from liquidctl.simulate import simulate
from liquidctl.surface import liquid_contours_2d, liquid_mesh_3d, signed_volume
from sim.scene import load_scene
from sim.sequence import Sequence

FRAMES = 4


@pytest.fixture(scope="module")
def seqs(tmp_path_factory, one_thread):
    """A tiny 3D dam (8 cells across, 4 frames), a copy whose frames carry ids and lose particles
    (as with a sink), and a 2D dam."""
    base = tmp_path_factory.mktemp("export")
    simulate(load_scene("dam3d").with_resolution(8).with_frames(FRAMES), base / "d3")
    simulate(load_scene("dam2d").with_resolution(16).with_frames(FRAMES), base / "d2")
    shutil.copytree(base / "d3", base / "ids")
    seq = Sequence.open(base / "ids")
    rng = np.random.default_rng(0)
    for i in range(FRAMES):
        f = seq.read_frame(i)
        keep = np.sort(rng.permutation(len(f["x"]))[: len(f["x"]) - 7 * i])
        ids = np.arange(len(f["x"]), dtype=np.int64)[keep] * 3 + 1000
        seq.write_frame(i, f["x"][keep], f["v"][keep], id=ids)
        seq.manifest["stats"][i]["particles"] = len(keep)
    seq.save_manifest()
    return base


def read_ply(path):
    from plyfile import PlyData

    return PlyData.read(str(path))


def test_usd_stage_positions_bit_for_bit(seqs, tmp_path):
    from pxr import Usd, UsdGeom

    out = tmp_path / "shot.usdc"
    assert main(["export", str(seqs / "ids"), "--format", "usd", "--out", str(out), "--surface"]) == 0
    # exporting again replaces the stage (atomically: no temporary file is left)
    assert main(["export", str(seqs / "ids"), "--format", "usd", "--out", str(out), "--surface"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.usdc"]
    stage = Usd.Stage.Open(str(out))
    assert stage.GetTimeCodesPerSecond() == 30 and stage.GetFramesPerSecond() == 30
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0 and UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, FRAMES - 1)
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/Liquid/Particles"))
    seq = Sequence.open(seqs / "ids")
    scene = load_scene("dam3d").with_resolution(8)
    assert list(pts.GetWidthsAttr().Get()) == [pytest.approx(scene.dx / 2)]   # dx / 8^(1/3)
    for i in (0, 1, 3):
        f = seq.read_frame(i)
        x = np.asarray(pts.GetPointsAttr().Get(i))
        assert x.dtype == np.float32 and np.array_equal(x, f["x"])           # bit for bit
        assert np.array_equal(np.asarray(pts.GetVelocitiesAttr().Get(i)), f["v"])
        assert np.array_equal(np.asarray(pts.GetIdsAttr().Get(i)), f["id"])
    # the surface mesh: time-sampled, the mesh liquidctl.surface makes of each frame, closed and outward
    from liquidctl.surface import particle_phi

    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Liquid/Surface"))
    assert mesh.GetPointsAttr().GetNumTimeSamples() == FRAMES
    for i in (0, 2):
        v = np.asarray(mesh.GetPointsAttr().Get(i))
        t = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(i)).reshape(-1, 3)
        assert set(mesh.GetFaceVertexCountsAttr().Get(i)) == {3}
        v0, t0 = liquid_mesh_3d(particle_phi(scene.grid, seq.read_frame(i)["x"]), scene.dx)
        assert np.array_equal(v, v0.astype(np.float32)) and np.array_equal(t, t0)
        assert signed_volume(v, t) > 0.5 * 0.36 * (1 - i / 10)


def test_ply_points_and_obj_surfaces_read_back_equal(seqs, tmp_path):
    out = tmp_path / "ply"
    assert main(["export", str(seqs / "ids"), "--format", "ply", "--out", str(out), "--frames", "1:4:2"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["points_000001.ply", "points_000003.ply"]
    seq = Sequence.open(seqs / "ids")
    for i in (1, 3):
        f, ply = seq.read_frame(i), read_ply(out / f"points_{i:06d}.ply")["vertex"]
        assert np.array_equal(np.stack([ply["x"], ply["y"], ply["z"]], 1), f["x"])
        assert np.array_equal(np.stack([ply["vx"], ply["vy"], ply["vz"]], 1), f["v"])
        assert np.array_equal(ply["id"], f["id"])
    # OBJ surfaces: the same mesh liquidctl.surface makes, read back by a minimal OBJ parser
    obj = tmp_path / "obj"
    assert main(["export", str(seqs / "d3"), "--format", "obj", "--out", str(obj), "--frames", "2"]) == 0
    assert sorted(p.name for p in obj.iterdir()) == ["surface_000002.obj"]   # obj: surfaces without --surface
    lines = (obj / "surface_000002.obj").read_text().splitlines()
    verts = np.array([[float(a) for a in ln.split()[1:]] for ln in lines if ln.startswith("v ")], np.float32)
    faces = np.array([[int(a) - 1 for a in ln.split()[1:]] for ln in lines if ln.startswith("f ")])
    from liquidctl.surface import particle_phi
    from sim.scene import parse_scene

    s = Sequence.open(seqs / "d3")
    grid = parse_scene(s.manifest["scene"], "x").grid
    v, t = liquid_mesh_3d(particle_phi(grid, s.read_frame(2)["x"]), grid.dx)
    assert np.array_equal(verts, v.astype(np.float32)) and np.array_equal(faces, t)


def test_2d_surface_is_closed_polylines_around_the_liquid(seqs, tmp_path):
    out = tmp_path / "d2"
    assert main(["export", str(seqs / "d2"), "--format", "ply", "--out", str(out), "--surface", "--frames", "0"]) == 0
    ply = read_ply(out / "surface_000000.ply")
    v = np.stack([ply["vertex"][k] for k in "xyz"], 1)
    e = np.stack([ply["edge"]["vertex1"], ply["edge"]["vertex2"]], 1)
    assert len(e) > 10 and np.all(v[:, 2] == 0)
    # the 0.6 x 0.6 column at frame 0: the polygon the edges bound has that area (shoelace)
    area = 0.5 * np.sum(v[e[:, 0], 0] * v[e[:, 1], 1] - v[e[:, 1], 0] * v[e[:, 0], 1])
    assert area == pytest.approx(0.36, rel=0.05)


def test_contours_of_a_disc_analytic():
    n, dx = 40, 0.05
    c = (np.arange(n) + 0.5) * dx
    X, Y = np.meshgrid(c, c, indexing="ij")
    phi = np.hypot(X - 1.0, Y - 1.0) - 0.5
    (line,) = liquid_contours_2d(phi, dx, origin=[1.0, 2.0])
    assert np.array_equal(line[0], line[-1])                                  # closed
    r = np.hypot(line[:, 0] - 2.0, line[:, 1] - 3.0)                         # shifted by the origin
    assert np.abs(r - 0.5).max() < 0.01
    area = 0.5 * np.sum(line[:-1, 0] * line[1:, 1] - line[1:, 0] * line[:-1, 1])
    assert area == pytest.approx(np.pi * 0.25, rel=0.01)                    # counter-clockwise: positive


def make_levelset_dir(path, shape=(24, 12, 12), dx=1.0 / 12, centers=((0.5, 0.5, 0.5), (1.0, 0.5, 0.5))):
    """A level-set directory by hand: a sphere of radius 0.3 m at each centre (one frame each)."""
    (path / "levelset").mkdir(parents=True)
    axes = [(np.arange(k) + 0.5) * dx for k in shape]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    for i, c in enumerate(centers):
        write_levelset(path / "levelset" / f"{i:06d}.exr", np.linalg.norm(g - c, axis=-1) - 0.3, dx)
    n = len(centers)
    m = {"format": "liquidctl-levelset", "version": 1, "dim": 3, "grid_shape": list(shape), "dx": dx,
         "origin": [0.0, 0.0, 0.0], "fps": 24, "frames": n, "frames_written": n, "complete": True,
         "guide": str(path / "no-such-guide"), "scale": 2}
    (path / "manifest.json").write_text(json.dumps(m))
    return path


def test_render_levelset_dir_shows_the_liquid_where_it_is(tmp_path):
    from liquidctl import camera as R

    d = make_levelset_dir(tmp_path / "ls")
    cam = ["--eye", "1.0", "0.5", "3.0", "--target", "1.0", "0.5", "0.5", "--width", "320", "--height", "180"]
    for i, cx in ((0, 0.5), (1, 1.0)):
        out = tmp_path / f"f{i}.png"
        assert main(["render", str(d), "--frames", str(i), "--out", str(out), *cam]) == 0
        import imageio.v3 as iio

        img = iio.imread(out)
        camera = R.Camera(eye=(1.0, 0.5, 3.0), target=(1.0, 0.5, 0.5), up=(0, 1, 0), fov_deg=45, width=320, height=180)
        u, v = R.project(camera, np.array([[cx, 0.5, 0.8]]))[0][:2]
        r, g, b = (img[..., k].astype(int) for k in range(3))
        blue = (b > r + 50) & (b >= g)
        assert blue[int(round(v)) - 3: int(round(v)) + 4, int(round(u)) - 3: int(round(u)) + 4].all()
        other = 1.5 if cx == 0.5 else 0.3                                    # where the sphere is not
        uo, vo = R.project(camera, np.array([[other, 0.5, 0.5]]))[0][:2]
        assert not blue[int(round(vo)) - 3: int(round(vo)) + 4, int(round(uo)) - 3: int(round(uo)) + 4].any()
    # rendering again over an existing image replaces it
    assert main(["render", str(d), "--frames", "0", "--out", str(tmp_path / "f0.png"), *cam]) == 0
    # export of the same directory: the surface meshes, enclosing the sphere's volume
    usd = tmp_path / "ls.usda"
    assert main(["export", str(d), "--format", "usd", "--out", str(usd)]) == 0
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(usd))
    assert not stage.GetPrimAtPath("/World/Liquid/Particles")
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Liquid/Surface"))
    for i, cx in ((0, 0.5), (1, 1.0)):
        v = np.asarray(mesh.GetPointsAttr().Get(i), np.float64)
        t = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(i)).reshape(-1, 3)
        # marching cubes inscribes the sphere (3.6 cells of radius): a few per cent under, never over
        assert 0.93 < signed_volume(v, t) / (4 / 3 * np.pi * 0.3 ** 3) < 1.0
        assert v.mean(0)[0] == pytest.approx(cx, abs=0.01)


@pytest.mark.parametrize("args, words", [
    (["--format", "fbx", "--out", "{t}/a"], "--format: unknown format 'fbx'"),
    (["--format", "ply", "--out", "{t}/a", "--frames", "7:9"], "--frames:"),
    (["--format", "ply", "--out", "{t}/a", "--frames", "x"], "--frames:"),
    (["--format", "usd", "--out", "{t}/a.txt"], "--out:"),
    (["--format", "usd", "--out", "{t}/file/a.usd"], "--out:"),
    (["--format", "ply", "--out", "{t}/file"], "--out:"),
])
def test_bad_export_input_exit_2_one_line(seqs, tmp_path, capsys, args, words):
    (tmp_path / "file").write_text("x")
    args = [a.replace("{t}", str(tmp_path)) for a in args]
    assert main(["export", str(seqs / "d3"), *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and words in err
    assert not (tmp_path / "a").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_mesh_3d_with_origin_is_the_same_mesh_shifted():
    dx, n = 0.1, 12
    c = (np.arange(n) + 0.5) * dx
    g = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1)
    phi = np.linalg.norm(g - 0.6, axis=-1) - 0.35
    v0, t0 = liquid_mesh_3d(phi, dx)
    v1, t1 = liquid_mesh_3d(phi, dx, origin=[1.0, -2.0, 0.5])
    assert np.array_equal(t0, t1) and np.allclose(v1 - v0, [1.0, -2.0, 0.5])


@pytest.mark.parametrize("name", ["d2", "d3", "ids"])
def test_export_then_import_gives_the_same_frames(seqs, tmp_path, name):
    """PLY export → `liquidctl import` round trip: the same frames, positions, velocities and ids as stored."""
    from importlib import resources

    src = Sequence.open(seqs / name)
    assert main(["export", str(seqs / name), "--format", "ply", "--out", str(tmp_path / "ply")]) == 0
    builtin, res = ("dam2d", 16) if name == "d2" else ("dam3d", 8)
    text = resources.files("sim.scenes").joinpath(f"{builtin}.toml").read_text()
    scene = tmp_path / "scene.toml"
    scene.write_text("\n".join(f"resolution = {res}" if line.startswith("resolution") else line
                               for line in text.splitlines()))
    back = tmp_path / "back"
    assert main(["import", str(tmp_path / "ply"), "--scene", str(scene), "--fps", str(src.manifest["fps"]),
                 "--out", str(back)]) == 0
    got = Sequence.open(back)
    assert got.frames_written == src.frames_written == FRAMES
    for k in range(FRAMES):
        a, b = src.read_frame(k), got.read_frame(k)
        assert np.array_equal(a["x"], b["x"]) and np.array_equal(a["v"], b["v"])
        assert ("id" in b) == (name == "ids") and (name != "ids" or np.array_equal(a["id"], b["id"]))


def test_moving_solids_are_exported_at_each_frames_pose(tmp_path):
    """A box translating at 0.3 m/s: the stage's /World/Solids is time-sampled and each sample is the
    posed obstacle mesh of liquidctl.surface; ply writes one solids file per frame and no static one."""
    from pxr import Usd, UsdGeom

    from liquidctl.export import open_source, outward_solids
    from sim.scene import parse_scene

    scene = parse_scene({"dim": 2, "size": [1.0, 1.0], "resolution": 16, "fps": 30, "frames": 4,
                         "liquid": [{"box": {"min": [0.0, 0.0], "max": [0.3, 0.3]}}],
                         "solid": [{"box": {"min": [0.5, 0.4], "max": [0.7, 0.6]},
                                    "motion": {"translate": {"velocity": [0.3, 0.0]}}}]}, "moving.toml")
    seq = simulate(scene, tmp_path / "seq")
    usd = tmp_path / "m.usda"
    assert main(["export", str(seq.path), "--format", "usd", "--out", str(usd)]) == 0
    stage = Usd.Stage.Open(str(usd))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Solids"))
    src = open_source(seq.path)
    assert src.moving
    xs = []
    for k in range(4):
        got = np.asarray(mesh.GetPointsAttr().Get(k))
        want, _ = outward_solids(src, k)
        assert np.array_equal(got, want.astype(np.float32)), k
        xs.append(got[:, 0].mean())
    assert xs[3] - xs[0] == pytest.approx(0.3 * 3 / 30, abs=1 / 16)       # 2D solids are drawn cell by cell
    out = tmp_path / "ply"
    assert main(["export", str(seq.path), "--format", "ply", "--out", str(out)]) == 0
    assert not (out / "solids.ply").exists()
    assert [read_ply(out / f"solids_{k:06d}.ply")["vertex"].count for k in range(4)] == \
           [len(outward_solids(src, k)[0]) for k in range(4)]


def test_a_folder_filled_again_keeps_and_names_the_earlier_files(seqs, tmp_path, capsys):
    """Exporting or rendering fewer frames into a folder that holds an earlier run's files replaces
    the frames it writes, keeps the others (a folder may be filled in chunks) and says so."""
    out = tmp_path / "ply"
    assert main(["export", str(seqs / "d2"), "--format", "ply", "--out", str(out), "--frames", "0:3"]) == 0
    assert "earlier run" not in capsys.readouterr().out
    assert main(["export", str(seqs / "d2"), "--format", "ply", "--out", str(out), "--frames", "0"]) == 0
    said = capsys.readouterr().out
    assert "wrote" in said and "(1 file, 1 frame)" in said
    assert "also holds 2 files from an earlier run (points_000001.ply, points_000002.ply)" in said
    assert len(list(out.iterdir())) == 3
    frames = tmp_path / "png"
    for sel in ("0:3", "1"):
        assert main(["render", str(seqs / "d2"), "--out", str(frames), "--frames", sel,
                     "--width", "64", "--height", "48"]) == 0
    said = capsys.readouterr().out
    assert said.count("earlier run") == 1 and "2 files from an earlier run (000000.png, 000002.png)" in said
