"""The Prometheus metrics: fed by Snapshots, scraped over HTTP on 127.0.0.1."""

from __future__ import annotations

import asyncio
import math
import re
import socket
import time
import urllib.request

import pytest
import yaml
from conftest import ROOT
from prometheus_client.parser import text_string_to_metric_families
from snapshots import make_snapshot

from drivers.base import DriverHealth, Quality
from edge.clock import SimClock
from edge.config import parse_config
from edge.metrics import Metrics
from edge.snapshot import Alarm

G, U, S, B = Quality.GOOD, Quality.UNCERTAIN, Quality.STALE, Quality.BAD


def _value(text: str, sample: str) -> float:
    """The value of one exposition line, e.g. ``edge_tag_quality{tag="y1"}``."""
    match = re.search(rf"^{re.escape(sample)} (\S+)$", text, re.MULTILINE)
    assert match, f"{sample} not in the metrics"
    return float(match.group(1))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_metrics_from_snapshots() -> None:
    m = Metrics()
    for k in range(10):
        y1_quality = B if 2 <= k < 7 else G  # five bad reads of y1
        m.on_snapshot(
            make_snapshot(
                k,
                pv=(0.25 * k, -0.5),
                pv_quality=(y1_quality, S if k == 9 else G),
                mode=("FAILSAFE" if y1_quality is B else "AUTO", "MAN"),
                d_quality=U,
                network="FROZEN",
                lateness=0.002 if k < 9 else -0.001,  # a sample early counts as on time
                cycle_time=0.0003,
                overruns=1,
                drivers={
                    "plant": DriverHealth("connected", None, {"connects": 2, "timeouts": 3, "frames_lost": 4}),
                    "dcs": DriverHealth("disconnected", "refused", {}),
                },
                alarms=(Alarm("write:u1", "u1 refused", 60.0),),
            )
        )
    text = m.text()
    assert _value(text, 'edge_tag_value{tag="y1"}') == 2.25
    assert _value(text, 'edge_tag_quality{tag="y1"}') == 0.0  # good again
    assert _value(text, 'edge_tag_quality{tag="y2"}') == 2.0  # stale
    assert _value(text, 'edge_tag_quality{tag="d"}') == 1.0  # uncertain
    assert _value(text, 'edge_bad_reads_total{tag="y1"}') == 5.0
    assert _value(text, 'edge_bad_reads_total{tag="d"}') == 10.0
    assert _value(text, 'edge_bad_reads_total{tag="r1"}') == 0.0
    assert _value(text, 'edge_loop_setpoint{loop="top"}') == 1.0
    assert _value(text, 'edge_loop_pv{loop="top"}') == 2.25
    assert _value(text, 'edge_loop_output{loop="bottom"}') == -0.2
    assert _value(text, 'edge_loop_network_share{loop="top"}') == 0.025
    assert _value(text, 'edge_loop_state{loop="top",state="AUTO"}') == 1.0
    assert _value(text, 'edge_loop_state{loop="top",state="FAILSAFE"}') == 0.0
    assert _value(text, 'edge_loop_state{loop="bottom",state="MAN"}') == 1.0
    assert _value(text, 'edge_network_state{state="FROZEN"}') == 1.0
    assert _value(text, 'edge_network_state{state="LEARNING"}') == 0.0
    assert _value(text, "edge_network_on") == 1.0
    assert _value(text, "edge_network_updates") == 9.0
    assert _value(text, "edge_samples_total") == 10.0
    assert _value(text, "edge_overruns") == 1.0
    assert _value(text, "edge_sample_lateness_seconds_count") == 10.0
    assert _value(text, 'edge_sample_lateness_seconds_bucket{le="0.001"}') == 1.0  # the early one, as 0
    assert _value(text, 'edge_sample_lateness_seconds_bucket{le="0.005"}') == 10.0
    assert _value(text, "edge_cycle_time_seconds_sum") == pytest.approx(0.003)
    assert _value(text, 'edge_driver_connected{driver="plant"}') == 1.0
    assert _value(text, 'edge_driver_connected{driver="dcs"}') == 0.0
    assert _value(text, 'edge_driver_connects{driver="plant"}') == 2.0
    assert _value(text, 'edge_driver_timeouts{driver="plant"}') == 3.0
    assert _value(text, 'edge_driver_refused_writes{driver="dcs"}') == 0.0
    assert _value(text, 'edge_driver_exceptions{driver="dcs"}') == 0.0
    assert _value(text, 'edge_driver_counter{counter="frames_lost",driver="plant"}') == 4.0
    assert _value(text, "edge_alarms_active") == 1.0


def test_guard_ratio_and_level_per_loop_nan_where_unknown() -> None:
    """The performance guard's gauges: per loop from the snapshot, NaN for a loop not judged
    and for a snapshot without guard values (no check yet, no network); the exposition with
    NaN parses as the Prometheus text format."""
    m = Metrics()
    m.on_snapshot(make_snapshot(0, guard_active=True, guard_ratio=(1.25, math.nan), guard_level=(1.5, math.nan)))
    text = m.text()
    assert _value(text, "edge_network_guard_active") == 1.0
    assert _value(text, 'edge_network_guard_ratio{loop="top"}') == 1.25
    assert _value(text, 'edge_network_guard_level{loop="top"}') == 1.5  # above 1: tripped
    assert math.isnan(_value(text, 'edge_network_guard_ratio{loop="bottom"}'))
    assert math.isnan(_value(text, 'edge_network_guard_level{loop="bottom"}'))
    m.on_snapshot(make_snapshot(1, network="NONE"))
    text = m.text()
    assert _value(text, "edge_network_guard_active") == 0.0
    families = {f.name: f for f in text_string_to_metric_families(text)}
    for name in ("edge_network_guard_ratio", "edge_network_guard_level"):
        assert families[name].type == "gauge"
        samples = {s.labels["loop"]: s.value for s in families[name].samples}
        assert samples.keys() == {"top", "bottom"} and all(math.isnan(v) for v in samples.values())


def test_recommission_phase_as_a_state_gauge_and_its_adoptions() -> None:
    """Re-commissioning's gauges: 1 for the current phase and 0 for the others, the adoptions
    as given; with none attached (phase "") every phase 0 and no adoptions, the family still
    there (as edge_network_state shows NONE)."""
    m = Metrics()
    for phase in ("idle", "recording", "working"):
        m.on_snapshot(make_snapshot(0, recommission_phase=phase, recommission_adoptions=2))
        text = m.text()
        for other in ("idle", "recording", "working"):
            assert _value(text, f'edge_network_recommission_phase{{phase="{other}"}}') == float(other == phase)
        assert _value(text, "edge_network_recommission_adoptions") == 2.0
    m.on_snapshot(make_snapshot(1))  # a network without re-commissioning
    families = {f.name: f for f in text_string_to_metric_families(m.text())}
    phases = {s.labels["phase"]: s.value for s in families["edge_network_recommission_phase"].samples}
    assert phases == {"idle": 0.0, "recording": 0.0, "working": 0.0}
    assert families["edge_network_recommission_phase"].type == "gauge"
    assert [s.value for s in families["edge_network_recommission_adoptions"].samples] == [0.0]


def test_metrics_served_on_loopback_and_closed() -> None:
    m = Metrics()
    port = m.serve("127.0.0.1", 0)
    try:
        m.on_snapshot(make_snapshot(0, network="NONE"))
        url = f"http://127.0.0.1:{port}/metrics"
        text = urllib.request.urlopen(url, timeout=5).read().decode()
        assert _value(text, 'edge_network_state{state="NONE"}') == 1.0
        assert _value(text, "edge_network_on") == 0.0
        # the scrape parses as the Prometheus text format (prometheus_client's own parser)
        families = {f.name: f for f in text_string_to_metric_families(text)}
        assert families["edge_tag_quality"].type == "gauge" and families["edge_samples"].type == "counter"
        assert families["edge_sample_lateness_seconds"].type == "histogram"
        assert {s.labels["tag"] for s in families["edge_tag_value"].samples} == {"y1", "y2", "r1", "r2", "d"}
    finally:
        m.close()
    m.close()  # idempotent
    with pytest.raises(OSError):
        urllib.request.urlopen(url, timeout=5)
    assert "edge_samples_total 1.0" in m.text()  # still readable after close


def test_metrics_scraped_during_run() -> None:
    """End to end through the runtime: the endpoint answers while the run goes and shows
    the injected 5-minute fault of y1 (five bad reads); the run is stopped once seen."""
    data = yaml.safe_load((ROOT / "config" / "woodberry-sim.yaml").read_text())
    data["run"]["metrics_port"] = 0  # any free port: the runtime tells which
    data["drivers"]["plant"]["options"]["faults"] = [{"tag": "y1", "start": "0 min", "end": "5 min"}]
    cfg = parse_config(data, source="test")
    from edge.runtime import ControlApp, run_async

    async def go() -> tuple[str, int]:
        ready = asyncio.Event()
        stop = asyncio.Event()
        apps: list[ControlApp] = []

        def on_ready(app: ControlApp) -> None:
            apps.append(app)
            ready.set()

        # 20 samples/s for at most 600 samples: long enough on a loaded machine, stopped early
        run = asyncio.create_task(
            run_async(cfg, duration=600 * 60, clock=SimClock(speed=20 * 60), stop=stop, on_ready=on_ready)
        )
        await asyncio.wait_for(ready.wait(), timeout=30)
        url = f"http://127.0.0.1:{apps[0].metrics_port}/metrics"
        text = ""
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not run.done():
            text = await asyncio.to_thread(lambda: urllib.request.urlopen(url, timeout=5).read().decode())
            if 'edge_bad_reads_total{tag="y1"} 5.0' in text and _value(text, "edge_samples_total") >= 8:
                break  # the fault (samples 0-4) is over and the loop back in AUTO
            await asyncio.sleep(0.05)  # between two scrapes; the loop ends on the condition
        stop.set()
        result = await run
        return text, result.samples

    text, samples = asyncio.run(go())
    assert 'edge_bad_reads_total{tag="y1"} 5.0' in text  # the injected 5-minute fault
    assert _value(text, 'edge_loop_state{loop="top",state="AUTO"}') == 1.0  # back in AUTO after it
    assert _value(text, 'edge_tag_quality{tag="y1"}') == 0.0
    assert _value(text, "edge_samples_total") >= 8
    assert "edge_sample_lateness_seconds_bucket" in text
    assert 8 <= samples < 600  # stopped early, by the test
