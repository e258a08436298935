"""Limits derived from the machine: how much memory a job may plan to use.

Every input kind (scene, sequence, session, CLI flags) estimates the memory
its work needs *before* allocating and refuses with the estimate when the
machine cannot hold it, instead of dying of memory minutes later.
"""
from __future__ import annotations

import os

GB = 1024 ** 3
#: sub-steps one frame may need (scenes are refused above it; a run that gets there stops)
MAX_SUBSTEPS = 1000


def machine_memory() -> int:
    """Bytes of memory this process may use now: MemAvailable (Linux), else physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (OSError, ValueError, AttributeError):
        return 8 * GB


def fmt_bytes(n: float) -> str:
    for unit, size in (("TB", 1024 ** 4), ("GB", GB), ("MB", 1024 ** 2)):
        if n >= size:
            v = n / size
            return f"{v:.0f} {unit}" if v >= 10 else f"{v:.1f} {unit}"
    return f"{n / 1024:.0f} kB"


def memory_problem(need: float, what: str = "") -> str | None:
    """None when ``need`` bytes fit in the machine's memory, else the message to refuse with."""
    have = machine_memory()
    if need <= have:
        return None
    return f"{what + ' ' if what else ''}needs ~{fmt_bytes(need)}, this machine has {fmt_bytes(have)} available"
