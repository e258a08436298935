"""Driving the real editor window from outside: Xvfb, xdotool, ImageMagick's ``import``.

Used by the window tests and the responsiveness benchmark. :func:`start_xvfb`
starts a virtual display; :class:`Window` starts ``python -m gui ...`` on it
with ``LIQUIDCTL_GUI_TRACE`` set, finds its window, sends keys and mouse
drags with xdotool, waits for events in the trace, and takes screenshots.
No Open3D in this module (it runs in the driving process).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ("Xvfb", "xdotool", "import", "convert")


def have_display_tools() -> bool:
    return all(shutil.which(t) for t in TOOLS)


def start_xvfb(screen: str = "1280x800x24") -> tuple[subprocess.Popen, str] | None:
    """A new Xvfb server and its display name (``:N``), or None when it did not start."""
    r, w = os.pipe()
    proc = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", screen, "-nolisten", "tcp"],
                            pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(w)
    num = b""
    while not num.endswith(b"\n"):
        ch = os.read(r, 1)
        if not ch:
            break
        num += ch
    os.close(r)
    if not num.strip():
        proc.kill()
        return None
    return proc, f":{num.decode().strip()}"


class Window:
    """A running editor process, its trace, and xdotool on its window."""

    def __init__(self, display: str, args, tmp: Path, name: str = "gui", env: dict | None = None):
        self.env = dict(os.environ, DISPLAY=display, LIQUIDCTL_GUI_TRACE=str(Path(tmp) / f"{name}.trace.jsonl"),
                        **(env or {}))
        self.trace_path = Path(self.env["LIQUIDCTL_GUI_TRACE"])
        self.err_path = Path(tmp) / f"{name}.stderr"
        self.proc = subprocess.Popen([sys.executable, "-m", "gui", *map(str, args)], cwd=ROOT, env=self.env,
                                     stdout=subprocess.DEVNULL, stderr=open(self.err_path, "w"))
        self.seen = 0
        self.wid = None
        t0 = time.time()
        while time.time() - t0 < 60 and self.wid is None:
            r = self.xdo("search", "--pid", str(self.proc.pid), "--name", "liquidctl editor", check=False)
            if r.stdout.strip():
                self.wid = r.stdout.split()[0]
            elif self.proc.poll() is not None:
                raise AssertionError(f"editor exited: {self.err_path.read_text()[-2000:]}")
            else:
                time.sleep(0.3)
        assert self.wid, "no editor window"
        self.layout = self.wait("layout")

    def xdo(self, *args, check=True):
        return subprocess.run(["xdotool", *args], env=self.env, capture_output=True, text=True, check=check)

    def events(self) -> list:
        if not self.trace_path.exists():
            return []
        return [json.loads(line) for line in self.trace_path.read_text().splitlines() if line.strip()]

    def wait(self, event: str, pred=lambda e: True, timeout: float = 90.0, new: bool = True) -> dict:
        """The next trace event named ``event`` (after the last one waited for) that satisfies ``pred``."""
        t0 = time.time()
        while time.time() - t0 < timeout:
            evs = self.events()
            for i in range(self.seen if new else 0, len(evs)):
                if evs[i]["event"] == event and pred(evs[i]):
                    self.seen = i + 1
                    return evs[i]
            if self.proc.poll() is not None:
                raise AssertionError(f"editor exited while waiting for {event}: {self.err_path.read_text()[-3000:]}")
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {event}; last events: {self.events()[-5:]}")

    def key(self, *keys) -> None:
        """Press keys, xdotool names with ``+`` for modifiers held (``ctrl+shift+z``)."""
        for k in keys:
            mods, base = k.split("+")[:-1], k.split("+")[-1]
            for m in mods:
                self.xdo("keydown", "--window", self.wid, m)
            self.xdo("key", "--window", self.wid, base)
            for m in reversed(mods):
                self.xdo("keyup", "--window", self.wid, m)
            time.sleep(0.15)

    def type(self, text: str) -> None:
        self.xdo("type", "--window", self.wid, "--delay", "20", text)
        time.sleep(0.15)

    def drag(self, pts, button: int = 1, modifier: str | None = None) -> None:
        """Press at pts[0], move through the rest, release (window pixel coordinates)."""
        start = ["mousemove", "--window", self.wid, str(pts[0][0]), str(pts[0][1])]
        cmd = start + ["sleep", "0.2"] + start + ["sleep", "0.1"]           # the press lands where the pointer is
        if modifier:
            cmd += ["keydown", modifier, "sleep", "0.05"]
        # hold still after the press: GLFW on X11 reads the pointer's position when it handles the press
        # (XQueryPointer), which is late while the window draws a slow frame
        cmd += ["mousedown", str(button), "sleep", "0.4"]
        for x, y in pts[1:]:
            cmd += ["sleep", "0.03", "mousemove", "--window", self.wid, str(x), str(y)]
        cmd += ["sleep", "0.05", "mouseup", str(button)]
        if modifier:
            cmd += ["keyup", modifier]
        self.xdo(*cmd)

    def click(self, x: int, y: int, button: int = 1) -> None:
        mv = ["mousemove", "--window", self.wid, str(x), str(y)]
        # press and release a frame apart: the widgets' toolkit (Dear ImGui) sees a press and a release
        # in the same frame as no click
        self.xdo(*mv, "sleep", "0.2", *mv, "sleep", "0.1", "mousedown", str(button), "sleep", "0.3",
                 "mouseup", str(button))
        time.sleep(0.15)

    def _grab(self) -> np.ndarray:
        raw = subprocess.run(["import", "-window", self.wid, "-depth", "8", "ppm:-"], env=self.env,
                             capture_output=True, check=True).stdout
        return read_ppm(raw)

    def shot(self, path=None, settle: float = 4.0) -> np.ndarray:
        """The window as an (H, W, 3) uint8 array, once two grabs 0.4 s apart agree (the window has drawn
        what it was told; at most ``settle`` seconds); also written to ``path`` when given."""
        time.sleep(0.5)
        img, t0 = self._grab(), time.time()
        while time.time() - t0 < settle:
            time.sleep(0.4)
            nxt = self._grab()
            if np.array_equal(nxt, img):
                break
            img = nxt
        if path is not None:
            subprocess.run(["import", "-window", self.wid, str(path)], env=self.env, check=True)
        return img

    def close_button(self) -> None:
        """What a window manager's close button does: a WM_DELETE_WINDOW client message (Xlib via ctypes;
        xdotool 3.2016 has no such command)."""
        import ctypes

        class ClientMessage(ctypes.Structure):
            _fields_ = [("type", ctypes.c_int), ("serial", ctypes.c_ulong), ("send_event", ctypes.c_int),
                        ("display", ctypes.c_void_p), ("window", ctypes.c_ulong), ("message_type", ctypes.c_ulong),
                        ("format", ctypes.c_int), ("data", ctypes.c_long * 5)]

        class XEvent(ctypes.Union):
            _fields_ = [("xclient", ClientMessage), ("pad", ctypes.c_long * 24)]

        x11 = ctypes.cdll.LoadLibrary("libX11.so.6")
        x11.XOpenDisplay.restype = ctypes.c_void_p
        x11.XInternAtom.restype = ctypes.c_ulong
        x11.XInternAtom.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int]
        x11.XSendEvent.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_int, ctypes.c_long, ctypes.c_void_p]
        x11.XFlush.argtypes = x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
        dpy = x11.XOpenDisplay(self.env["DISPLAY"].encode())
        if not dpy:
            raise OSError(f"cannot open display {self.env['DISPLAY']}")
        ev = XEvent()
        ev.xclient.type, ev.xclient.window, ev.xclient.format = 33, int(self.wid), 32     # ClientMessage
        ev.xclient.message_type = x11.XInternAtom(dpy, b"WM_PROTOCOLS", 0)
        ev.xclient.data[0] = x11.XInternAtom(dpy, b"WM_DELETE_WINDOW", 0)
        x11.XSendEvent(dpy, int(self.wid), 0, 0, ctypes.byref(ev))
        x11.XFlush(dpy)
        x11.XCloseDisplay(dpy)

    def close(self, timeout: float = 60):
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


def read_ppm(raw: bytes) -> np.ndarray:
    """A binary PPM (P6, 8 bit) as an (H, W, 3) uint8 array."""
    parts, pos = [], 0
    while len(parts) < 4:
        while raw[pos:pos + 1].isspace():
            pos += 1
        if raw[pos:pos + 1] == b"#":
            pos = raw.index(b"\n", pos) + 1
            continue
        end = pos
        while not raw[end:end + 1].isspace():
            end += 1
        parts.append(raw[pos:end])
        pos = end
    w, h = int(parts[1]), int(parts[2])
    if parts[0] != b"P6" or int(parts[3]) != 255:
        raise ValueError(f"not an 8-bit binary PPM: {parts}")
    return np.frombuffer(raw[pos + 1:pos + 1 + w * h * 3], np.uint8).reshape(h, w, 3)
