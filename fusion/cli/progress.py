"""Progress of the long steps: a bar per step on a terminal, else a line now and then with counts, rate and ETA."""

from __future__ import annotations

import sys
import time

import typer


class ProgressBars:
    """One terminal progress bar per named step, fed by ``update(step, done, total)`` callbacks."""

    def __init__(self) -> None:
        self._bars: dict = {}

    def update(self, step: str, done: int, total: int) -> None:
        bar = self._bars.get(step)
        if bar is None:
            bar = self._bars[step] = typer.progressbar(length=total, label=step, file=sys.stderr)
        bar.update(done - bar.pos)
        if done >= total:
            bar.render_finish()


class ProgressLines:
    """Without a terminal (a log file, CI): ``step: done/total (p %), r /s, ETA t`` at most every ``every_s`` seconds,
    and when a step finishes."""

    def __init__(self, every_s: float = 10.0, clock=time.monotonic, write=None) -> None:
        self.every_s, self.clock = every_s, clock
        self.write = write or (lambda line: typer.echo(line, err=True))
        self._started: dict[str, tuple[float, int]] = {}
        self._last: dict[str, float] = {}

    def update(self, step: str, done: int, total: int) -> None:
        now = self.clock()
        if step not in self._started:
            self._started[step] = (now, done)
            self._last[step] = now
            if done < total:
                return
        if done < total and now - self._last[step] < self.every_s:
            return
        self._last[step] = now
        t0, d0 = self._started[step]
        rate = (done - d0) / (now - t0) if now > t0 else 0.0
        eta = f"ETA {_duration((total - done) / rate)}" if rate > 0 and done < total else ("done" if done >= total else "ETA -")
        share = 100.0 * done / total if total else 100.0
        self.write(f"{step}: {done}/{total} ({share:.0f} %), {rate:.2f} /s, {eta}")


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds} s"
    minutes, seconds = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes} min {seconds:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


def progress_reporter():
    """The ``update(step, done, total)`` callback for this process: bars on a terminal, lines otherwise."""
    return (ProgressBars() if sys.stderr.isatty() else ProgressLines()).update
