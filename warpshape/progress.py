"""A tiny, dependency-free progress bar on stderr (dataset generation, training epochs).

Quiet when stderr is not a terminal (logs, CI, pytest) or when ``quiet=True``, so that piped output is
not flooded with carriage returns. Usage::

    with Progress(total=len(chunks), desc="smal: posing") as bar:
        for chunk in chunks:
            ...
            bar.update(len(chunk))
"""

from __future__ import annotations

import sys
import time

BAR_WIDTH = 28  # characters of the bar itself; the line stays under 80 columns
MIN_INTERVAL_S = 0.1  # redraw at most ten times a second


class Progress:
    """A progress bar for ``total`` units of work.

    Args:
        total: number of units (items, meshes, steps); ``0`` or ``None`` shows a bare counter.
        desc: label shown before the bar.
        quiet: ``True`` never draws, ``False`` always draws, ``None`` (default) draws only when
            ``stream`` is a terminal.
        stream: where to draw; defaults to ``sys.stderr``.
    """

    def __init__(self, total: int | None, desc: str = "", quiet: bool | None = None, stream=None):
        self.total = int(total or 0)
        self.desc = desc
        self.stream = stream if stream is not None else sys.stderr
        if quiet is None:
            isatty = getattr(self.stream, "isatty", None)
            quiet = not (isatty is not None and isatty())
        self.quiet = bool(quiet)
        self.count = 0
        self._start = time.monotonic()
        self._last_draw = 0.0

    def update(self, n: int = 1) -> None:
        """Advance by ``n`` units and redraw (rate-limited)."""
        self.count += n
        now = time.monotonic()
        if not self.quiet and (now - self._last_draw >= MIN_INTERVAL_S or self.count >= self.total > 0):
            self._last_draw = now
            self._draw(now)

    def close(self) -> None:
        """Draw the final state and end the line."""
        if not self.quiet:
            self._draw(time.monotonic())
            self.stream.write("\n")
            self.stream.flush()

    def _draw(self, now: float) -> None:
        elapsed = now - self._start
        if self.total > 0:
            frac = min(self.count / self.total, 1.0)
            filled = int(round(frac * BAR_WIDTH))
            bar = "#" * filled + "-" * (BAR_WIDTH - filled)
            eta = elapsed * (1.0 - frac) / frac if frac > 0 else float("nan")
            text = f"{self.desc} [{bar}] {self.count}/{self.total} {elapsed:.0f}s (eta {eta:.0f}s)"
        else:
            text = f"{self.desc} {self.count} {elapsed:.0f}s"
        self.stream.write("\r" + text)
        self.stream.flush()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
