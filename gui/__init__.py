"""The Open3D editor (``liquidctl gui``): :mod:`gui.app` (window), :mod:`gui.state` (EditorState and the
tools' actions on it, no Open3D), :mod:`gui.actions` (the liquidctl calls behind each action),
:mod:`gui.jobs` (worker threads), :mod:`gui.scene_view` (Open3D geometry)."""
