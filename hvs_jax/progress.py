"""What a command is doing while it works: phase lines, and bars with rate and ETA (tqdm), on stderr.

One reporter serves every command (`configure`, called by `hvs`'s main):

- `phase(msg)`: one line ("compiling the loop for 44 rollouts (cached after the first run)").
- `working(msg)`: a phase that takes a while; on a terminal its line is followed by a live
  elapsed-time counter until the block ends (an XLA compile gives no finer progress).
- `transient(msg)`: on a terminal only, `msg` with the elapsed time, erased when the block ends:
  for the first seconds of a command (building its scenarios), before any check that may still
  refuse it in one line.
- `bar(total, desc, unit)`: a bar over rollouts, chunks, steps or experiments, with rate and ETA.

On a terminal, bars and counters redraw in place. When stderr is not a terminal (a log file, CI,
a pipe) there is one line per phase and no bars; `--quiet` silences everything. Library use
(`import hvs_jax`) is silent until `configure` is called, so a notebook's output stays its own.
"""

from __future__ import annotations

import contextlib
import sys
import threading

REFRESH_S = 0.5  # a live counter's redraw period
MININTERVAL_S = 0.1  # a live bar redraws at most this often (tqdm's mininterval)


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed or not a file
        return False


class _NoBar:
    """The bar of a reporter that draws none: updates are counted and not shown."""

    def __init__(self, total: int, initial: int = 0):
        self.total, self.n = total, initial

    def update(self, n: int = 1) -> None:
        self.n += n


class Reporter:
    """Phase lines and bars on `stream` (stderr by default).

    quiet: nothing at all. live (default: whether `stream` is a terminal): bars and counters
    that redraw in place; otherwise one line per phase."""

    def __init__(self, stream=None, quiet: bool = False, live: bool | None = None):
        self._stream = stream
        self.quiet = quiet
        self.live = not quiet and (_is_terminal(self.stream) if live is None else live)

    @property
    def stream(self):
        return self._stream if self._stream is not None else sys.stderr

    def phase(self, msg: str) -> None:
        """One line: what the command does now."""
        if self.quiet:
            return
        if self.live:
            from tqdm import tqdm

            tqdm.write(msg, file=self.stream)  # above any bar that is drawn
        else:
            print(msg, file=self.stream, flush=True)

    @contextlib.contextmanager
    def working(self, msg: str):
        """A phase of unknown length: its line, then (live) the elapsed time until the block ends."""
        self.phase(msg)
        if not self.live:
            yield
            return
        with self._counter("  {elapsed} elapsed"):
            yield

    @contextlib.contextmanager
    def transient(self, msg: str):
        """Live only: `msg` and the elapsed time, redrawn in place and erased when the block ends
        (work that may still end in a one-line refusal, such as building the scenarios before a
        size check: the refusal stays the only line). Not live: nothing."""
        if not self.live:
            yield
            return
        with self._counter(f"{msg}  {{elapsed}}"):
            yield

    @contextlib.contextmanager
    def _counter(self, bar_format: str):
        from tqdm import tqdm

        counter = tqdm(total=None, bar_format=bar_format, file=self.stream, leave=False)
        stop = threading.Event()

        def redraw():
            while not stop.wait(REFRESH_S):
                counter.refresh()

        thread = threading.Thread(target=redraw, daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()
            counter.close()

    @contextlib.contextmanager
    def bar(self, total: int, desc: str, unit: str, initial: int = 0):
        """A bar over `total` `unit`s (`initial` already done, e.g. by an earlier run); yields an
        object with `update(n)`. Not live: one phase line, `desc: total unit`."""
        if not self.live:
            done = f", {initial} done before" if initial else ""
            self.phase(f"{desc}: {total} {unit}{done}")
            yield _NoBar(total, initial)
            return
        from tqdm import tqdm

        with tqdm(
            total=total,
            initial=initial,
            desc=desc,
            unit=f" {unit}",
            file=self.stream,
            dynamic_ncols=True,
            smoothing=0.1,
            mininterval=MININTERVAL_S,
            miniters=1,
        ) as b:
            yield b


_CURRENT = Reporter(quiet=True)


def configure(quiet: bool = False, stream=None, live: bool | None = None) -> Reporter:
    """Make the reporter every command and `loop.run_batch` report to; returns it."""
    global _CURRENT
    _CURRENT = Reporter(stream=stream, quiet=quiet, live=live)
    return _CURRENT


def current() -> Reporter:
    return _CURRENT


def phase(msg: str) -> None:
    _CURRENT.phase(msg)


def working(msg: str):
    return _CURRENT.working(msg)


def transient(msg: str):
    return _CURRENT.transient(msg)


def bar(total: int, desc: str, unit: str, initial: int = 0):
    return _CURRENT.bar(total, desc, unit, initial)
