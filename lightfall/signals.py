"""The one interrupt mechanism of every command (docs/design.md §17): while :data:`signal_guard`
is active, SIGINT, SIGTERM and SIGHUP raise :class:`Interrupted` once, so a command removes
its temporaries and leaves its output as it was; the block that replaces the output
(:meth:`SignalGuard.committing`) is never interrupted, and after it no signal raises. The
command line (lightfall.cli) holds the guard around every command and exits 128 + the
signal's number; ``run``, ``assemble``, ``flatten`` and ``job`` mark their one replacing step.
"""

from __future__ import annotations

import signal
from contextlib import contextmanager


class Interrupted(BaseException):
    """SIGINT, SIGTERM or SIGHUP during a run, before the output was replaced. A BaseException,
    as KeyboardInterrupt is: a library's ``except Exception`` (Warp wraps any error of a value
    conversion in a ValueError) must not catch it."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        #: The signal's number: the command exits with 128 + signum.
        self.signum = int(signum)


#: The signals that stop a run with its clean-up (SIGHUP: the terminal or the farm's session went away).
STOP_SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP")) if s is not None)


class SignalGuard:
    """While active (``with signal_guard:``, re-entrant), SIGINT / SIGTERM / SIGHUP raise
    :class:`Interrupted` once, so the writer removes its temporaries and leaves the output as it
    was; a later signal does not interrupt that clean-up (it is counted in ``ignored``). Once
    the :meth:`committing` block completed (the output was replaced) no signal raises any more:
    the command has succeeded and ends normally."""

    def __init__(self):
        self.depth = 0
        self.raised = False
        self.committed = False
        self.holding_now = False
        self.ignored: list[int] = []
        self.signum = 0
        self._old: dict = {}

    def _handler(self, signum, frame):
        if self.raised or self.committed or self.holding_now:
            self.ignored.append(signum)
            return
        self.raised = True
        self.signum = signum
        raise Interrupted(signum)

    def check(self) -> None:
        """Raise :class:`Interrupted` again if a signal came but its exception was lost (a
        handler runs wherever Python is: inside a ``__del__`` or a library's ``except
        Exception`` the exception is swallowed). Called where the run can stop cleanly."""
        if self.raised and not self.committed:
            raise Interrupted(self.signum)

    def __enter__(self):
        if self.depth == 0:
            self.raised = self.committed = self.holding_now = False
            self.ignored = []
            try:
                for s in STOP_SIGNALS:
                    self._old[s] = signal.signal(s, self._handler)
            except ValueError:  # not the main thread: leave signals alone
                pass
        self.depth += 1
        return self

    def __exit__(self, *exc):
        self.depth -= 1
        if self.depth == 0:
            for s, h in self._old.items():
                signal.signal(s, h)
            self._old = {}
        return False

    @contextmanager
    def holding(self):
        """A step that must not be cut in two (a rename of a file of the output's): a signal
        while it runs is held (counted in ``ignored``) and does not raise; the guard is as
        before after it."""
        was = self.holding_now
        self.holding_now = True
        try:
            yield
        finally:
            self.holding_now = was

    @contextmanager
    def committing(self):
        """The block that replaces the output (the writer's close): a signal while it runs does
        not interrupt it (it is counted in ``ignored``); once it completed, none raises any more.
        (The handler, not a signal mask, holds them: a mask is per thread, and a signal to the
        process may be taken by any thread, the handler then running in the main one.)"""
        with self.holding():
            yield
            self.committed = True


#: The one guard of this process (signal handlers are per process).
signal_guard = SignalGuard()
