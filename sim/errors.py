"""The simulator's errors, in a module without torch: the command line catches them before it needs it."""
from __future__ import annotations


class SceneError(ValueError):
    """Bad scene input: ``source`` (file or scene name), ``fieldname`` and what is wrong."""

    def __init__(self, source: str, fieldname: str, message: str):
        self.source, self.fieldname, self.message = source, fieldname, message
        super().__init__(f"{source}: {fieldname}: {message}")


class SimulationError(RuntimeError):
    """A run that cannot go on: its liquid's velocity is no longer finite, or so fast that one frame
    would need more than the allowed sub-steps (an instability; the frames written before are kept)."""
