"""Whether an X display can be opened (Xlib through ctypes), asked before Open3D starts its window.

Open3D does not fail when GLFW cannot open the display: it falls back to headless rendering and runs
on with no window, so ``liquidctl gui`` with an unreachable DISPLAY would wait forever for input that
cannot come. The window tests ask the same before each test of their Xvfb.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import time


def reachable(name: str, patience_s: float = 0.0) -> bool | None:
    """True when display ``name`` (":0", "host:1.0") accepts a connection, False when it does not,
    None when Xlib is not there to ask (then the caller cannot tell).

    ``patience_s``: keep asking that long before answering False. A server starved of CPU can refuse
    a connection for a moment (its listening socket's queue full: seen under a full CPU load, where an
    editor started by the window tests found the tests' live Xvfb "not running")."""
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
    deadline = time.monotonic() + patience_s
    while True:
        dpy = x11.XOpenDisplay(name.encode())
        if dpy:
            x11.XCloseDisplay(dpy)
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.1)
