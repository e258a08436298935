"""A switch that blocks of code turn off for a while: the reference paths tests compare against."""
from __future__ import annotations

import contextlib


class Switch:
    """On unless some :meth:`off` block is running (blocks nest)."""

    def __init__(self):
        self._depth = 0

    def __bool__(self) -> bool:
        return self._depth == 0

    @contextlib.contextmanager
    def off(self):
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
