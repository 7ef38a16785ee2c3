"""One call into a plug-in planner, contained: :func:`contain` runs it (its import, ``__init__``,
``reset`` or ``act``) and returns a :class:`PluginCall`: its value, the failure it raised, or
that it ran past its time limit. Nothing the plug-in raises leaves :func:`contain`; the user's
Ctrl-C does.

**The plug-in's failures.** Every ``BaseException`` raised in the call: an exception,
``sys.exit()`` (``SystemExit``), ``GeneratorExit``, and a ``KeyboardInterrupt`` the plug-in raises
itself. The user's Ctrl-C is told apart from the last by its signal: in the main thread, while
the call runs, a SIGINT handler notes each SIGINT and hands it on to the handler it replaced
(Python's default one raises ``KeyboardInterrupt``, as without the note). A KeyboardInterrupt is
the user's, and propagates, when a SIGINT was noted during the call or when it was raised in
this module's own code (a SIGINT in the microseconds after the plug-in returned); and a plug-in
that swallows the user's Ctrl-C does not keep it: the call ends in KeyboardInterrupt all the
same. Where SIGINT is ignored (the stress job's worker processes: their parent answers Ctrl-C)
and outside the main thread (Python raises KeyboardInterrupt for a SIGINT in the main thread
only) every KeyboardInterrupt in a call is the plug-in's own.

**The time limit** ``limit_s`` per call (``math.inf``: none) interrupts a plug-in that does not
return, by raising a private ``BaseException`` inside it (a plug-in's ``except Exception`` does
not catch it):

- in the main thread on POSIX (every job; the stress job's worker processes and Ray tasks run
  plug-ins in their main threads too): ``signal.setitimer(ITIMER_REAL)`` and a SIGALRM handler,
  both put back after the call (a timer armed before that is due sooner is left alone; its
  owner's alarm comes first). It interrupts a pure-Python loop, ``time.sleep`` and other
  blocking calls that Python retries on a signal;
- elsewhere (another thread, or no ``setitimer``): one watchdog thread raises it in the calling
  thread (``PyThreadState_SetAsyncExc``). It interrupts Python code only: a long C call (a
  matrix product, ``time.sleep``) runs to its end first;
- in both, a call that comes back after more than ``limit_s`` (it caught the interruption, or a
  C call ran past the limit) has run past it too.

A call stuck inside a C extension forever (a native deadlock) cannot be interrupted from inside
its process at all. The interruption is raised once: a plug-in that catches it and loops on is
stopped when it returns. What a job does after a timeout is
:class:`~marl_edit.planners.plugin.CheckedPlanner`'s decision (it stops the job:
:class:`PlannerTimeoutError`).

Cost per call (main thread): four ``sigaction`` and two ``setitimer`` system calls, 3 to 10 us
on the 2-core CI VM (about 1 us of it without a limit is the SIGINT note); the built-in planners
are not wrapped and pay nothing.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import threading
import time

from marl_edit.errors import MarlEditError

try:  # the C module under ``signal``: its functions cost a tenth (no enum conversions)
    import _signal as _sig
except ImportError:  # pragma: no cover - not CPython
    _sig = signal

DEFAULT_TIME_LIMIT_S = 60.0  # [s]
"""A plug-in's time limit per ``act`` / ``reset`` call unless it sets ``time_limit_s``: far
above the built-in planners' calls at the jobs' largest default batch (B = 64, one CPU thread:
IDM 5 ms, PPO 0.3 ms, the imitation driver 55 ms; at B = 1024 the imitation driver takes
1.2 s), and short enough that a hanging plug-in stops its job within a minute."""


class PlannerTimeoutError(MarlEditError):
    """A plug-in's ``act`` or ``reset`` ran past its time limit; the message names the planner,
    the limit and how to change it."""


class _Timeout(BaseException):
    """Raised inside a plug-in call that ran past its limit; never leaves :func:`contain`."""


@dataclasses.dataclass(slots=True)
class PluginCall:
    """How one call into a plug-in ended."""

    value: object = None
    """What it returned (None where it failed or timed out)."""
    error: BaseException | None = None
    """What the plug-in raised (its own KeyboardInterrupt included); None if it returned."""
    timed_out: bool = False
    """It ran past its limit (interrupted, or it returned late)."""
    seconds: float = 0.0
    """How long it ran [s]."""


_ITIMER = hasattr(signal, "setitimer") and hasattr(signal, "SIGALRM")
_SIGINT = int(signal.SIGINT)
_SIGALRM = int(signal.SIGALRM) if _ITIMER else 0
_REAL = int(signal.ITIMER_REAL) if _ITIMER else 0


def _async_raiser():
    """CPython's ``PyThreadState_SetAsyncExc(thread id, exception class or NULL)``, or None."""
    try:
        import ctypes

        f = ctypes.pythonapi.PyThreadState_SetAsyncExc
    except (ImportError, AttributeError):  # not CPython: the limit is checked on return only
        return None
    f.argtypes = (ctypes.c_ulong, ctypes.py_object)
    f.restype = ctypes.c_int
    return lambda ident, exc: f(ident, ctypes.py_object() if exc is None else exc)


_SET_ASYNC_EXC = _async_raiser()


class _Watchdog:
    """One daemon thread that raises :class:`_Timeout` in the threads of calls past their
    deadline (the limit outside the main thread). Each armed call fires at most once."""

    def __init__(self):
        self._cond = threading.Condition()
        self._due: dict[_Guard, float] = {}
        """Armed call -> its deadline (``time.monotonic``) [s]."""
        self._thread: threading.Thread | None = None

    def arm(self, guard: _Guard) -> None:
        deadline = time.monotonic() + guard.limit_s
        with self._cond:
            sooner = all(deadline < d for d in self._due.values())  # than it wakes for now
            self._due[guard] = deadline
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(
                    target=self._run, name="marl-edit plug-in watchdog", daemon=True
                )
                self._thread.start()
            elif sooner:
                self._cond.notify()

    def disarm(self, guard: _Guard) -> None:
        with self._cond:
            self._due.pop(guard, None)
            if guard.fired:  # raised but maybe not delivered yet: drop it (no-op once raised)
                _SET_ASYNC_EXC(guard.ident, None)

    def _run(self) -> None:
        with self._cond:
            while True:
                now = time.monotonic()
                for guard, deadline in list(self._due.items()):
                    if deadline <= now:
                        del self._due[guard]
                        if guard.armed:
                            guard.fired = True
                            _SET_ASYNC_EXC(guard.ident, _Timeout)
                nearest = min(self._due.values(), default=None)
                self._cond.wait(None if nearest is None else max(nearest - now, 0.0))


_WATCHDOG = _Watchdog()


class _Guard:
    """One call's SIGINT note and timer: :meth:`start` before the call, :meth:`stop` after
    (idempotent: a second stop finishes one that an interruption cut short)."""

    __slots__ = (
        "limit_s",
        "main",
        "ident",
        "sigint",
        "int_handler",
        "int_replaced",
        "alarm_handler",
        "outer",
        "armed",
        "fired",
        "timer",
        "watched",
        "t0",
        "seconds",
    )

    def __init__(self, limit_s: float):
        self.limit_s = limit_s
        self.main = threading.current_thread() is threading.main_thread()
        self.ident = threading.get_ident()
        self.sigint = False
        """A SIGINT arrived during the call."""
        self.int_handler = None
        """The SIGINT handler replaced (what each SIGINT is handed on to)."""
        self.int_replaced = False
        self.alarm_handler = None
        """The SIGALRM handler replaced."""
        self.outer: tuple[float, float] | None = None
        """A timer armed before the call, later than ours: (delay, interval) [s]."""
        self.armed = False
        """The interruption may still be raised (it is raised at most once)."""
        self.fired = False
        self.timer = False
        self.watched = False
        self.t0 = 0.0
        self.seconds: float | None = None
        """How long the call ran [s], once stopped."""

    def _on_sigint(self, signum, frame):
        self.sigint = True
        self.int_handler(signum, frame)

    def _on_alarm(self, signum, frame):
        if self.armed:
            self.armed = False
            raise _Timeout

    def start(self) -> None:
        self.t0 = time.perf_counter()
        if self.main:
            handler = _sig.getsignal(_SIGINT)
            if callable(handler):  # not ignored, not the OS default, not set from C
                self.int_handler = handler
                _sig.signal(_SIGINT, self._on_sigint)
                self.int_replaced = True
        if not math.isfinite(self.limit_s):
            return
        alarm = _sig.getsignal(_SIGALRM) if self.main and _ITIMER else None
        if alarm is not None:  # (a handler set from C, None, could not be put back)
            self.alarm_handler = _sig.signal(_SIGALRM, self._on_alarm)
            self.armed = self.timer = True
            delay, interval = _sig.setitimer(_REAL, self.limit_s)
            if 0.0 < delay <= self.limit_s:  # someone's timer due sooner: theirs comes first
                self.armed = self.timer = False
                _sig.signal(_SIGALRM, self.alarm_handler)
                _sig.setitimer(_REAL, delay, interval)
            elif delay > 0.0:
                self.outer = (delay, interval)
        elif _SET_ASYNC_EXC is not None:
            self.armed = self.watched = True
            _WATCHDOG.arm(self)

    def stop(self) -> None:
        self.armed = False  # first: from here on, no interruption is raised
        if self.seconds is None:
            self.seconds = time.perf_counter() - self.t0
        if self.timer:
            _sig.setitimer(_REAL, 0.0)
            _sig.signal(_SIGALRM, self.alarm_handler)
            if self.outer is not None:  # due as before, or at once if that has passed
                delay, interval = self.outer
                _sig.setitimer(_REAL, max(delay - self.seconds, 1e-6), interval)
            self.timer = False
        if self.watched:
            _WATCHDOG.disarm(self)
            self.watched = False
        if self.int_replaced:
            _sig.signal(_SIGINT, self.int_handler)
            self.int_replaced = False


def _raised_here(e: BaseException) -> bool:
    """Whether ``e`` was raised in this module's code (its innermost frame is here)."""
    tb = e.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    return tb.tb_frame.f_code.co_filename == __file__


def contain(fn, *args, limit_s: float = math.inf) -> PluginCall:
    """``fn(*args)``, a call into a plug-in, contained (module docstring): what it returned,
    raised, or that it ran past ``limit_s`` [s] (``math.inf``: no limit). The user's Ctrl-C
    propagates as KeyboardInterrupt."""
    guard = _Guard(limit_s)
    caught: BaseException | None = None
    value = None
    try:
        try:
            guard.start()
            value = fn(*args)
        finally:
            guard.stop()
    except BaseException as e:  # the plug-in's, or the interruption, or the user's Ctrl-C
        caught = e
    guard.stop()  # again: the first one may have been cut short by the interruption
    if isinstance(caught, KeyboardInterrupt) and (guard.sigint or _raised_here(caught)):
        raise caught
    if guard.sigint and guard.int_handler is _sig.default_int_handler:
        raise KeyboardInterrupt  # the plug-in swallowed the user's Ctrl-C
    timed_out = isinstance(caught, _Timeout) or guard.seconds > limit_s
    if isinstance(caught, _Timeout):
        caught = None
    return PluginCall(
        value=None if timed_out or caught is not None else value,
        error=caught,
        timed_out=timed_out,
        seconds=guard.seconds,
    )
