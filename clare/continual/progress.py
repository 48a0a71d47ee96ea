"""A tqdm bar per phase of a stage, for command-line callers of run_stage."""

from __future__ import annotations

import math

from tqdm.auto import tqdm


class TqdmProgress:
    """Callable as run_stage's ``progress``: one bar per phase, with the running loss beside it."""

    def __init__(self, description: str = "stage", disable: bool = False) -> None:
        self.description = description
        self.disable = disable
        self._phase: str | None = None
        self._bar: tqdm | None = None

    def __call__(self, phase: str, step: int, total: int, loss: float) -> None:
        bar = self._bar
        if bar is None or phase != self._phase:
            self.close()
            self._phase = phase
            bar = self._bar = tqdm(total=total, desc=f"{self.description} {phase}", disable=self.disable)
        bar.update(step - bar.n)
        if not math.isnan(loss):
            bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
        if step >= total:
            self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        self._bar = None
        self._phase = None
