"""Progress for long work: a live bar on a terminal, periodic plain lines in logs (stage processes)."""

from __future__ import annotations

import sys
import time
from typing import Any


class StepProgress:
    def __init__(
        self,
        total: int,
        start: int = 0,
        description: str = "",
        *,
        enabled: bool = True,
        every_seconds: float = 10.0,
    ) -> None:
        self.total, self.description, self.enabled = total, description, enabled
        self.every_seconds = every_seconds
        self._start_time = time.time()
        self._start = start
        self._last_print = 0.0
        self._bar = None
        if enabled and sys.stderr.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self._bar = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeRemainingColumn(),
                TextColumn("{task.fields[info]}"),
            )
            self._task = self._bar.add_task(description, total=total, completed=start, info="")
            self._bar.start()

    def update(self, done: int, metrics: dict[str, Any] | None = None) -> None:
        if not self.enabled:
            return
        info = " ".join(f"{k}={v:.4g}" for k, v in (metrics or {}).items() if isinstance(v, float | int))
        if self._bar is not None:
            self._bar.update(self._task, completed=done, info=info)
            return
        now = time.time()
        if now - self._last_print >= self.every_seconds or done == self.total:
            rate = (done - self._start) / max(now - self._start_time, 1e-9)
            print(
                f"[{self.description}] {done}/{self.total} ({rate:.2f}/s) {info}", file=sys.stderr, flush=True
            )
            self._last_print = now

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
