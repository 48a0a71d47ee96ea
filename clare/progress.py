"""Progress of long work: the one callback type every training phase reports through, and a terminal
bar for command-line callers that turns into a log line every few seconds when output is not a terminal.

``TqdmProgress`` follows a ``ProgressFn``; ``progress_bar`` is the same rule for loops that count
items (episodes read, rollouts done, training steps): tqdm on a terminal, otherwise a ``LogBar`` that
prints one plain line at most every ``LOG_EVERY_S`` and one at the end, so a log stays a few lines.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TextIO, TypedDict, TypeVar, Unpack

from tqdm.auto import tqdm

# (phase, step, total, loss): the phase's name, the step just done (1-based), the phase's length, and
# the running loss (NaN where a phase has none, e.g. feature capture).
ProgressFn = Callable[[str, int, int, float], None]
LOG_EVERY_S = 5.0  # at most one progress line this often when the output is not a terminal
T = TypeVar("T")


class TqdmProgress:
    """Callable as a ``ProgressFn``: one bar per phase with the running loss beside it on a terminal;
    elsewhere (a log file, a pipe) one plain line at most every ``log_every_s`` and at each phase's end."""

    def __init__(
        self,
        description: str = "stage",
        disable: bool = False,
        stream: TextIO | None = None,
        log_every_s: float = LOG_EVERY_S,
    ) -> None:
        self.description = description
        self.disable = disable
        self.stream = stream if stream is not None else sys.stderr
        self.log_every_s = log_every_s
        self.interactive = bool(getattr(self.stream, "isatty", lambda: False)())
        self._phase: str | None = None
        self._bar: tqdm | None = None
        self._last_line = 0.0
        self._started = 0.0

    def __call__(self, phase: str, step: int, total: int, loss: float) -> None:
        if self.disable:
            return
        if phase != self._phase:
            self.close()
            self._phase = phase
            self._started = self._last_line = time.monotonic()
            if self.interactive:
                self._bar = tqdm(total=total, desc=f"{self.description} {phase}", file=self.stream)
        if self._bar is not None:
            self._bar.update(step - self._bar.n)
            if not math.isnan(loss):
                self._bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
        else:
            now = time.monotonic()
            if step >= total or now - self._last_line >= self.log_every_s:
                self._last_line = now
                rate = step / max(now - self._started, 1e-9)
                shown = "" if math.isnan(loss) else f" loss {loss:.4f}"
                print(
                    f"{self.description} {phase}: {step}/{total} ({rate:.1f}/s){shown}",
                    file=self.stream,
                    flush=True,
                )
        if step >= total:
            self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        self._bar = None
        self._phase = None


class LogBar:
    """tqdm's counting interface (``update``, ``set_postfix``, ``n``, iteration, ``with``) as plain log
    lines: one at most every ``log_every_s``, one at ``close``; nothing at all when ``disable``."""

    def __init__(
        self,
        iterable: Iterable[Any] | None = None,
        *,
        total: int | None = None,
        desc: str = "",
        unit: str = "it",
        initial: int = 0,
        disable: bool = False,
        stream: TextIO | None = None,
        log_every_s: float = LOG_EVERY_S,
    ) -> None:
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        self.total = total
        self.desc = desc
        self.unit = unit
        self.n = initial
        self.initial = initial
        self.disable = disable
        self.stream = stream if stream is not None else sys.stderr
        self.log_every_s = log_every_s
        self.postfix = ""
        self._started = self._last_line = time.monotonic()
        self._closed = False

    def __iter__(self) -> Iterator[Any]:
        assert self.iterable is not None, "LogBar was given nothing to iterate"
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> LogBar:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self._last_line >= self.log_every_s:
            self._last_line = now
            self._line(now)

    def set_postfix(self, refresh: bool = True, **values: Any) -> None:
        self.postfix = " ".join(f"{key}={value}" for key, value in values.items())

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._line(time.monotonic())

    def _line(self, now: float) -> None:
        if self.disable:
            return
        rate = (self.n - self.initial) / max(now - self._started, 1e-9)
        total = "" if self.total is None else f"/{self.total}"
        postfix = f" {self.postfix}" if self.postfix else ""
        print(
            f"{self.desc}: {self.n}{total} {self.unit} ({rate:.1f}/s){postfix}", file=self.stream, flush=True
        )


class BarOptions(TypedDict, total=False):
    """What a counting bar shows, as tqdm and LogBar both take it."""

    total: int | None
    desc: str
    unit: str
    initial: int
    disable: bool


def progress_bar(
    iterable: Iterable[T] | None = None, *, stream: TextIO | None = None, **options: Unpack[BarOptions]
) -> Any:
    """A tqdm bar when ``stream`` (stderr by default) is a terminal, else a ``LogBar``; either iterates
    ``iterable``, counts ``update(n)`` calls and works as a context manager."""
    stream = stream if stream is not None else sys.stderr
    if bool(getattr(stream, "isatty", lambda: False)()):
        return tqdm(iterable, file=stream, **options)
    return LogBar(iterable, stream=stream, **options)
