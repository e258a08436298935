"""A background worker: one thread, jobs run in order, a queued job is replaced by a newer one of the same key.

Solves and simulations run here so the window never waits on them (the thread
runs at a lower priority, so drawing the window goes first); a job
reports back by posting a function to the GUI thread (the editor wraps
``gui.Application.instance.post_to_main_thread``). No Open3D in this module.
"""
from __future__ import annotations

import logging
import os
import threading
import traceback
from collections import OrderedDict

log = logging.getLogger("liquidctl.gui")


class Worker:
    def __init__(self, name: str, nice: int = 10):
        self.name = name
        self.nice = nice
        self._jobs: OrderedDict = OrderedDict()
        self._cv = threading.Condition()
        self._stop = False
        self.running: str | None = None          # key of the job being run
        self._thread = threading.Thread(target=self._loop, name=f"liquidctl-gui-{name}", daemon=True)
        self._thread.start()

    def submit(self, key: str, fn) -> None:
        """Queue ``fn()``; a job of the same key still waiting is dropped (latest wins)."""
        with self._cv:
            if self._stop:
                return
            self._jobs.pop(key, None)
            self._jobs[key] = fn
            self._cv.notify()

    def cancel(self, key: str) -> bool:
        with self._cv:
            return self._jobs.pop(key, None) is not None

    def pending(self, key: str) -> bool:
        with self._cv:
            return key in self._jobs or self.running == key

    @property
    def idle(self) -> bool:
        with self._cv:
            return not self._jobs and self.running is None

    def _loop(self) -> None:
        # A lower scheduling priority for this thread only (Linux schedules threads as tasks): on a
        # machine with few cores the window's drawing then goes first and the solve takes what is left.
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.nice)
        except (AttributeError, OSError):
            pass
        while True:
            with self._cv:
                while not self._jobs and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                key, fn = self._jobs.popitem(last=False)
                self.running = key
            try:
                fn()
            except BaseException:                  # a job's own handler reports to the user; this is the log
                log.error("%s job %s failed:\n%s", self.name, key, traceback.format_exc())
            finally:
                with self._cv:
                    self.running = None
                    self._cv.notify_all()

    def stop(self, timeout: float = 10.0) -> bool:
        """Drop queued jobs, let the running one finish (up to ``timeout`` s); True when the thread ended."""
        with self._cv:
            self._stop = True
            self._jobs.clear()
            self._cv.notify_all()
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def wait_idle(self, timeout: float | None = None) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: not self._jobs and self.running is None, timeout)
