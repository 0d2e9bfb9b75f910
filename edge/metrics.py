"""Prometheus metrics of a running controller, for the operator's dashboards.

Per tag: value and quality; per loop: setpoint, measurement, output, state; counters
of samples, overruns, bad reads and write errors; sample lateness as a histogram.
Each run has its own registry (no global state), served over HTTP only when
``run.metrics_port`` is set, on ``run.metrics_host`` (loopback by default).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest, start_http_server

from drivers.base import Quality, Reading

log = logging.getLogger("edge.metrics")

_QUALITY_CODE = {Quality.GOOD: 0, Quality.STALE: 1, Quality.BAD: 2}


class Metrics:
    def __init__(self, loops: Sequence[str]) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.tag_value = Gauge("edge_tag_value", "Last value read, engineering units", ["tag"], registry=r)
        self.tag_quality = Gauge(
            "edge_tag_quality", "Quality of the last read: 0 good, 1 stale, 2 bad", ["tag"], registry=r
        )
        self.loop_sp = Gauge("edge_loop_setpoint", "Setpoint in use", ["loop"], registry=r)
        self.loop_pv = Gauge("edge_loop_pv", "Measurement", ["loop"], registry=r)
        self.loop_out = Gauge("edge_loop_output", "Output written", ["loop"], registry=r)
        self.loop_un = Gauge("edge_loop_network_share", "Neural share Un of the output", ["loop"], registry=r)
        self.loop_state = Gauge("edge_loop_state", "1 for the loop's current state", ["loop", "state"], registry=r)
        self.network_on = Gauge("edge_network_on", "1 when the neural share is applied", registry=r)
        self.samples = Counter("edge_samples", "Samples executed", registry=r)
        self.overruns = Gauge("edge_overruns", "Samples that ended after the next deadline", registry=r)
        self.bad_reads = Counter("edge_bad_reads", "Reads with bad or stale quality", ["tag"], registry=r)
        self.write_errors = Gauge("edge_write_errors", "Driver write failures", registry=r)
        self.lateness = Histogram(
            "edge_sample_lateness_seconds",
            "Sample start minus its deadline",
            registry=r,
            buckets=(0.0005, 0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0, 5.0),
        )
        self._loops = list(loops)
        self._server = None

    def serve(self, host: str, port: int) -> int:
        """Start the HTTP endpoint; returns the bound port (``port`` 0 picks a free one)."""
        server, _thread = start_http_server(port, addr=host, registry=self.registry)
        self._server = server
        bound = int(server.server_port)
        log.info("metrics on http://%s:%d/metrics", host, bound)
        return bound

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None

    def record(
        self,
        readings: Mapping[str, Reading],
        loops: Sequence[tuple[float, float, float, float, str]],
        network_on: bool,
        lateness: float,
        overruns: int,
        write_errors: int,
    ) -> None:
        """One sample. ``loops``: (sp, pv, out, un, state) per loop, in config order."""
        self.samples.inc()
        self.lateness.observe(max(lateness, 0.0))
        self.overruns.set(overruns)
        self.write_errors.set(write_errors)
        for tag, reading in readings.items():
            self.tag_value.labels(tag).set(reading.value)
            self.tag_quality.labels(tag).set(_QUALITY_CODE[reading.quality])
            if reading.quality is not Quality.GOOD:
                self.bad_reads.labels(tag).inc()
        for name, (sp, pv, out, un, state) in zip(self._loops, loops):
            self.loop_sp.labels(name).set(sp)
            self.loop_pv.labels(name).set(pv)
            self.loop_out.labels(name).set(out)
            self.loop_un.labels(name).set(un)
            for s in ("AUTO", "MAN", "FAILSAFE"):
                self.loop_state.labels(name, s).set(1.0 if s == state else 0.0)
        self.network_on.set(1.0 if network_on else 0.0)

    def text(self) -> str:
        return generate_latest(self.registry).decode()
