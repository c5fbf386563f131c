"""One worker thread with a latest-wins queue: a slider dragged through twenty values runs the
engine on the value it is at when the worker is free, never on the nineteen it passed.

A job is a function of one argument, ``superseded()``, that it calls between its steps and
stops at when it returns True (a newer job is waiting). Exceptions of a job are handed to
``on_error``; they never stop the worker.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

Job = Callable[[Callable[[], bool]], Any]


class LatestWins:
    """Runs submitted jobs one at a time on one thread; a job waiting to start is replaced by
    a newer one."""

    def __init__(self, on_error: Callable[[BaseException], None] | None = None) -> None:
        self._cv = threading.Condition()
        self._next: tuple[int, Job] | None = None
        self._ticket = 0
        self._running: int | None = None
        self._stop = False
        self._on_error = on_error
        self.done = 0  # jobs finished (for tests and the status line)
        self.dropped = 0  # jobs replaced before they started
        self._thread = threading.Thread(target=self._loop, name="bonescaffold-engine", daemon=True)
        self._thread.start()

    def submit(self, job: Job) -> int:
        """Queue ``job`` in place of any job still waiting; returns its ticket."""
        with self._cv:
            if self._next is not None:
                self.dropped += 1
            self._ticket += 1
            self._next = (self._ticket, job)
            self._cv.notify_all()
            return self._ticket

    def superseded(self) -> bool:
        """True when a job newer than the running one is waiting."""
        with self._cv:
            return self._next is not None or self._stop

    def idle(self, timeout: float | None = None) -> bool:
        """Wait until nothing runs and nothing waits; False on timeout."""
        with self._cv:
            return self._cv.wait_for(lambda: self._next is None and self._running is None, timeout)

    def stop(self, timeout: float = 10.0) -> None:
        """Finish the running job's current step and end the thread."""
        with self._cv:
            self._stop = True
            self._next = None
            self._cv.notify_all()
        self._thread.join(timeout)

    def _loop(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._next is not None or self._stop)
                if self._stop:
                    return
                ticket, job = self._next
                self._next = None
                self._running = ticket
            try:
                job(self.superseded)
            except BaseException as exc:  # noqa: BLE001 - a job's failure never ends the worker
                if self._on_error is not None:
                    self._on_error(exc)
            finally:
                with self._cv:
                    self._running = None
                    self.done += 1
                    self._cv.notify_all()
