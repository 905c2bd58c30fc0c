"""Stopping a process cleanly: on SIGINT, SIGTERM or SIGHUP, or when its launcher is gone.

A signal's Python handler runs only when the main thread is back in Python code, and a
participant's main thread spends its waits inside zenoh. So the signal is taken from
the interpreter's wakeup file descriptor (written by the C-level handler at once, in
whatever thread the kernel picked) by a watcher thread, which tells the callbacks
registered with ``on_stop`` (a participant's ``interrupt``: every wait of it ends with
``Interrupted``). A process started by ``cfot run`` is told its launcher's pid in
``CFOT_LAUNCHER_PID``; when its parent is no longer that process (the launcher died,
even by SIGKILL), it stops the same way within ORPHAN_POLL seconds.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
LAUNCHER_ENV = "CFOT_LAUNCHER_PID"
ORPHAN_POLL = 0.5  # s, how often a launched process looks whether its launcher is alive
ORPHAN_EXIT = 128 + signal.SIGHUP  # the exit code of a process whose launcher is gone


class StopRequests:
    """Why this process was told to stop (None while it was not), and who to tell.

    Use as a context manager in the main thread: it installs the handlers on entry and
    restores the old ones on exit. Outside the main thread it watches nothing.
    """

    def __init__(self, launcher_pid: int | None = None) -> None:
        env = os.environ.get(LAUNCHER_ENV)
        self.launcher_pid = launcher_pid if launcher_pid is not None else (int(env) if env and env.isdigit() else None)
        self.reason: str | None = None
        self.exit_code = 0
        self._callbacks: list[Callable[[str], None]] = []
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._old: dict[int, object] = {}
        self._old_fd: int | None = None
        self._pipe: tuple[int, int] | None = None

    def on_stop(self, callback: Callable[[str], None]) -> None:
        """Call ``callback(reason)`` when a stop is requested (at once if one was)."""
        with self._lock:
            self._callbacks.append(callback)
            reason = self.reason
        if reason is not None:
            callback(reason)

    def request(self, reason: str, exit_code: int) -> None:
        """Ask for a stop (the first reason wins); tells every callback. Any thread."""
        with self._lock:
            if self.reason is not None:
                return
            self.reason, self.exit_code = reason, exit_code
            callbacks = list(self._callbacks)
        for callback in callbacks:
            callback(reason)

    def __enter__(self) -> StopRequests:
        if threading.current_thread() is not threading.main_thread():
            return self
        read, write = os.pipe()
        os.set_blocking(write, False)
        self._pipe = (read, write)
        for sig in SIGNALS:
            self._old[sig] = signal.signal(sig, lambda *_: None)  # the watcher acts; the default would kill
        self._old_fd = signal.set_wakeup_fd(write, warn_on_full_buffer=False)
        self._watcher = threading.Thread(target=self._watch_signals, name="cfot-signals", daemon=True)
        self._watcher.start()
        if self.launcher_pid is not None:
            threading.Thread(target=self._watch_launcher, name="cfot-orphan", daemon=True).start()
        return self

    def _watch_signals(self) -> None:
        read = self._pipe[0]
        while not self._done.is_set():
            try:
                data = os.read(read, 64)
            except OSError:
                return
            if not data:
                return
            for number in data:
                if number in SIGNALS:
                    self.request(f"stopped by {signal.Signals(number).name}", 128 + number)

    def _watch_launcher(self) -> None:
        while not self._done.wait(ORPHAN_POLL):
            if os.getppid() != self.launcher_pid:
                self.request(f"the launcher (pid {self.launcher_pid}) is gone", ORPHAN_EXIT)
                return

    def __exit__(self, *_exc: object) -> None:
        self._done.set()
        if self._pipe is None:
            return
        signal.set_wakeup_fd(self._old_fd if self._old_fd is not None else -1)
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        read, write = self._pipe
        self._pipe = None
        os.write(write, b"\0")  # ends the watcher's read (0 is no signal)
        self._watcher.join(1.0)
        os.close(write)
        os.close(read)
