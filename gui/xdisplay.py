"""Whether an X display can be opened (Xlib through ctypes), asked before Open3D starts its window.

Open3D does not fail when GLFW cannot open the display: it falls back to headless rendering and runs
on with no window, so ``liquidctl gui`` with an unreachable DISPLAY would wait forever for input that
cannot come. The window tests ask the same before each test of their Xvfb.
"""
from __future__ import annotations

import ctypes
import ctypes.util


def reachable(name: str) -> bool | None:
    """True when display ``name`` (":0", "host:1.0") accepts a connection now, False when it does not,
    None when Xlib is not there to ask (then the caller cannot tell)."""
    lib = ctypes.util.find_library("X11")
    if lib is None:
        return None
    try:
        x11 = ctypes.cdll.LoadLibrary(lib)
    except OSError:
        return None
    x11.XOpenDisplay.restype = ctypes.c_void_p
    x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
    x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
    dpy = x11.XOpenDisplay(name.encode())
    if not dpy:
        return False
    x11.XCloseDisplay(dpy)
    return True
