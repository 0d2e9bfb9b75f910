"""The observers of a run (trend, metrics, progress bar) and the set that feeds them.

The runtime builds one ``Snapshot`` per sample and gives it to an ``ObserverSet``;
what watches the run is decided here, not in the runtime, so adding an observer (an OPC
UA server face) is ``observers.add(face)``. An observer that raises is logged once and
dropped: watching the process must never stop controlling it.

The runtime's use (edge/runtime.py ``run_async``)::

    metrics, port = serve_metrics(host, port)      # before the drivers start: a port in use
    app.observers.add(metrics)                     # fails the run before any I/O
    built = build_observers(out_dir, cfg.run.trend, max_samples if progress else False, None,
                            samples=max_samples)
    for obs in built: app.observers.add(obs)       # every sample: app.observers.on_snapshot(snap)
    ...                                            # at the end: app.observers.close(), then
    built.trend.plot(out_dir / "trend.png", title) # and RunResult.trend = built.trend.view()

(``build_observers`` can serve the metrics itself, given ``(host, port)``.)
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Literal

from rich.console import Console

from edge.errors import EdgeError
from edge.metrics import Metrics
from edge.progress import ProgressBar
from edge.snapshot import Observer, Snapshot
from edge.trend import TrendOptions, TrendWriter

log = logging.getLogger("edge.observers")

MEMORY_ROWS = 100_000  # trend rows kept in memory by default when there is no folder (~22 MB for 2 loops)


class ObserverSet:
    """Calls every observer with each Snapshot, in the order added; drops (and closes)
    one that raises, logging why; ``close`` closes the rest, each on its own."""

    def __init__(self, observers: Sequence[Observer] = ()) -> None:
        self._active: list[Observer] = list(observers)
        self.dropped: list[Observer] = []
        self.trend: TrendWriter | None = None
        self.metrics: Metrics | None = None
        self.metrics_port: int | None = None
        self.progress: ProgressBar | None = None

    def add(self, observer: Observer) -> None:
        self._active.append(observer)

    def __iter__(self) -> Iterator[Observer]:
        return iter(list(self._active))

    def __len__(self) -> int:
        return len(self._active)

    def on_snapshot(self, snap: Snapshot) -> None:
        for obs in self._active:
            try:
                obs.on_snapshot(snap)
            except Exception:
                log.exception(
                    "observer %s failed at sample %d; it is dropped for the rest of the run", _name(obs), snap.k
                )
                self._drop(obs)

    def close(self) -> None:
        """Close every observer still active (idempotent); one that fails does not stop the others."""
        active, self._active = self._active, []
        for obs in active:
            try:
                obs.close()
            except Exception:
                log.exception("observer %s failed to close", _name(obs))

    def _drop(self, obs: Observer) -> None:
        # rebuilt, not removed in place: on_snapshot is iterating over the old list
        self._active = [o for o in self._active if o is not obs]
        self.dropped.append(obs)
        try:
            obs.close()
        except Exception:
            log.exception("observer %s failed to close", _name(obs))


def _name(obs: Observer) -> str:
    return type(obs).__name__


def serve_metrics(host: str, port: int) -> tuple[Metrics, int]:
    """A Metrics observer with its endpoint started; returns it and the bound port. An
    address that cannot be bound is one EdgeError line, not a traceback."""
    metrics = Metrics()
    try:
        return metrics, metrics.serve(host, port)
    except OSError as exc:
        raise EdgeError(f"cannot serve metrics on {host}:{port}: {exc.strerror or exc}") from None


def build_observers(
    out_dir: Path | None,
    options: TrendOptions | None,
    progress_total: int | Literal[False] | None,
    metrics: tuple[str, int] | None,
    *,
    samples: int | None = None,
    keep_in_memory: int | None = None,
    console: Console | None = None,
) -> ObserverSet:
    """The observers of one run, in the order they see each Snapshot.

    * ``out_dir``: the trend streams to ``out_dir/trend.csv`` (rolling as ``options``,
      the ``run.trend`` block; None: its defaults). None: no file.
    * ``keep_in_memory``: the trend also keeps the newest N rows in memory (bounded by
      N). None: none with a folder (``trend.view()`` reads the files back), else the
      whole run of ``samples`` up to ``MEMORY_ROWS`` (the newest of a longer one). 0 and
      no folder: no trend.
    * ``progress_total``: False: no bar; None: a bar that only counts (a run without a
      length); an int: samples in the run.
    * ``metrics``: (host, port) of the Prometheus endpoint (port 0: any free one, see
      ``metrics_port``); None: no metrics. An endpoint that cannot bind is an EdgeError.

    The trend, metrics and bar are also kept as attributes (``trend``, ``metrics``,
    ``progress``) for what the runtime needs at the end.
    """
    observers = ObserverSet()
    if keep_in_memory is None:
        keep_in_memory = 0 if out_dir is not None else min(samples or MEMORY_ROWS, MEMORY_ROWS)
    if out_dir is not None or keep_in_memory > 0:
        observers.trend = TrendWriter(out_dir, options, keep_in_memory=keep_in_memory)
        observers.add(observers.trend)
    if metrics is not None:
        observers.metrics, observers.metrics_port = serve_metrics(*metrics)
        observers.add(observers.metrics)
    if progress_total is not False:
        observers.progress = ProgressBar(progress_total, console=console)
        observers.add(observers.progress)
    return observers
