"""Driving the real editor window from outside: Xvfb, xdotool, ImageMagick's ``import``.

Used by the window tests and the responsiveness benchmark. :func:`start_xvfb`
starts a virtual display; :class:`Window` starts ``python -m gui ...`` on it
with ``LIQUIDCTL_GUI_TRACE`` set, finds its window, sends keys and mouse
drags with xdotool, waits for events in the trace, and takes screenshots.
No Open3D in this module (it runs in the driving process).

Nothing here waits on time: every record of the trace carries the window's
content revision (``rev``), and the window draws its revision into every
frame (gui.stamp). :meth:`Window.shot` grabs until the frame on the screen
shows the revision of the last event waited for (or a given one), and
returns that grab with the stamp painted over. A drag holds the pointer
still until the window reports the press; a click releases the button only
after the window has ended two draws with it pressed (``drawn`` records
count them). The timeouts are failure bounds only.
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

from . import stamp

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
        self.last = None                      # the last event wait() returned
        self._evs, self._offset, self._drawn, self._stamp_rect, self._detail = [], 0, None, None, None
        self.strip = None                     # the last "strip" event: the timeline strip's frame (gui.timeline)
        self.wid = None
        t0 = time.time()
        while time.time() - t0 < 600 and self.wid is None:      # a hang guard, as wait()'s timeout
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
        """The trace so far (read on from where the last call stopped; a line still being written waits)."""
        if self.trace_path.exists():
            with open(self.trace_path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
            end = data.rfind(b"\n") + 1
            self._offset += end
            for line in data[:end].splitlines():
                if line.strip():
                    e = json.loads(line)
                    self._evs.append(e)
                    if e["event"] == "drawn":
                        self._drawn = e
                    elif e["event"] == "layout":
                        self._stamp_rect = e["stamp"]
                    elif e["event"] == "detail":
                        self._detail = e
                    elif e["event"] == "strip":
                        self.strip = e
        return self._evs

    def _poll(self, find, what: str, timeout: float):
        t0 = time.time()
        while True:
            found = find(self.events())
            if found is not None:
                return found
            if self.proc.poll() is not None:
                raise AssertionError(f"editor exited while waiting for {what}: {self.err_path.read_text()[-3000:]}")
            if time.time() - t0 > timeout:
                raise AssertionError(f"timed out ({timeout:.0f} s) waiting for {what}; last events: "
                                     f"{[e for e in self.events() if e['event'] != 'drawn'][-5:]}")
            time.sleep(0.05)

    def wait(self, event: str, pred=lambda e: True, timeout: float = 600.0, new: bool = True) -> dict:
        """The next trace event named ``event`` (after the last one waited for) that satisfies ``pred``
        (with ``new=False``: the first such event of the whole trace). ``timeout`` (s) only guards
        against a hung editor, so it is generous: under ``stress -c 2`` a 16³ patch solve took 110 s."""
        def find(evs):
            for i in range(self.seen if new else 0, len(evs)):
                if evs[i]["event"] == event and pred(evs[i]):
                    self.seen = max(self.seen, i + 1)
                    return evs[i]
        self.last = self._poll(find, event, timeout)
        return self.last

    def draws(self) -> int:
        """How many draws the window has reported so far."""
        self.events()
        return self._drawn["draws"] if self._drawn else 0

    def wait_draws(self, n: int, timeout: float = 600.0) -> dict:
        return self._poll(lambda evs: self._drawn if self.draws() >= n else None, f"{n} draws", timeout)

    def key(self, *keys) -> None:
        """Press keys, xdotool names with ``+`` for modifiers held (``ctrl+shift+z``). The window handles
        X events in order; wait for what a key does in the trace."""
        for k in keys:
            mods, base = k.split("+")[:-1], k.split("+")[-1]
            cmd = []
            for m in mods:
                cmd += ["keydown", "--window", self.wid, m]
            cmd += ["key", "--window", self.wid, base]
            for m in reversed(mods):
                cmd += ["keyup", "--window", self.wid, m]
            self.xdo(*cmd)

    def press(self, key: str) -> None:
        """A key for a widget (a dialog's text field): down and up a draw apart, since the widgets' toolkit
        (Dear ImGui) reads the keys once a draw and misses a key pressed and released within one."""
        n = self.draws()
        self.xdo("keydown", "--window", self.wid, key)
        self.wait_draws(n + 2)
        self.xdo("keyup", "--window", self.wid, key)

    def type(self, text: str, dialog: bool = True) -> None:
        """Type ``text``; into a dialog's path field, wait until the field reports it whole."""
        self.xdo("type", "--window", self.wid, "--delay", "20", text)
        if dialog:
            self.wait("dialog_typed", lambda e: e["text"] == text)

    def drag(self, pts, button: int = 1, modifier: str | None = None) -> None:
        """Press at pts[0], move through the rest, release (window pixel coordinates, inside the 3D view).

        The pointer stays at pts[0] until the window reports the press: GLFW on X11 reads the pointer's
        position when it handles the press (XQueryPointer), which is late while the window draws a slow
        frame. The moves then queue up in order; the release is waited for as well."""
        self.xdo("mousemove", "--window", self.wid, str(pts[0][0]), str(pts[0][1]))
        if modifier:
            self.xdo("keydown", modifier)
        self.xdo("mousedown", str(button))
        self.wait("mouse", lambda e: e["kind"] == "down")
        cmd = []
        for x, y in pts[1:]:
            cmd += ["mousemove", "--window", self.wid, str(x), str(y), "sleep", "0.03"]
        self.xdo(*cmd, "mouseup", str(button))
        self.wait("mouse", lambda e: e["kind"] == "up")
        if modifier:
            self.xdo("keyup", modifier)

    def click(self, x: int, y: int, button: int = 1) -> None:
        """Press and release a draw apart: the widgets' toolkit (Dear ImGui) reads the buttons once a draw,
        and sees a press and a release within one draw as no click."""
        self.xdo("mousemove", "--window", self.wid, str(x), str(y))
        n = self.draws()
        self.xdo("mousedown", str(button))
        self.wait_draws(n + 2)          # a draw that began after the press has ended
        self.xdo("mouseup", str(button))

    def _grab(self) -> bytes:
        return subprocess.run(["import", "-window", self.wid, "-depth", "8", "ppm:-"], env=self.env,
                              capture_output=True, check=True).stdout

    def shot(self, path=None, after: dict | None = None, timeout: float = 600.0) -> np.ndarray:
        """The window as an (H, W, 3) uint8 array, from the first grab whose revision stamp shows the
        content revision of ``after`` (a trace event; default: the last one waited for) or a later one,
        so the state that event describes, at full detail (after the window's last ``detail`` switch
        back to the full surface, if it has coarse ones); the stamp painted over. Also written to
        ``path`` (PNG)."""
        ev = after if after is not None else self.last
        if ev is None:
            raise ValueError("shot: wait for an event first (or pass after=)")
        self.events()
        rect = self._stamp_rect
        seen = []

        def find(_):
            d = self._detail                   # a still frame: the full surface, once the window went back to it
            if d is not None and not d["full"]:
                return None
            img = read_ppm(self._grab())
            shown = stamp.read(img, rect)
            seen.append(shown)
            need = max(ev["rev"], d["rev"]) if d is not None else ev["rev"]
            return img if shown is not None and stamp.at_least(shown, need) else None
        # the window draws on while it waits (the renderer shows a frame once later frames follow)
        draw_on = Path(str(self.trace_path) + ".draw-on")
        draw_on.touch()
        try:
            img = stamp.cover(self._poll(find, f"revision {ev['rev']} on the screen", timeout), rect)
        except AssertionError as err:
            raise AssertionError(f"{err}; the last grabs showed revisions {seen[-3:]}") from None
        finally:
            draw_on.unlink()
        if path is not None:
            h, w = img.shape[:2]
            subprocess.run(["convert", "ppm:-", f"png:{path}"], input=b"P6 %d %d 255\n" % (w, h) + img.tobytes(),
                           check=True)
        if os.environ.get("LIQUIDCTL_GUI_SHOT_CHECK"):
            # diagnostic: does a grab made later, with nothing new asked of the window, agree?
            time.sleep(float(os.environ["LIQUIDCTL_GUI_SHOT_CHECK"]))
            later = stamp.cover(read_ppm(self._grab()), rect)
            ys, xs = np.nonzero(np.abs(later.astype(int) - img.astype(int)).sum(-1) > 40)
            box = [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())] if len(xs) else None
            with open(self.trace_path.with_suffix(".shotcheck"), "a") as f:
                f.write(json.dumps({"rev": ev["rev"], "event": ev["event"], "grabs": len(seen),
                                    "differ_px": len(xs), "box": box}) + "\n")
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
