"""``pip install .`` (not editable) gives a working ``liquidctl``: the wheel built from this tree holds every
package (sim, liquidctl, gui), the built-in scene files and the console script, and installed on its own
(outside the source tree, without the editable install) its CLI lists and loads the built-in scenes.

Offline and fast: ``pip wheel --no-deps --no-build-isolation`` with the setuptools already in the venv,
from a copy of the tree (building in place would leave build/ and *.egg-info in the checkout).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sim", "liquidctl", "gui")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    pytest.importorskip("setuptools")
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                        "-q", "-w", str(tmp / "dist"), str(src)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    (whl,) = (tmp / "dist").glob("liquidctl-*.whl")
    return whl


def test_wheel_holds_every_module_scene_and_the_console_script(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for pkg in PACKAGES:                                   # every module of the tree, none left out
        for f in (ROOT / pkg).rglob("*.py"):
            rel = f.relative_to(ROOT).as_posix()
            assert rel in names, f"{rel} missing from {wheel.name}"
    scenes = sorted(p.name for p in (ROOT / "sim" / "scenes").glob("*.toml"))
    assert scenes and all(f"sim/scenes/{s}" in names for s in scenes)
    assert "sim/native.cpp" in names                     # the compiled transfers' source, built on first use
    entry = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry).decode()
    assert "liquidctl = liquidctl.cli:main" in text
    assert not any(n.startswith(("tests/", "bench/", "build/")) for n in names)


def test_installed_wheel_lists_and_loads_builtin_scenes(wheel, tmp_path):
    target = tmp_path / "site"
    p = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "-q", "--target",
                        str(target), str(wheel)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    # -S: no site processing, so no editable-install finder of the checkout; the dependencies come from the
    # venv's site-packages, the project only from the installed wheel; run from outside the source tree
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(target), sysconfig.get_paths()["purelib"]]))
    code = ("import sys, liquidctl, sim\n"
            "from sim.builtins import builtin_names\nfrom sim.scene import load_scene\n"
            f"assert liquidctl.__file__.startswith({str(target)!r}), liquidctl.__file__\n"
            "names = builtin_names()\n"
            # at 32 cells: the paper's scenes at their own grids need more memory than a test machine has
            "print(' '.join(f'{n}:{load_scene(n, resolution=32).dim}' for n in names))\n"
            "from liquidctl.cli import main\n"
            "sys.exit(main(['scenes']))\n")
    p = subprocess.run([sys.executable, "-S", "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    loaded = dict(item.split(":") for item in p.stdout.splitlines()[0].split())
    expected = sorted(f.stem for f in (ROOT / "sim" / "scenes").glob("*.toml"))
    assert sorted(loaded) == expected and set(loaded.values()) <= {"2", "3"}
    for name in expected:
        assert any(line.startswith(name) for line in p.stdout.splitlines()[1:])
