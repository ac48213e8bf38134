"""Ctrl-C in the command line: an interrupt remembered even where a library swallows it."""

from __future__ import annotations

import signal
from types import FrameType, TracebackType
from typing import Any


def caused_by_interrupt(err: BaseException) -> bool:
    """Whether ``err`` is a KeyboardInterrupt or was raised while handling one (its cause or context chain).

    CasADi turns a KeyboardInterrupt raised in a numpy conversion or in a solver's callback into
    ``SystemError: ... returned a result with an exception set``, the interrupt as its cause.
    """
    seen: set[int] = set()
    current: BaseException | None = err
    while current is not None and id(current) not in seen:
        if isinstance(current, KeyboardInterrupt):
            return True
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return False


class InterruptWatch:
    """Ctrl-C (SIGINT) within a ``with`` block, remembered even when a library swallows the KeyboardInterrupt.

    The handler sets :attr:`requested` and raises KeyboardInterrupt as Python's own does, but while
    :attr:`deferring` (set during a run's loop) only the flag is set on the first Ctrl-C and
    :meth:`check`, called after every sample, raises it: the interrupt then never lands inside
    CasADi, which turns it into other errors (``SystemError: ... returned a result with an
    exception set``; CVODES' "the right-hand side routine failed", with its own lines on stderr) or
    into a solver's ordinary failure. A second Ctrl-C raises at once. Installed only in the main
    thread and only over Python's default handler (a process that ignores SIGINT keeps ignoring
    it); the previous handler is restored on leaving the block.
    """

    def __init__(self) -> None:
        self.requested = False
        self.deferring = False
        self._previous: Any = None
        self._installed = False

    def __enter__(self) -> InterruptWatch:
        try:
            if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
                self._previous = signal.signal(signal.SIGINT, self._handle)
                self._installed = True
        except ValueError:  # not the main thread: no handler, the cause chain still tells
            pass
        return self

    def __exit__(self, kind: type[BaseException] | None, err: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous)
            self._installed = False

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        again, self.requested = self.requested, True
        if self.deferring and not again:
            return  # check() raises it after this sample
        raise KeyboardInterrupt

    def check(self) -> None:
        """Raise KeyboardInterrupt if Ctrl-C came since the block began."""
        if self.requested:
            raise KeyboardInterrupt

    def explains(self, err: BaseException) -> bool:
        """Whether ``err`` comes from Ctrl-C: an interrupt in its chain, or any error after a SIGINT."""
        return self.requested or caused_by_interrupt(err)
