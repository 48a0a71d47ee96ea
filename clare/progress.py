"""Progress of long work: the one callback type every training phase reports through, and a terminal
bar for command-line callers that turns into a log line every few seconds when output is not a terminal.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import TextIO

from tqdm.auto import tqdm

# (phase, step, total, loss): the phase's name, the step just done (1-based), the phase's length, and
# the running loss (NaN where a phase has none, e.g. feature capture).
ProgressFn = Callable[[str, int, int, float], None]
LOG_EVERY_S = 5.0  # at most one progress line this often when the output is not a terminal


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
