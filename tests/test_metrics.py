"""The Prometheus endpoint, scraped over HTTP on 127.0.0.1 while a run is going."""

from __future__ import annotations

import asyncio
import socket
import urllib.request

import yaml
from conftest import ROOT

from edge.clock import SimClock
from edge.config import parse_config
from edge.runtime import run_async


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_metrics_scraped_during_run() -> None:
    data = yaml.safe_load((ROOT / "config" / "woodberry-sim.yaml").read_text())
    port = _free_port()
    data["run"]["metrics_port"] = port
    data["drivers"]["plant"]["options"]["faults"] = [{"tag": "y1", "start": "0 min", "end": "5 min"}]
    cfg = parse_config(data, source="test")

    async def go() -> str:
        run = asyncio.create_task(run_async(cfg, duration=40 * 60, clock=SimClock(speed=20 * 60)))  # 20 samples/s
        text = ""
        for _ in range(50):  # bounded: at most ~5 s
            await asyncio.sleep(0.1)
            try:
                text = await asyncio.to_thread(
                    lambda: urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2).read().decode()
                )
            except OSError:
                continue
            if 'edge_bad_reads_total{tag="y1"} 5.0' in text:
                break
        await run
        return text

    text = asyncio.run(go())
    assert 'edge_loop_state{loop="top",state="AUTO"}' in text
    assert 'edge_tag_quality{tag="y1"}' in text
    assert 'edge_bad_reads_total{tag="y1"} 5.0' in text  # the injected 5-minute fault
    assert "edge_sample_lateness_seconds_bucket" in text
