"""Built controllers kept for reuse in one process, by what they were built from.

Building a controller (CasADi Functions, an OSQP setup) costs 0.2-2 s; a
compare or a campaign runs the same controller on many scenarios that differ
only in the plant, the start or the noise. A controller is a pure function of
its (model, reference, config, solver, options) after ``reset()`` (every
controller's reset gives the freshly built one, bit for bit: the conformance
tests), so a process builds each such combination once and resets it before
every run.

The key (:func:`cache_key`) is the pickle of what the controller is built
from: two equal settings built independently pickle to the same bytes.
Settings that do not pickle (a constraint holding a Python function, e.g. a
moving disc) get no key and are built every time. A user may make its own
bytes key (a campaign's adds its controller table and keys such a constraint
by its identity, so that the tasks sharing that object share the controller).
Used by :mod:`experiments.compare` and the campaign workers.
"""

from __future__ import annotations

import pickle
import threading
import time
from collections import OrderedDict
from typing import Any, Callable


def cache_key(*parts: Any) -> bytes | None:
    """The key of a controller built from ``parts``, or None when they do not pickle."""
    try:
        return pickle.dumps(parts, protocol=pickle.HIGHEST_PROTOCOL)
    except (pickle.PicklingError, AttributeError, TypeError):
        return None


class ControllerCache:
    """Idle built controllers by key, the least recently used dropped beyond ``size`` keys.

    A user takes one out (:meth:`checkout`), resets and runs it, and puts it back (:meth:`checkin`):
    threads of one process never share a controller.
    """

    def __init__(self, size: int = 16) -> None:
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError(f"size must be a positive number of keys; got {size!r}")
        self.size = size
        self._idle: OrderedDict[bytes, list[Any]] = OrderedDict()
        self._lock = threading.Lock()

    def checkout(self, key: bytes | None, build: Callable[[], Any]) -> tuple[Any, float]:
        """An idle controller of ``key`` (built by ``build()`` when there is none) and the seconds spent
        building (0 when one was idle). With ``key`` None it is always built."""
        if key is not None:
            with self._lock:
                idle = self._idle.get(key)
                if idle:
                    self._idle.move_to_end(key)
                    return idle.pop(), 0.0
        start = time.perf_counter()
        built = build()
        return built, time.perf_counter() - start

    def checkin(self, key: bytes | None, controller: Any) -> None:
        """Put ``controller`` back for the next user of ``key`` (nothing kept when ``key`` is None)."""
        if key is None:
            return
        with self._lock:
            self._idle.setdefault(key, []).append(controller)
            self._idle.move_to_end(key)
            while len(self._idle) > self.size:
                self._idle.popitem(last=False)

    def clear(self) -> None:
        """Drop every idle controller."""
        with self._lock:
            self._idle.clear()
