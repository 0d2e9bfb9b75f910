"""The runtime's side of the driver contract, end to end on the simulator driver:
refused writes reach the loop, readback mismatches raise alarms, UNCERTAIN follows the
tag's policy, and every sample publishes one Snapshot to the observers."""

from __future__ import annotations

import logging
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import ROOT

from edge.config import parse_config
from edge.errors import ConfigError
from edge.runtime import run_app
from edge.snapshot import Snapshot

CFG = ROOT / "config" / "woodberry-sim.yaml"


def _cfg(faults: list[dict[str, Any]] | None = None, tags: dict[str, dict[str, Any]] | None = None, **top: Any):  # type: ignore[no-untyped-def]
    data = yaml.safe_load(CFG.read_text())
    data["drivers"]["plant"]["options"]["faults"] = faults or []
    for name, fields in (tags or {}).items():
        data["tags"].setdefault(name, {}).update(fields)
    data.update(top)
    return parse_config(data, source="test")


class Recorder:
    """An observer that keeps every snapshot (a test's view of what the face would see)."""

    def __init__(self) -> None:
        self.snaps: list[Snapshot] = []
        self.closed = False

    def on_snapshot(self, snap: Snapshot) -> None:
        self.snaps.append(snap)

    def close(self) -> None:
        self.closed = True


def test_every_sample_publishes_a_snapshot_to_observers() -> None:
    rec = Recorder()
    result = run_app(_cfg(), scenario="servo", duration=20 * 60, observers=[rec])
    assert len(rec.snaps) == result.samples == 20 and rec.closed
    last = rec.snaps[-1]
    assert [lp.name for lp in last.loops] == ["top", "bottom"] and last.k == 19 and last.t == 19 * 60
    top = last.loops[0]
    assert top.out == pytest.approx(top.up + top.ui + top.ud + top.un)
    assert top.mode == "AUTO" and top.kc == 0.2 and top.out_limits == (-1.9, 1.9)
    assert last.tags["y1"].quality.value == "good" and last.network.state == "NONE"
    assert last.health.drivers["plant"].state == "connected" and last.health.alarms == ()


def test_refused_writes_put_the_loop_in_failsafe_then_it_returns(caplog: pytest.LogCaptureFixture) -> None:
    rec = Recorder()
    cfg = _cfg([{"tag": "u1", "start": "100 min", "end": "110 min", "kind": "refuse"}])
    with caplog.at_level(logging.INFO):
        result = run_app(cfg, scenario="training:1", duration=140 * 60, observers=[rec])
    modes = [s.loops[0].mode for s in rec.snaps]
    # writes at 100, 101, 102 refused (max_failed_writes 3): fail-safe from 103 while refused
    assert modes[99:103] == ["AUTO"] * 4 and set(modes[103:111]) == {"FAILSAFE"} and set(modes[111:]) == {"AUTO"}
    assert "refused" in rec.snaps[105].loops[0].failsafe_reason
    held = [s.loops[0].out for s in rec.snaps[103:111]]
    assert len(set(held)) == 1  # the output (and the integrator) hold while the plant refuses it
    assert any(a.key == "write.u1" for a in rec.snaps[105].health.alarms)
    assert rec.snaps[-1].health.alarms == ()
    assert result.io_errors["refused_by_tag"] == {"u1": 10}
    refusal_logs = [r for r in caplog.records if "write of u1" in r.getMessage() and "refused" in r.getMessage()]
    assert len(refusal_logs) == 1  # logged on change, not every sample
    assert result.failsafe_samples["top"] == 8 and result.failsafe_samples["bottom"] == 0


def test_readback_mismatch_raises_an_alarm() -> None:
    rec = Recorder()
    cfg = _cfg(
        [{"tag": "u1", "start": "5 min", "end": "15 min", "kind": "ignore"}],
        tags={"u1": {"readback": True}},
    )
    run_app(cfg, scenario="servo", duration=30 * 60, observers=[rec])
    alarmed = [any(a.key == "readback.u1" for a in s.health.alarms) for s in rec.snaps]
    assert not any(alarmed[:5]) and all(alarmed[6:15]) and not any(alarmed[17:])
    assert rec.snaps[10].tags["u1"].quality.value == "good"  # the held value is read each sample


@pytest.mark.parametrize(("policy", "failsafe"), [("failsafe", 10), ("use", 0), ("hold", 0)])
def test_uncertain_pv_follows_its_tag_policy(policy: str, failsafe: int) -> None:
    cfg = _cfg(
        [{"tag": "y1", "start": "100 min", "end": "110 min", "kind": "uncertain"}],
        tags={"y1": {"uncertain": policy, "max_age": "30 min"}},
    )
    result = run_app(cfg, scenario="training:1", duration=130 * 60)
    assert result.failsafe_samples["top"] == failsafe
    assert set(result.trend["q_y1"][100:110]) == {"uncertain"}


@pytest.mark.timeout(300)  # longer than its own bound (120 s) on a step, so that bound reports first
def test_no_good_sample_prints_no_ise(tmp_path) -> None:  # type: ignore[no-untyped-def]
    data = yaml.safe_load(CFG.read_text())
    data["drivers"]["plant"]["options"]["faults"] = [{"tag": "y1", "start": "0 min", "end": "1000 min"}]
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = subprocess.run(
        [sys.executable, "-m", "edge.cli", "run", str(path), "--duration", "10 min", "--out", str(tmp_path / "o")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "ISE y1: n/a" in proc.stdout and "ISE y2: " in proc.stdout and "n/a" not in proc.stdout.split("ISE y2")[1]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"tags": {"u1": {"readback": False}}, "loops_sp": "u1"}, "is an output (writable: true) that is never read"),
        ({"tags": {"y1": {"readback": True}}}, "readback applies to outputs"),
        ({"tags": {"y1": {"max_age": "3 min", "max_age_by": "source"}}}, "needs 'run.clocks_in_sync: true'"),
        ({"run": {"metrics_host": "0.0.0.0"}}, "not a loopback address"),
        ({"tags": {"u1": {"max_failed_writes": 0}}}, "tags.u1.max_failed_writes"),
    ],
)
def test_contract_keys_are_validated(change: dict[str, Any], message: str) -> None:
    data = yaml.safe_load(CFG.read_text())
    for name, fields in change.get("tags", {}).items():
        data["tags"][name].update(fields)
    if "loops_sp" in change:
        data["loops"][0]["sp"] = change["loops_sp"]
    data.setdefault("run", {}).update(change.get("run", {}))
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_config(data, source="test.yaml")


def test_a_readback_output_may_serve_as_a_loop_input() -> None:
    """The shape that crashed at the first sample (a writable tag as SP) is fine once read."""
    data = yaml.safe_load(CFG.read_text())
    data["tags"]["u2"]["readback"] = True
    data["tags"]["y2"]["limits"] = [-1000, 1000]
    data["loops"][1]["sp"] = "u2"
    result = run_app(parse_config(data, source="test"), scenario="servo", duration=5 * 60)
    assert result.samples == 5 and np.all(np.isfinite(result.trend["u2"]))


def test_metrics_port_in_use_is_one_clear_error() -> None:
    import socket

    from edge.errors import EdgeError

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        data = yaml.safe_load(CFG.read_text())
        data["run"]["metrics_port"] = busy.getsockname()[1]
        cfg = parse_config(data, source="test")
        with pytest.raises(EdgeError, match=r"cannot serve metrics on 127\.0\.0\.1"):
            run_app(cfg, duration=60.0)
