"""Prometheus metrics of a running controller, for the operator's dashboards.

``Metrics`` is an observer of the per-sample ``Snapshot``. Each run has its own
registry (no global state); the HTTP endpoint is opt-in (``serve``), on loopback unless
the configuration names another address (``run.metrics_host``).

Exported (labels in braces):

* ``edge_tag_value{tag}``, ``edge_tag_quality{tag}``: the last value read (engineering
  units) and its quality as a number: 0 good, 1 uncertain, 2 stale, 3 bad (higher is
  worse, so ``max()`` over tags is the worst one); ``edge_bad_reads_total{tag}``: reads
  whose quality was not good.
* ``edge_loop_setpoint``, ``edge_loop_pv``, ``edge_loop_output``, ``edge_loop_network_share``
  ``{loop}``; ``edge_loop_state{loop,state}``: 1 for the loop's state (AUTO, MAN,
  FAILSAFE), 0 for the others; ``edge_loop_write_failures{loop}``: consecutive refused
  writes of the output.
* ``edge_network_state{state}``: 1 for NONE, OFF, FROZEN or LEARNING; ``edge_network_on``:
  1 while the network's share is applied (FROZEN or LEARNING); ``edge_network_updates``,
  ``edge_network_rollbacks``.
* ``edge_samples_total``, ``edge_overruns``, ``edge_skipped_samples``;
  ``edge_sample_lateness_seconds`` and ``edge_cycle_time_seconds`` (histograms; the
  cycle is the sample's work from read to write).
* per driver, from its health: ``edge_driver_connected{driver}`` (1 or 0) and its
  counters ``edge_driver_connects``, ``edge_driver_timeouts``, ``edge_driver_exceptions``,
  ``edge_driver_refused_writes`` (``DriverHealth.counters`` keys ``connects``,
  ``timeouts``, ``exceptions``, ``refused_writes``; 0 when a driver does not count
  one); any other counter as ``edge_driver_counter{driver,counter}``.
* ``edge_alarms_active``: the number of active alarms.
"""

from __future__ import annotations

import logging
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest, start_http_server

from drivers.base import Quality
from edge.snapshot import Snapshot

log = logging.getLogger("edge.metrics")

QUALITY_CODE = {Quality.GOOD: 0, Quality.UNCERTAIN: 1, Quality.STALE: 2, Quality.BAD: 3}
LOOP_STATES = ("AUTO", "MAN", "FAILSAFE")
NETWORK_STATES = ("NONE", "OFF", "FROZEN", "LEARNING")
DRIVER_COUNTERS = ("connects", "timeouts", "exceptions", "refused_writes")

_LATENESS_BUCKETS = (0.0005, 0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0, 5.0)
_CYCLE_BUCKETS = (0.0001, 0.0005, 0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0)


class _Tag:
    """The labelled children of one tag, looked up once (labels() per sample is the cost)."""

    __slots__ = ("bad", "quality", "value")

    def __init__(self, m: Metrics, tag: str) -> None:
        self.value = m.tag_value.labels(tag)
        self.quality = m.tag_quality.labels(tag)
        self.bad = m.bad_reads.labels(tag)


class _Loop:
    __slots__ = ("out", "pv", "sp", "state", "un", "write_failures")

    def __init__(self, m: Metrics, loop: str) -> None:
        self.sp = m.loop_sp.labels(loop)
        self.pv = m.loop_pv.labels(loop)
        self.out = m.loop_out.labels(loop)
        self.un = m.loop_un.labels(loop)
        self.write_failures = m.loop_write_failures.labels(loop)
        self.state = {s: m.loop_state.labels(loop, s) for s in LOOP_STATES}


class Metrics:
    """Observer of the Snapshot holding the run's Prometheus registry (see the module doc)."""

    def __init__(self) -> None:
        self.registry = r = CollectorRegistry()
        self.tag_value = Gauge("edge_tag_value", "Last value read, engineering units", ["tag"], registry=r)
        self.tag_quality = Gauge(
            "edge_tag_quality", "Quality of the last read: 0 good, 1 uncertain, 2 stale, 3 bad", ["tag"], registry=r
        )
        self.bad_reads = Counter("edge_bad_reads", "Reads whose quality was not good", ["tag"], registry=r)
        self.loop_sp = Gauge("edge_loop_setpoint", "Setpoint in use", ["loop"], registry=r)
        self.loop_pv = Gauge("edge_loop_pv", "Measurement", ["loop"], registry=r)
        self.loop_out = Gauge("edge_loop_output", "Output written", ["loop"], registry=r)
        self.loop_un = Gauge("edge_loop_network_share", "Neural share Un of the output", ["loop"], registry=r)
        self.loop_state = Gauge("edge_loop_state", "1 for the loop's current state", ["loop", "state"], registry=r)
        self.loop_write_failures = Gauge(
            "edge_loop_write_failures", "Consecutive refused writes of the loop's output", ["loop"], registry=r
        )
        self.network_state = Gauge("edge_network_state", "1 for the network's current state", ["state"], registry=r)
        self.network_on = Gauge("edge_network_on", "1 when the neural share is applied", registry=r)
        self.network_updates = Gauge("edge_network_updates", "Learning steps of the network", registry=r)
        self.network_rollbacks = Gauge("edge_network_rollbacks", "Rollbacks by the supervisor", registry=r)
        self.samples = Counter("edge_samples", "Samples executed", registry=r)
        self.overruns = Gauge("edge_overruns", "Samples that ended after the next deadline", registry=r)
        self.skipped = Gauge("edge_skipped_samples", "Deadlines skipped after overruns", registry=r)
        self.lateness = Histogram(
            "edge_sample_lateness_seconds", "Sample start minus its deadline", registry=r, buckets=_LATENESS_BUCKETS
        )
        self.cycle_time = Histogram(
            "edge_cycle_time_seconds", "Work of one sample, read to write", registry=r, buckets=_CYCLE_BUCKETS
        )
        self.driver_connected = Gauge(
            "edge_driver_connected", "1 while the driver is connected", ["driver"], registry=r
        )
        self.driver_counters = {
            name: Gauge(f"edge_driver_{name}", f"Driver counter {name!r} (from its health)", ["driver"], registry=r)
            for name in DRIVER_COUNTERS
        }
        self.driver_other = Gauge(
            "edge_driver_counter", "Other driver counters (from its health)", ["driver", "counter"], registry=r
        )
        self.alarms_active = Gauge("edge_alarms_active", "Active alarms", registry=r)
        self._tags: dict[str, _Tag] = {}
        self._loops: dict[str, _Loop] = {}
        self._server: Any = None
        self._thread: Any = None

    def serve(self, host: str, port: int) -> int:
        """Start the HTTP endpoint on ``host`` (the config's default is 127.0.0.1); returns
        the bound port (``port`` 0 picks a free one). Raises OSError if it cannot bind."""
        self.close()
        self._server, self._thread = start_http_server(port, addr=host, registry=self.registry)
        bound = int(self._server.server_port)
        log.info("metrics on http://%s:%d/metrics", host, bound)
        return bound

    def close(self) -> None:
        """Stop the endpoint (idempotent); the registry stays readable through ``text()``."""
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._thread.join(timeout=5)
            self._server = self._thread = None

    def text(self) -> str:
        """The exposition text, as a scrape would return it."""
        return generate_latest(self.registry).decode()

    def on_snapshot(self, snap: Snapshot) -> None:
        for name, tag in snap.tags.items():
            m = self._tags.get(name)
            if m is None:
                m = self._tags[name] = _Tag(self, name)
            m.value.set(tag.value)
            m.quality.set(QUALITY_CODE[tag.quality])
            if tag.quality is not Quality.GOOD:
                m.bad.inc()
        for lp in snap.loops:
            ml = self._loops.get(lp.name)
            if ml is None:
                ml = self._loops[lp.name] = _Loop(self, lp.name)
            ml.sp.set(lp.sp)
            ml.pv.set(lp.pv)
            ml.out.set(lp.out)
            ml.un.set(lp.un)
            ml.write_failures.set(lp.write_failures)
            for state, gauge in ml.state.items():
                gauge.set(1.0 if state == lp.mode else 0.0)
        net = snap.network
        for state in NETWORK_STATES:
            self.network_state.labels(state).set(1.0 if state == net.state else 0.0)
        self.network_on.set(1.0 if net.state in ("FROZEN", "LEARNING") else 0.0)
        self.network_updates.set(net.updates)
        self.network_rollbacks.set(net.rollbacks)
        h = snap.health
        self.samples.inc()
        self.overruns.set(h.overruns)
        self.skipped.set(h.skipped)
        self.lateness.observe(max(h.lateness, 0.0))
        self.cycle_time.observe(max(h.cycle_time, 0.0))
        for driver, health in h.drivers.items():
            self.driver_connected.labels(driver).set(1.0 if health.connected else 0.0)
            for name, gauge in self.driver_counters.items():
                gauge.labels(driver).set(health.counters.get(name, 0))
            for name, count in health.counters.items():
                if name not in self.driver_counters:
                    self.driver_other.labels(driver, name).set(count)
        self.alarms_active.set(len(h.alarms))
