"""The built-in scenes' files (``sim/scenes/*.toml``): names, descriptions and grids, read without
validating a scene (no torch, so ``liquidctl scenes`` answers at once)."""
from __future__ import annotations

import tomllib
from importlib import resources


def builtin_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("sim.scenes").iterdir() if p.name.endswith(".toml"))


def builtin_text(name: str) -> str:
    return resources.files("sim.scenes").joinpath(f"{name}.toml").read_text()


def builtin_description(name: str) -> str:
    text = builtin_text(name)
    first = text.splitlines()[0] if text else ""
    return first.lstrip("# ").strip()


def builtin_grid(name: str) -> tuple[int, ...]:
    """The grid (cells per axis) a built-in scene's file gives, without validating the whole scene
    (which at the paper's grids may need more memory than this machine has)."""
    raw = tomllib.loads(builtin_text(name))
    size = raw["size"]
    dx = raw["dx"] if "dx" in raw else max(size) / raw["resolution"]
    return tuple(round(s / dx) for s in size)
