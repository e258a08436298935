"""The Open3D editor (``liquidctl gui``): :mod:`gui.app` assembles the window (:class:`gui.app.Editor`) from
one mixin per concern (loop, display, camera, frames, input, commands, playback, files, dialogs, tasks; its
docstring has the table), over :mod:`gui.state` (EditorState and the tools' actions on it, no Open3D),
:mod:`gui.actions` (the liquidctl calls behind each action), :mod:`gui.jobs` (worker threads),
:mod:`gui.compute` (the solver process: preprocessing and solves out of the window's process),
:mod:`gui.widgets` (the panel), :mod:`gui.scene_view` (Open3D geometry), :mod:`gui.trace` and :mod:`gui.stamp`
(what the tests read) and :mod:`gui.driver` (drives a window under Xvfb for tests and benchmarks)."""
