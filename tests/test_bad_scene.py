"""Bad scene files through ``liquidctl simulate``: exit 2, one line naming the file and field, nothing written."""
import subprocess
import sys

import pytest

from badinput import digest, refused, run

HEAD2 = "dim = 2\nsize = [1.0, 1.0]\nresolution = 8\nfps = 30\nframes = 3\n"
LIQ2 = "[[liquid]]\nbox = { min = [0.0, 0.0], max = [1.0, 0.5] }\n"
HEAD3 = "dim = 3\nsize = [1.0, 1.0, 1.0]\nresolution = 8\nfps = 30\nframes = 3\n"
LIQ3 = "[[liquid]]\nbox = { min = [0.0, 0.0, 0.0], max = [1.0, 0.5, 1.0] }\n"

PADDLE = "[[solid]]\nbox = { min = [0.4, 0.6], max = [0.6, 0.7] }\n"
OSC = "motion = {{ oscillate = {{ direction = [1.0, 0.0], amplitude = 0.1, period = {period} }} }}\n"
SOURCE = "[[source]]\nbox = {box}\nvelocity = [1.0, 0.0]\n"

CASES = {
    # class 2: unbounded work
    "fps tiny": (HEAD2.replace("fps = 30", "fps = 1e-9") + LIQ2, "fps"),
    "fps huge": (HEAD2.replace("fps = 30", "fps = 1e9") + LIQ2, "fps"),
    "cfl tiny": (HEAD2 + "cfl = 1e-9\n" + LIQ2, "cfl"),
    "cfl_exempt negative": (HEAD2 + "cfl_exempt = -1\n" + LIQ2, "cfl_exempt"),
    "cfl_exempt not whole": (HEAD2 + "cfl_exempt = 2.5\n" + LIQ2, "cfl_exempt"),
    "volume_correction not a bool": (HEAD2 + "volume_correction = \"yes\"\n" + LIQ2, "volume_correction"),
    "gravity huge": (HEAD2 + "gravity = [0.0, -1e30]\n" + LIQ2, "gravity"),
    "substeps": (HEAD2.replace("fps = 30", "fps = 1") + "cfl = 0.01\ngravity = [0.0, -900.0]\n" + LIQ2, "sub-steps"),
    "ppc 1e8": (HEAD2 + "particles_per_cell = 100000000\n" + LIQ2, "particles_per_cell"),
    "frames 1e9": (HEAD2.replace("frames = 3", "frames = 1000000000") + LIQ2, "frames"),
    "resolution 4096 3D": (HEAD3.replace("resolution = 8", "resolution = 4096") + LIQ3, "needs ~"),
    "dx tiny": (HEAD3.replace("resolution = 8", "dx = 1e-6") + LIQ3, "needs ~"),
    # class 5: nonsense accepted silently before
    "hieght": ("dim = 3\nsize = [1.0, 1.0, 1.0]\nresolution = 8\nfps = 30\nframes = 3\n" + LIQ3 +
               "[[solid]]\ncylinder = { center = [0.5, 0.5, 0.5], radius = 0.1, axis = 1, hieght = 0.2 }\n",
               "solid[0].cylinder.hieght"),
    "box extra": (HEAD2 + "[[liquid]]\nbox = { min = [0.0, 0.0], max = [1.0, 0.5], radius = 2 }\n", "liquid[0].box.radius"),
    "sphere centre": (HEAD2 + LIQ2 + "[[solid]]\nsphere = { centre = [0.5, 0.5], radius = 0.1 }\n", "solid[0].sphere"),
    "dx larger than domain": (HEAD2.replace("resolution = 8", "dx = 5.0") + LIQ2, "dx"),
    "2x2 grid": (HEAD2.replace("resolution = 8", "resolution = 2") + LIQ2, "resolution"),
    "flip ratio": (HEAD2 + "flip_ratio = 1.5\n" + LIQ2, "flip_ratio"),
    "pressure_tol": (HEAD2 + "pressure_tol = 1e-40\n" + LIQ2, "pressure_tol"),
    "seed negative": (HEAD2 + "seed = -3\n" + LIQ2, "seed"),
    "alpha": (HEAD2 + "alpha = 3\n" + LIQ2, "alpha"),
    "precond": (HEAD2 + 'preconditioner = "ilu"\n' + LIQ2, "preconditioner"),
    "unknown key": (HEAD2 + "viscosity = 1\n" + LIQ2, "viscosity"),
    "dim 4": (HEAD2.replace("dim = 2", "dim = 4") + LIQ2, "dim"),
    "size string": (HEAD2.replace("size = [1.0, 1.0]", 'size = "big"') + LIQ2, "size"),
    "size nan": (HEAD2.replace("size = [1.0, 1.0]", "size = [nan, 1.0]") + LIQ2, "size[0]"),
    "fps inf": (HEAD2.replace("fps = 30", "fps = inf") + LIQ2, "fps"),
    "frames float": (HEAD2.replace("frames = 3", "frames = 2.5") + LIQ2, "frames"),
    "gravity length": (HEAD2 + "gravity = [0.0, -9.81, 0.0]\n" + LIQ2, "gravity"),
    "no liquid": (HEAD2, "liquid"),
    "liquid table": (HEAD2 + "liquid = 3\n", "liquid"),
    "union of one": (HEAD2 + "[[liquid]]\nunion = [ { box = { min = [0.0, 0.0], max = [1.0, 0.5] } } ]\n", "liquid[0].union"),
    "cylinder 2D": (HEAD2 + "[[liquid]]\ncylinder = { center = [0.5, 0.5], radius = 0.1, axis = 1 }\n", "liquid[0].cylinder"),
    "halfspace zero": (HEAD2 + "[[liquid]]\nhalfspace = { point = [0.5, 0.5], normal = [0.0, 0.0] }\n", "normal"),
    "box inverted": (HEAD2 + "[[liquid]]\nbox = { min = [0.5, 0.5], max = [0.1, 0.9] }\n", "liquid[0].box"),
    "radius zero": (HEAD2 + "[[liquid]]\nsphere = { center = [0.5, 0.5], radius = 0.0 }\n", "radius"),
    "liquid inside solid": (HEAD2 + LIQ2 + "[[solid]]\nbox = { min = [0.0, 0.0], max = [1.0, 1.0] }\n", "liquid[0]"),
    "not utf8": (b"\xff\xfe dim = 2", "file"),
    # sources, sinks, moving solids (issue 10)
    "unknown motion": (HEAD2 + LIQ2 + PADDLE + "motion = { spin = { omega = 1.0 } }\n", "solid[0].motion"),
    "two motions": (HEAD2 + LIQ2 + PADDLE + "motion = { translate = { velocity = [0.1, 0.0] }, "
                    "rotate = { center = [0.5, 0.5], omega = 1.0 } }\n", "solid[0].motion"),
    "period 0": (HEAD2 + LIQ2 + PADDLE + OSC.format(period="0.0"), "solid[0].motion.oscillate.period"),
    "period negative": (HEAD2 + LIQ2 + PADDLE + OSC.format(period="-2.0"), "solid[0].motion.oscillate.period"),
    "oscillate no direction": (HEAD2 + LIQ2 + PADDLE + "motion = { oscillate = { amplitude = 0.1, period = 1.0 } }\n",
                               "solid[0].motion.oscillate.direction"),
    "oscillate zero direction": (HEAD2 + LIQ2 + PADDLE + "motion = { oscillate = { direction = [0.0, 0.0], "
                                 "amplitude = 0.1, period = 1.0 } }\n", "solid[0].motion.oscillate.direction"),
    "rotate 2D axis x": (HEAD2 + LIQ2 + PADDLE + "motion = { rotate = { center = [0.5, 0.5], axis = [1.0, 0.0, 0.0], "
                         "omega = 1.0 } }\n", "solid[0].motion.rotate.axis"),
    "rotate 3D no axis": (HEAD3 + LIQ3 + "[[solid]]\nbox = { min = [0.4, 0.6, 0.4], max = [0.6, 0.7, 0.6] }\n"
                          "motion = { rotate = { center = [0.5, 0.5, 0.5], omega = 1.0 } }\n",
                          "solid[0].motion.rotate.axis"),
    "rotate omega string": (HEAD2 + LIQ2 + PADDLE + "motion = { rotate = { center = [0.5, 0.5], omega = \"fast\" } }\n",
                            "solid[0].motion.rotate.omega"),
    "rotate typo": (HEAD2 + LIQ2 + PADDLE + "motion = { rotate = { centre = [0.5, 0.5], omega = 1.0 } }\n",
                    "solid[0].motion.rotate.centre"),
    "translate dim": (HEAD2 + LIQ2 + PADDLE + "motion = { translate = { velocity = [0.1, 0.0, 0.0] } }\n",
                      "solid[0].motion.translate.velocity"),
    "motion too fast": (HEAD2 + LIQ2 + PADDLE + "motion = { rotate = { center = [0.5, 0.5], omega = 1e6 } }\n",
                        "sub-steps"),
    "source outside": (HEAD2 + LIQ2 + SOURCE.format(box="{ min = [1.5, 0.5], max = [1.7, 0.7] }"), "source[0]"),
    "source in a solid": (HEAD2 + LIQ2 + "[[solid]]\nbox = { min = [0.3, 0.5], max = [0.8, 0.9] }\n" +
                          SOURCE.format(box="{ min = [0.4, 0.6], max = [0.6, 0.7] }"), "source[0]"),
    "source no velocity": (HEAD2 + LIQ2 + "[[source]]\nbox = { min = [0.4, 0.6], max = [0.6, 0.7] }\n",
                           "source[0].velocity"),
    "source start after end": (HEAD2 + LIQ2 + SOURCE.format(box="{ min = [0.4, 0.6], max = [0.6, 0.7] }") +
                               "start = 2.0\nend = 1.0\n", "source[0].end"),
    "source start negative": (HEAD2 + LIQ2 + SOURCE.format(box="{ min = [0.4, 0.6], max = [0.6, 0.7] }") +
                              "start = -1.0\n", "source[0].start"),
    "source no shape": (HEAD2 + LIQ2 + "[[source]]\nvelocity = [1.0, 0.0]\n", "source[0]"),
    "source two shapes": (HEAD2 + LIQ2 + SOURCE.format(box="{ min = [0.4, 0.6], max = [0.6, 0.7] }") +
                          "sphere = { center = [0.5, 0.5], radius = 0.1 }\n", "source[0]"),
    "source table": (HEAD2 + LIQ2 + "source = 3\n", "source"),
    "source too fast": (HEAD2 + LIQ2 + SOURCE.format(box="{ min = [0.4, 0.6], max = [0.6, 0.7] }")
                        .replace("[1.0, 0.0]", "[1e7, 0.0]"), "sub-steps"),
    "sink everywhere": (HEAD2 + LIQ2 + "[[sink]]\nbox = { min = [-1.0, -1.0], max = [2.0, 2.0] }\n", "sink[0]"),
    "sinks everywhere": (HEAD2 + LIQ2 + "[[sink]]\nbox = { min = [-1.0, -1.0], max = [0.6, 2.0] }\n"
                         "[[sink]]\nbox = { min = [0.4, -1.0], max = [2.0, 2.0] }\n", "sink"),
    "sink outside": (HEAD2 + LIQ2 + "[[sink]]\nbox = { min = [3.0, 3.0], max = [4.0, 4.0] }\n", "sink[0]"),
    "sink bad shape": (HEAD2 + LIQ2 + "[[sink]]\nblob = { r = 1 }\n", "sink[0]"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_scene(tmp_path, case):
    text, where = CASES[case]
    f = tmp_path / "scene.toml"
    (f.write_bytes if isinstance(text, bytes) else f.write_text)(text)
    before = digest(f)
    rc, _, err = run("simulate", f, "--out", tmp_path / "out")
    refused(rc, err, f, where)
    assert digest(f) == before and not (tmp_path / "out").exists()


def test_scene_file_that_is_a_directory(tmp_path):
    (tmp_path / "d.toml").mkdir()
    rc, _, err = run("simulate", tmp_path / "d.toml", "--out", tmp_path / "out")
    refused(rc, err, "d.toml")


def test_memory_limit_refuses_before_allocating(tmp_path):
    """A scene needing more memory than the machine has: refused at once, in a process that stays small."""
    f = tmp_path / "huge.toml"
    f.write_text(HEAD3.replace("resolution = 8", "resolution = 3000") + LIQ3)
    # the child's own high-water mark (VmHWM, kB): ru_maxrss of a forked-and-exec'd process also holds the
    # forking process's size (Linux records the old address space's peak at exec), here a pytest worker's
    code = ("import sys; from liquidctl.cli import main; rc = main(sys.argv[1:]); "
            "print(next(l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM:'))); "
            "sys.exit(rc)")
    p = subprocess.run([sys.executable, "-c", code, "simulate", str(f), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=120)
    refused(p.returncode, p.stderr, f, "resolution", "needs ~", "this machine has")
    assert int(p.stdout.split()[-1]) < 1_500_000          # kB: nothing near the estimate was allocated
    assert not (tmp_path / "out").exists()
