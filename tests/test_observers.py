"""The observers of a run: the set that feeds them (and drops one that fails), what
build_observers makes, the progress bar with its running ISE, the bounded scheduler stats."""

from __future__ import annotations

import io
import logging
import socket
import urllib.request
from pathlib import Path

import pytest
from rich.console import Console
from snapshots import make_snapshot

from drivers.base import Quality
from edge.errors import EdgeError
from edge.observers import MEMORY_ROWS, ObserverSet, build_observers
from edge.progress import ProgressBar, RunningIse
from edge.scheduler import SchedulerStats
from edge.snapshot import Snapshot
from edge.trend import TrendOptions

B = Quality.BAD


class _Probe:
    def __init__(self, fail_at: int | None = None, fail_close: bool = False) -> None:
        self.seen: list[int] = []
        self.closed = 0
        self.fail_at = fail_at
        self.fail_close = fail_close

    def on_snapshot(self, snap: Snapshot) -> None:
        if snap.k == self.fail_at:
            raise ZeroDivisionError("observer bug")
        self.seen.append(snap.k)

    def close(self) -> None:
        self.closed += 1
        if self.fail_close:
            raise OSError("disk gone")


def test_observer_that_raises_is_logged_dropped_and_closed(caplog: pytest.LogCaptureFixture) -> None:
    first, broken, last = _Probe(), _Probe(fail_at=2), _Probe(fail_close=True)
    observers = ObserverSet([first, broken, last])
    with caplog.at_level(logging.ERROR, logger="edge.observers"):
        for k in range(5):
            observers.on_snapshot(make_snapshot(k))
    assert first.seen == last.seen == [0, 1, 2, 3, 4]  # the others saw every sample, the one after too
    assert broken.seen == [0, 1] and broken.closed == 1
    assert observers.dropped == [broken] and len(observers) == 2
    assert "_Probe failed at sample 2" in caplog.text and "ZeroDivisionError" in caplog.text
    observers.close()  # last's close raises: logged, first still closed
    assert first.closed == 1 and last.closed == 1 and broken.closed == 1
    assert "failed to close" in caplog.text
    observers.close()
    assert first.closed == 1  # idempotent


def test_build_observers_trend_only(tmp_path: Path) -> None:
    observers = build_observers(tmp_path, TrendOptions(keep=2), False, None)
    assert observers.trend is not None and observers.metrics is None and observers.progress is None
    assert list(observers) == [observers.trend]
    for k in range(3):
        observers.on_snapshot(make_snapshot(k))
    observers.close()
    assert observers.trend.options.keep == 2
    assert len((tmp_path / "trend.csv").read_text().splitlines()) == 4
    assert list(observers.trend.as_arrays()["t_min"]) == [0.0, 1.0, 2.0]


def test_build_observers_without_trend_with_metrics_and_bar() -> None:
    console = Console(file=io.StringIO(), force_terminal=True, width=100)
    observers = build_observers(None, None, 4, ("127.0.0.1", 0), keep_in_memory=0, console=console)
    try:
        assert observers.trend is None and observers.metrics is not None and observers.progress is not None
        assert observers.metrics_port is not None
        for k in range(4):
            observers.on_snapshot(make_snapshot(k))
        text = urllib.request.urlopen(f"http://127.0.0.1:{observers.metrics_port}/metrics", timeout=5).read()
        assert b"edge_samples_total 4.0" in text
        assert observers.progress.progress.tasks[0].completed == 4
    finally:
        observers.close()
    assert build_observers(None, None, False, None, keep_in_memory=0).trend is None  # nothing asked, nothing made
    in_memory = build_observers(None, None, False, None, samples=123).trend
    assert in_memory is not None and in_memory.keep_in_memory == 123
    assert build_observers(None, None, False, None).trend.keep_in_memory == MEMORY_ROWS  # type: ignore[union-attr]
    assert build_observers(Path("unused"), None, False, None, samples=5).trend.keep_in_memory == 0  # type: ignore[union-attr]


def test_metrics_port_in_use_is_one_clear_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(EdgeError, match=f"cannot serve metrics on 127.0.0.1:{port}"):
            build_observers(None, None, False, ("127.0.0.1", port))


def test_running_ise_counts_good_samples_only() -> None:
    ise = RunningIse()
    ise.add(make_snapshot(0, period=30.0, sp=(1.0, 0.0), pv=(0.5, -0.25)))
    ise.add(make_snapshot(1, period=30.0, sp=(1.0, 0.0), pv=(7.0, 0.25), pv_quality=(B, Quality.GOOD)))
    ise.add(make_snapshot(2, period=30.0, sp=(1.0, 0.0), pv=(0.0, 0.5), sp_quality=(Quality.GOOD, B)))
    values = ise.values()
    assert values["y1"] == pytest.approx((0.25 + 1.0) * 0.5)  # samples 0 and 2; period 0.5 min
    assert values["y2"] == pytest.approx((0.0625 + 0.0625) * 0.5)  # samples 0 and 1


def test_progress_bar_counts_and_shows_the_ise() -> None:
    out = io.StringIO()
    wall = [0.0]
    bar = ProgressBar(None, console=Console(file=out, force_terminal=True, width=100), wall=lambda: wall[0])
    bar.on_snapshot(make_snapshot(0))
    assert bar.progress.tasks[0].total is None  # a run without a length
    assert bar.progress.tasks[0].description == "ISE y1=0.25 y2=0.0625"
    bar.on_snapshot(make_snapshot(1))
    assert bar.progress.tasks[0].description == "ISE y1=0.25 y2=0.0625"  # refreshed at most every 0.1 s
    wall[0] = 0.2
    bar.on_snapshot(make_snapshot(2))
    assert bar.progress.tasks[0].description == "ISE y1=0.75 y2=0.188"
    assert bar.progress.tasks[0].completed == 3
    bar.close()
    assert "ISE y1=" in out.getvalue()


def test_scheduler_stats_stay_bounded() -> None:
    stats = SchedulerStats(window=100)
    for i in range(100_000):
        stats.record_lateness(0.5 if i == 10 else 0.001 * (i % 7))
    assert stats.lateness_count == 100_000
    assert stats.max_lateness == 0.5  # seen long before the window
    assert len(stats._recent) == 100
    assert stats.median_lateness == pytest.approx(0.003)
    assert SchedulerStats().median_lateness == 0.0 and SchedulerStats().max_lateness == 0.0
    with pytest.raises(ValueError):
        SchedulerStats(window=0)
