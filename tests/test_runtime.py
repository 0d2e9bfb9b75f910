"""The runtime end to end on the simulator driver: same result as the fast loop,
fail-safe on bad / stale / NaN inputs with bumpless recovery, clean stop on SIGINT."""

from __future__ import annotations

import asyncio
import json
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import ROOT

from edge.clock import SimClock
from edge.config import load_config, parse_config
from edge.io import TagIO
from edge.runtime import build_drivers, run_app
from edge.scheduler import Scheduler

CFG = ROOT / "config" / "woodberry-sim.yaml"
KI1 = 0.2 * 1 / 4.44  # Kc*T/tauI of loop 1 at 1 min


def _with_faults(faults: list[dict], failsafe: dict | None = None, extra_tag: dict | None = None):  # type: ignore[no-untyped-def]
    import yaml

    data = yaml.safe_load(CFG.read_text())
    data["drivers"]["plant"]["options"]["faults"] = faults
    if failsafe is not None:
        data["loops"][0]["failsafe"] = failsafe
    if extra_tag:
        for name, fields in extra_tag.items():
            data["tags"][name].update(fields)
    return parse_config(data, source="test")


def test_runtime_equals_fast_loop_reference() -> None:
    result = run_app(load_config(CFG), scenario="servo", duration=200 * 60)
    assert result.samples == 200
    assert result.ise["y1"] == pytest.approx(4.47381242, abs=1e-6)
    assert result.ise["y2"] == pytest.approx(5.30560706, abs=1e-6)
    assert result.stats.overruns == 0


def test_three_minute_period_runs_from_config() -> None:
    cfg = load_config(CFG)
    cfg = cfg.model_copy(update={"sample_period": 180.0})
    result = run_app(cfg, scenario="servo", duration=400 * 60)
    assert result.samples == 134
    assert abs(result.trend["y1"][-1] - 1.0) < 2e-3


@pytest.mark.parametrize("kind", ["bad", "nan"])
def test_bad_input_holds_output_and_recovers_bumplessly(kind: str) -> None:
    cfg = _with_faults([{"tag": "y1", "start": "300 min", "end": "330 min", "kind": kind}])
    result = run_app(cfg, scenario="training:1", duration=400 * 60)
    tr = result.trend
    t, u1, y1, r1 = tr["t_min"], tr["u1"], tr["y1"], tr["r_y1"]
    window = (t >= 300) & (t < 330)
    assert set(tr["state_y1"][window]) == {"FAILSAFE"} and set(tr["state_y1"][~window]) == {"AUTO"}
    assert np.all(u1[window] == u1[np.argmax(window) - 1])  # held at the last good output
    k = int(np.argmax(t >= 330))  # first good sample again
    e = r1[k] - y1[k]
    assert abs(u1[k] - u1[k - 1]) <= abs(KI1 * e) + 1e-12  # one sample of integral action, no P kick
    assert np.all(np.isfinite(u1)) and np.all(np.abs(u1) <= 1.9)
    assert result.failsafe_samples == {"top": 30, "bottom": 0}
    # the other loop keeps controlling
    assert len(np.unique(tr["u2"][window])) > 1


def test_failsafe_value_action() -> None:
    cfg = _with_faults(
        [{"tag": "y1", "start": "100 min", "end": "110 min"}], failsafe={"action": "value", "value": -0.5}
    )
    tr = run_app(cfg, scenario="servo", duration=150 * 60).trend
    window = (tr["t_min"] >= 100) & (tr["t_min"] < 110)
    assert np.all(tr["u1"][window] == -0.5)


def test_stale_value_detected_by_age() -> None:
    cfg = _with_faults(
        [{"tag": "y1", "start": "100 min", "end": "120 min", "kind": "freeze"}],
        extra_tag={"y1": {"max_age": "2.5 min"}},
    )
    tr = run_app(cfg, scenario="servo", duration=150 * 60).trend
    q = tr["q_y1"]
    t = tr["t_min"]
    # the last update was at t=99: still good at 100 and 101 (age 1, 2 min), stale from 102
    assert list(q[(t >= 100) & (t < 102)]) == ["good"] * 2
    assert set(q[(t >= 102) & (t < 120)]) == {"stale"}
    assert set(tr["state_y1"][(t >= 102) & (t < 120)]) == {"FAILSAFE"}
    assert set(tr["state_y1"][t >= 120]) == {"AUTO"}


def test_tag_io_refuses_non_finite_and_out_of_limit_writes() -> None:
    cfg = load_config(CFG)
    clock = SimClock()

    async def go() -> tuple[bool, float]:
        io = TagIO(cfg, build_drivers(cfg, clock), clock)
        await io.activate()
        await io.write_outputs({"u1": 0.5})
        await io.write_outputs({"u1": math.nan})
        await io.write_outputs({"u1": 7.0})
        readback = await io.read_inputs()
        assert readback["u1"].value == 0.5  # readback: true: the device holds the last accepted write
        await io.close()
        return io.stats.refused_writes, io.drivers["plant"].host.u[0]  # type: ignore[attr-defined]

    refused, applied = asyncio.run(go())
    assert refused == 2 and applied == 0.5


def test_input_outside_limits_is_bad() -> None:
    cfg = _with_faults([], extra_tag={"y1": {"limits": [-0.5, 0.5]}})
    tr = run_app(cfg, scenario="servo", duration=60 * 60).trend
    assert "bad" in set(tr["q_y1"])  # y1 rises past 0.5 toward the unit setpoint
    assert np.all(tr["y1"][tr["q_y1"] == "good"] <= 0.5)


class _SlowClock(SimClock):
    """Simulated time where every step costs ``cost`` seconds (a slow driver)."""

    def __init__(self, cost_at: dict[int, float]) -> None:
        super().__init__()
        self.cost_at = cost_at


def test_scheduler_absolute_deadlines_and_overruns() -> None:
    clock = _SlowClock({3: 2.5, 7: 0.4})
    starts: list[float] = []

    async def step(k: int, deadline: float) -> None:
        starts.append(clock.now())
        clock._now += clock.cost_at.get(len(starts) - 1, 0.1)

    stats = asyncio.run(Scheduler(clock, 1.0, step, periods=8).run())
    # sample 3 took 2.5 s: deadlines 4 and 5 are skipped, the next runs at 6; no drift after,
    # and the run still ends with its last deadline (7): 8 periods, 6 samples run
    assert starts == [0.0, 1.0, 2.0, 3.0, 6.0, 7.0]
    assert stats.overruns == 1 and stats.skipped == 2 and stats.samples == 6


@pytest.mark.timeout(300)  # longer than its own bound (120 s) on a step, so that bound reports first
def test_cli_run_prints_ise_and_writes_trend(tmp_path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "edge.cli", "run", str(CFG), "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "ISE y1:" in proc.stdout and "ISE y2:" in proc.stdout and "900 samples" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["samples"] == 900 and set(summary["ise"]) == {"y1", "y2"}
    header = (out / "trend.csv").read_text().splitlines()[0].split(",")
    for col in ("t_min", "r_y1", "y1", "u1", "u1_p", "u1_i", "u1_d", "u1_n", "state_y1", "q_y1", "d", "q_d"):
        assert col in header
    assert (out / "trend.png").stat().st_size > 10_000


def _wait_for_line(proc: subprocess.Popen, text: str, timeout: float) -> bool:  # type: ignore[type-arg]
    """Read the process's stderr (in a thread) until a line contains ``text``, at most
    ``timeout`` seconds; the lines read are kept for the caller's later checks."""
    import queue
    import threading

    lines: queue.Queue[str] = queue.Queue()
    assert proc.stderr is not None
    stream = proc.stderr

    def pump() -> None:
        for line in stream:
            lines.put(line)
        lines.put("")

    threading.Thread(target=pump, daemon=True).start()
    proc.stderr_lines = []  # type: ignore[attr-defined]
    deadline = time.monotonic() + timeout
    found = False
    while time.monotonic() < deadline and not found:
        try:
            line = lines.get(timeout=max(0.01, deadline - time.monotonic()))
        except queue.Empty:
            break
        if not line:
            break
        proc.stderr_lines.append(line)  # type: ignore[attr-defined]
        found = text in line
    proc.stderr_queue = lines  # type: ignore[attr-defined]
    return found


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_cleanly_writing_safe_outputs(tmp_path, sig) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "edge.cli", "--log-level", "INFO", "run", str(CFG), "--speed", "300", "--out", str(out)],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # wait for the runtime to say it runs with its handlers installed (the full run takes 180 s)
        seen = _wait_for_line(proc, "SIGINT/SIGTERM stop cleanly", timeout=60.0)
        assert seen, "the run never said it was running"
        assert proc.poll() is None, "the run ended before the signal"
        proc.send_signal(sig)
        proc.wait(timeout=30)
        rest = proc.stderr_queue  # type: ignore[attr-defined]
        tail = []
        while True:  # bounded: the pump thread ends with "" at EOF
            line = rest.get(timeout=30)
            if not line:
                break
            tail.append(line)
        stderr = "".join(proc.stderr_lines + tail)  # type: ignore[attr-defined]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert "safe outputs written" in stderr and "Traceback" not in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert 0 < summary["samples"] < 900


def test_engineering_unit_scaling_both_ways() -> None:
    """u1 in EU = raw * 2 + 0.1 and y1 from a raw range: the plant sees raw values."""
    cfg = _with_faults(
        [], extra_tag={"u1": {"scale": {"gain": 2.0, "offset": 0.1}}, "y1": {"scale": {"raw": [0, 10], "eu": [0, 20]}}}
    )
    result = run_app(cfg, scenario="servo", duration=50 * 60)
    tr = result.trend
    # y1 (EU) = 2 * plant y1: the loop regulates the scaled value to the unit setpoint
    assert abs(tr["y1"][-1] - 1.0) < 0.05
    clock = SimClock()

    async def applied() -> float:
        drivers = build_drivers(cfg, clock)
        io = TagIO(cfg, drivers, clock)
        await io.activate()
        await io.write_outputs({"u1": 0.5})
        return drivers["plant"].host.u[0]  # type: ignore[attr-defined]

    assert asyncio.run(applied()) == pytest.approx((0.5 - 0.1) / 2.0)


def test_scheduler_on_wall_clock_waits_for_deadlines() -> None:
    from edge.clock import WallClock

    clock = WallClock()
    starts: list[float] = []

    async def step(k: int, deadline: float) -> None:
        starts.append(clock.now() - deadline)

    t0 = time.monotonic()
    stats = asyncio.run(Scheduler(clock, 0.05, step, periods=10).run())
    elapsed = time.monotonic() - t0
    assert stats.samples == 10 and len(starts) == 10
    assert elapsed >= 9 * 0.05 - 1e-3  # it really waited for the absolute deadlines
    assert elapsed < 5.0 and min(starts) >= 0.0  # never started before its deadline


def test_simulated_clock_with_speed_keeps_absolute_deadlines() -> None:
    """At speed 10, 20 one-second samples each costing 0.05 s of wall time (0.5 s
    simulated): the samples start on their deadlines, not a period after the previous
    one's I/O (which drifted 10 s in 20 samples before), and a slow one is an overrun."""
    clock = SimClock(speed=10.0)
    starts: list[float] = []

    async def step(k: int, deadline: float) -> None:
        starts.append(clock.now())
        await asyncio.sleep(0.05 if k != 10 else 0.25)  # sample 10 takes 2.5 simulated periods

    stats = asyncio.run(Scheduler(clock, 1.0, step, periods=20).run())
    lateness = [s - round(s) for s in starts]
    assert max(lateness) < 0.5 * 10, lateness  # under 0.5 s of wall lateness, even on a loaded machine
    # deadlines 0..10, then 13..19 after the slow sample's two skipped deadlines: the run
    # ends with its 20th period however many were skipped
    assert starts[-1] < 20.5 and stats.overruns >= 1 and stats.skipped >= 2
    assert stats.samples + stats.skipped == 20


def test_stop_ends_the_wait_for_the_next_deadline() -> None:
    """SIGTERM (``stop`` set) while the scheduler waits for its next deadline ends the run
    at once, so the safe outputs are written then, not up to a period later (with a 1 h
    period the wait before the fix lasted the hour: the wait_for below timed out)."""
    from edge.clock import WallClock

    clock = WallClock()
    stop = asyncio.Event()
    ran: list[int] = []

    async def step(k: int, deadline: float) -> None:
        ran.append(k)
        asyncio.get_running_loop().call_soon(stop.set)  # during the wait for deadline 1

    async def main() -> None:
        stats = await asyncio.wait_for(Scheduler(clock, 3600.0, step, periods=10, stop=stop).run(), 20.0)
        assert stats.samples == 1 and ran == [0]

    asyncio.run(main())


def test_the_scheduler_asks_the_clock_whether_its_waits_take_real_time() -> None:
    """The stop-aware wait (a task racing the stop event) is skipped by the clock's
    ``waits_instantly`` alone, never by its class: a clock that is no SimClock but waits
    instantly is awaited in the scheduler's own task, and one that waits for real (a
    SimClock with a ``speed`` among them) still has its wait ended by ``stop``."""

    class Instant:
        waits_instantly = True

        def __init__(self) -> None:
            self.t = 0.0
            self.tasks: set[asyncio.Task[object] | None] = set()

        def now(self) -> float:
            return self.t

        async def sleep_until(self, deadline: float) -> None:
            self.tasks.add(asyncio.current_task())
            self.t = max(self.t, deadline)

    async def nothing(k: int, deadline: float) -> None:
        pass

    async def instant() -> None:
        clock = Instant()
        stats = await Scheduler(clock, 1.0, nothing, periods=5).run()
        assert stats.samples == 5 and clock.tasks == {asyncio.current_task()}, clock.tasks

    asyncio.run(instant())
    assert SimClock().waits_instantly and not SimClock(speed=1e-6).waits_instantly

    stop = asyncio.Event()

    async def then_stop(k: int, deadline: float) -> None:
        asyncio.get_running_loop().call_soon(stop.set)

    async def slow() -> None:  # 3600 s of simulated period at 1e-6 x real time: the wait is ended by stop
        stats = await asyncio.wait_for(
            Scheduler(SimClock(speed=1e-6), 3600.0, then_stop, periods=3, stop=stop).run(), 20.0
        )
        assert stats.samples == 1

    asyncio.run(slow())


def test_a_sample_woken_periods_late_is_stamped_with_its_own_time() -> None:
    """A controller stopped (SIGSTOP) across deadlines wakes with the old deadline's sample
    still to run: it runs once, on the latest deadline due (its trend row stamped with the
    time its values were read), the older ones skipped. Before, it ran stamped with the old
    deadline: the row said t=1 s for values read at 2.8 s (10 s off after the campaign's
    10 s stop)."""

    class StoppedOnce(SimClock):
        """Waking for deadline 2 comes 2.5 periods late, as after a SIGSTOP."""

        async def sleep_until(self, deadline: float) -> None:
            await super().sleep_until(deadline)
            if deadline == 2.0:
                self._now = deadline + 2.5

    clock = StoppedOnce()
    stamped: list[tuple[float, float]] = []

    async def step(k: int, deadline: float) -> None:
        stamped.append((deadline, clock.now()))

    stats = asyncio.run(Scheduler(clock, 1.0, step, periods=10).run())
    assert [d for d, _ in stamped] == [0.0, 1.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0], stamped
    assert all(now - d < 1.0 for d, now in stamped)  # every sample within a period of its stamp
    assert stats.samples + stats.skipped == 10 and stats.skipped == 2
