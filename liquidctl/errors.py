"""Errors shared by the CLI and the editor window (the layer below both); no torch here, so the
command line can catch them before it needs it."""


class InputError(ValueError):
    """Bad user input found before any work starts: the message names the file/flag and field."""


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that every ``finally`` cleans up on the way out."""


class SessionError(ValueError):
    """Bad edit-session input: ``source`` (the file), ``where`` (the field, e.g. ``edits[0].frame``)."""

    def __init__(self, source, where: str, message: str):
        self.source, self.where, self.message = str(source), where, message
        super().__init__(f"{source}: {where}: {message}")


class PatchError(ValueError):
    """A mesh patch that cannot be used; one line naming the file."""

    def __init__(self, path, message: str):
        self.path, self.message = str(path), message
        super().__init__(f"{path}: {message}")
