"""Stop requests from signals, for the long-running commands (`up`, `run`, `dashboard`, `router`).

Light on imports on purpose: the command line installs it before importing zenoh and the services, so
a signal that arrives while a node is still starting stops it cleanly too.
"""

from __future__ import annotations

import signal
import threading
from dataclasses import dataclass, field
from types import FrameType

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@dataclass
class StopRequest:
    """Set by SIGINT, SIGTERM or SIGHUP once `install`ed (main thread only); `signum` says which came first."""

    event: threading.Event = field(default_factory=threading.Event)
    signum: int | None = None

    def install(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for s in STOP_SIGNALS:
                signal.signal(s, self._handler)
        return self

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is not None:
            return
        self.signum = signum
        # Not event.set() here: the handler runs in the main thread, which may hold the event's lock
        # (inside Event.wait) at that moment, and the lock is not re-entrant.
        threading.Thread(target=self.event.set, name="stop-request", daemon=True).start()
