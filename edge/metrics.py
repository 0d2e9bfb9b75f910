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
  FAILSAFE, INIT: waiting for the output the device holds, nothing written), 0 for the others; ``edge_loop_write_failures{loop}``: consecutive refused
  writes of the output.
* ``edge_network_state{state}``: 1 for NONE, OFF, FROZEN or LEARNING; ``edge_network_on``:
  1 while the network's share is applied (FROZEN or LEARNING); ``edge_network_updates``,
  ``edge_network_rollbacks``.
* the performance guard (edge/neural/guard.py): ``edge_network_guard_active`` (1 while it
  can judge: responses recorded, enabled, not suspended); per loop at its last check
  ``edge_network_guard_ratio{loop}`` (actual / predicted PI-only ISE over its window) and
  ``edge_network_guard_level{loop}`` (1.0 is the trip line: above it at a check, or at
  ``guard.persist`` checks in a row, the network is switched off). Both NaN before the first
  check, for a loop not judged and without a network (``edge_network_guard_level > 0.8``
  warns before a trip; NaN compares false).
* re-commissioning after a detected plant change (edge/recommission.py):
  ``edge_network_recommission_phase{phase}``: 1 for its current phase (idle, recording,
  working), 0 for the others, all 0 when none is attached; ``edge_network_recommission_adoptions``:
  retrained copies adopted since the start (0 when none is attached).
* ``edge_samples_total``, ``edge_overruns``, ``edge_skipped_samples``;
  ``edge_sample_lateness_seconds`` and ``edge_cycle_time_seconds`` (histograms; the
  cycle is the sample's work from read to write).
* per driver, from its health: ``edge_driver_connected{driver}`` (1 or 0) and its
  counters ``edge_driver_connects``, ``edge_driver_timeouts``, ``edge_driver_exceptions``,
  ``edge_driver_refused_writes`` (``DriverHealth.counters`` keys ``connects``,
  ``timeouts``, ``exceptions``, ``refused_writes``; 0 when a driver does not count
  one); any other counter as ``edge_driver_counter{driver,counter}``.
* ``edge_alarms_active``: the number of active alarms.

Cost: a sample stores its Snapshot (immutable) and counts the not-good reads; the
gauges are made from the last Snapshot when Prometheus scrapes (a custom collector,
prometheus_client's way to export another system's state), so the control loop pays a
few microseconds per sample rather than one locked ``Gauge.set`` per value.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Histogram, generate_latest, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric

from drivers.base import Quality
from edge.snapshot import Snapshot, loop_values

log = logging.getLogger("edge.metrics")

QUALITY_CODE = {Quality.GOOD: 0, Quality.UNCERTAIN: 1, Quality.STALE: 2, Quality.BAD: 3}
LOOP_STATES = ("AUTO", "MAN", "FAILSAFE", "INIT")
NETWORK_STATES = ("NONE", "OFF", "FROZEN", "LEARNING")
RECOMMISSION_PHASES = ("idle", "recording", "working")  # edge.recommission.Recommissioner.phase
DRIVER_COUNTERS = ("connects", "timeouts", "exceptions", "refused_writes")

_LATENESS_BUCKETS = (0.0005, 0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0, 5.0)
_CYCLE_BUCKETS = (0.0001, 0.0005, 0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0)


class Metrics:
    """Observer of the Snapshot holding the run's Prometheus registry (see the module doc)."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.lateness = Histogram(
            "edge_sample_lateness_seconds",
            "Sample start minus its deadline",
            registry=self.registry,
            buckets=_LATENESS_BUCKETS,
        )
        self.cycle_time = Histogram(
            "edge_cycle_time_seconds",
            "Work of one sample, read to write",
            registry=self.registry,
            buckets=_CYCLE_BUCKETS,
        )
        self._lock = threading.Lock()  # on_snapshot runs in the control task, collect in the HTTP thread
        self._last: Snapshot | None = None
        self._samples = 0
        self._not_good: dict[str, int] = {}
        self.registry.register(self)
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
        with self._lock:
            self._last = snap
            self._samples += 1
            for name, tag in snap.tags.items():
                if tag.quality is not Quality.GOOD:
                    self._not_good[name] = self._not_good.get(name, 0) + 1
        self.lateness.observe(max(snap.health.lateness, 0.0))
        self.cycle_time.observe(max(snap.health.cycle_time, 0.0))

    def collect(self) -> Iterator[Metric]:
        """The registry's collector: every metric but the histograms, from the last Snapshot."""
        with self._lock:
            snap, samples, not_good = self._last, self._samples, dict(self._not_good)
        yield CounterMetricFamily("edge_samples", "Samples executed", value=samples)
        if snap is None:
            return
        value = GaugeMetricFamily("edge_tag_value", "Last value read, engineering units", labels=["tag"])
        quality = GaugeMetricFamily(
            "edge_tag_quality", "Quality of the last read: 0 good, 1 uncertain, 2 stale, 3 bad", labels=["tag"]
        )
        bad = CounterMetricFamily("edge_bad_reads", "Reads whose quality was not good", labels=["tag"])
        for name, tag in snap.tags.items():
            value.add_metric([name], tag.value)
            quality.add_metric([name], QUALITY_CODE[tag.quality])
            bad.add_metric([name], not_good.get(name, 0))
        yield from (value, quality, bad)

        def per_loop(metric: str, doc: str) -> GaugeMetricFamily:
            return GaugeMetricFamily(metric, doc, labels=["loop"])

        sp = per_loop("edge_loop_setpoint", "Setpoint in use")
        pv = per_loop("edge_loop_pv", "Measurement")
        out = per_loop("edge_loop_output", "Output written")
        un = per_loop("edge_loop_network_share", "Neural share Un of the output")
        failures = per_loop("edge_loop_write_failures", "Consecutive refused writes of the loop's output")
        state = GaugeMetricFamily("edge_loop_state", "1 for the loop's current state", labels=["loop", "state"])
        for lp in snap.loops:
            for family, v in ((sp, lp.sp), (pv, lp.pv), (out, lp.out), (un, lp.un), (failures, lp.write_failures)):
                family.add_metric([lp.name], v)
            for s in LOOP_STATES:
                state.add_metric([lp.name, s], 1.0 if s == lp.mode else 0.0)
        yield from (sp, pv, out, un, state, failures)

        net = snap.network
        net_state = GaugeMetricFamily("edge_network_state", "1 for the network's current state", labels=["state"])
        for s in NETWORK_STATES:
            net_state.add_metric([s], 1.0 if s == net.state else 0.0)
        yield net_state
        on = net.state in ("FROZEN", "LEARNING")
        yield GaugeMetricFamily("edge_network_on", "1 when the neural share is applied", value=1.0 if on else 0.0)
        yield GaugeMetricFamily("edge_network_updates", "Learning steps of the network", value=net.updates)
        yield GaugeMetricFamily("edge_network_rollbacks", "Rollbacks by the supervisor", value=net.rollbacks)
        yield GaugeMetricFamily(
            "edge_network_guard_active",
            "1 while the performance guard can judge",
            value=1.0 if net.guard_active else 0.0,
        )
        n = len(snap.loops)
        g_ratio = per_loop("edge_network_guard_ratio", "Performance guard: actual / predicted PI-only ISE, last check")
        g_level = per_loop("edge_network_guard_level", "Performance guard: the network is switched off above 1")
        for lp, r, m in zip(snap.loops, loop_values(net.guard_ratio, n), loop_values(net.guard_level, n)):
            g_ratio.add_metric([lp.name], r)
            g_level.add_metric([lp.name], m)
        yield from (g_ratio, g_level)
        rc_phase = GaugeMetricFamily(
            "edge_network_recommission_phase", "1 for the re-commissioning's current phase", labels=["phase"]
        )
        for ph in RECOMMISSION_PHASES:
            rc_phase.add_metric([ph], 1.0 if ph == net.recommission_phase else 0.0)
        yield rc_phase
        yield GaugeMetricFamily(
            "edge_network_recommission_adoptions",
            "Re-commissioned copies of the network adopted since the start",
            value=net.recommission_adoptions,
        )

        h = snap.health
        yield GaugeMetricFamily("edge_overruns", "Samples that ended after the next deadline", value=h.overruns)
        yield GaugeMetricFamily("edge_skipped_samples", "Deadlines skipped after overruns", value=h.skipped)
        connected = GaugeMetricFamily("edge_driver_connected", "1 while the driver is connected", labels=["driver"])
        known = {
            name: GaugeMetricFamily(
                f"edge_driver_{name}", f"Driver counter {name!r} (from its health)", labels=["driver"]
            )
            for name in DRIVER_COUNTERS
        }
        other = GaugeMetricFamily(
            "edge_driver_counter", "Other driver counters (from its health)", labels=["driver", "counter"]
        )
        for driver, health in h.drivers.items():
            connected.add_metric([driver], 1.0 if health.connected else 0.0)
            for name, family in known.items():
                family.add_metric([driver], health.counters.get(name, 0))
            for name, count in health.counters.items():
                if name not in known:
                    other.add_metric([driver, name], count)
        yield connected
        yield from known.values()
        yield other
        yield GaugeMetricFamily("edge_alarms_active", "Active alarms", value=len(h.alarms))
