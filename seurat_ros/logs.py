"""Logging helpers of the pipeline: callbacks `log(level, text)` with level in debug / info / warn / error."""
from __future__ import annotations

import threading
import time
from typing import Callable


class Throttle:
    """Log each reason at once, then at most every `period` seconds with the count in between."""

    def __init__(self, log: Callable[[str, str], None], period: float) -> None:
        self._log, self._period = log, period
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(self, level: str, reason: str, text: str) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(reason)
            if last is not None and now - last < self._period:
                self._held[reason] = self._held.get(reason, 0) + 1
                return
            held = self._held.pop(reason, 0)
            self._last[reason] = now
        self._log(level, text + (f" ({held} more since the last report)" if held else ""))


def stderr_log(level: str, text: str) -> None:
    import sys

    print(f"[{level}] {text}", file=sys.stderr)


def safe_log(log: Callable[[str, str], None]) -> Callable[[str, str], None]:
    """`log` that never raises: a failing logger must not take the worker or a callback down with it."""
    def call(level: str, text: str) -> None:
        try:
            log(level, text)
        except Exception as exc:  # noqa: BLE001
            try:
                stderr_log(level, f"{text} (logger failed: {type(exc).__name__}: {exc})")
            except Exception:  # noqa: BLE001
                pass
    return call
