"""Start and restart of the loops through the runtime (issue 21 item 3): from the readback
of the output; without one, INIT (nothing written) until the policy or an operator's
release; after a reconnect of the output's driver, from the device's value again."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import ROOT

from edge.commands import Command, Kind
from edge.config import parse_config
from edge.errors import ConfigError
from edge.metrics import Metrics
from edge.runtime import ControlApp, run_app
from edge.snapshot import Snapshot
from edge.yaml_lines import load_yaml_with_lines

CFG = ROOT / "config" / "woodberry-sim.yaml"
KI1 = 0.2 * 1 / 4.44  # Kc*T/tauI of loop 1 at 1 min


def _data(readback: bool = True, **startup: Any) -> dict[str, Any]:
    data = yaml.safe_load(CFG.read_text())
    for name in ("u1", "u2"):
        data["tags"][name]["readback"] = readback
    if startup:
        for loop in data["loops"]:
            loop["startup"] = startup
    return dict(data)


class Hooks:
    """Observer: ``at[k](app)`` runs when sample k ends; every snapshot kept."""

    def __init__(self, at: dict[int, Any]) -> None:
        self.at, self.app, self.snaps = at, None, []  # type: ignore[var-annotated]

    def ready(self, app: ControlApp) -> None:
        self.app = app

    def on_snapshot(self, snap: Snapshot) -> None:
        self.snaps.append(snap)
        hook = self.at.get(snap.k)
        if hook is not None:
            hook(self.app)

    def close(self) -> None:
        pass


def test_simulator_with_readback_gives_the_same_result_as_before() -> None:
    """The plant starts at initial_output, the readback equals it: nothing changes (the
    ISE of the default scenario and the servo reference of the README)."""
    full = run_app(parse_config(_data(), source="test"))
    assert full.ise["y1"] == pytest.approx(22.575641199594763, abs=1e-9)
    assert full.ise["y2"] == pytest.approx(77.05691944925232, abs=1e-9)
    servo = run_app(parse_config(_data(), source="test"), scenario="servo", duration=200 * 60)
    assert servo.ise["y1"] == pytest.approx(4.47381242, abs=1e-6)
    assert servo.init_samples == {"top": 0, "bottom": 0}


def test_policy_initial_output_without_readback_starts_as_before() -> None:
    cfg = parse_config(_data(readback=False, without_readback="initial_output"), source="test")
    result = run_app(cfg, scenario="servo", duration=200 * 60)
    assert result.ise["y1"] == pytest.approx(4.47381242, abs=1e-6)


def test_without_readback_the_loops_hold_until_an_operator_releases_them(caplog: pytest.LogCaptureFixture) -> None:
    cfg = parse_config(_data(readback=False), source="test")
    outcomes: list[Any] = []

    def release(app: ControlApp) -> None:
        app.inbox.submit(Command(Kind.RELEASE, "top", None, "test", user="op"))
        app.inbox.submit(Command(Kind.RELEASE, "bottom", 9.0, "test", user="op"))  # outside the limits: refused

    def check(app: ControlApp) -> None:
        outcomes.extend(app.operator.history)
        app.inbox.submit(Command(Kind.RELEASE, "top", None, "test", user="op"))  # not waiting any more: refused

    metrics = Metrics()
    hooks = Hooks({4: release, 5: check})
    with caplog.at_level("INFO"):
        result = run_app(cfg, scenario="servo", duration=20 * 60, observers=[hooks, metrics], on_ready=hooks.ready)
    tr = result.trend
    states = tr["state_y1"]
    assert set(states[:5]) == {"INIT"} and set(states[5:]) == {"AUTO"}
    assert set(tr["state_y2"]) == {"INIT"}  # never released: nothing written all run, nor at the end
    assert np.all(np.isnan(tr["u1"][:5])) and np.all(np.isnan(tr["u2"]))
    assert tr["u1"][5] == pytest.approx(KI1 * 1.0)  # released from initial_output 0, bumplessly
    assert "no readback of u2" in tr["failsafe_y2"][0]
    assert result.init_samples == {"top": 5, "bottom": 20}
    assert not result.ise_coverage()["y2"]["complete"]
    plant = hooks.app.drivers["plant"].host  # type: ignore[attr-defined]
    assert plant.u[1] == 0.0  # u2 never written
    accepted = [(o.command.target, o.accepted, o.reason) for o in outcomes]
    assert accepted == [("top", True, ""), ("bottom", False, "outside the output limits [-1.7, 1.7]")]
    assert [o.accepted for o in hooks.app.operator.history][-1] is False  # the second release of top
    text = metrics.text()
    assert 'edge_loop_state{loop="bottom",state="INIT"} 1.0' in text
    assert "loop bottom: AUTO -> INIT (no readback of u2" in caplog.text
    assert "loop top: released by the operator (release)" in caplog.text
    assert "init.bottom" in {a.key for a in hooks.snaps[-1].health.alarms}
    assert "safe outputs written: u1=" in caplog.text and "u2=" not in caplog.text.split("safe outputs written")[-1]


def test_after_a_reconnect_the_loop_starts_from_what_the_device_holds(caplog: pytest.LogCaptureFixture) -> None:
    """The driver's connection count rises (a reconnect) while the device was moved to 0.7
    by another hand: the loop takes 0.7 and goes on from it bumplessly."""
    cfg = parse_config(_data(), source="test")

    def moved(app: ControlApp) -> None:
        driver = app.drivers["plant"]
        driver.host.set_input("u1", 0.7)  # type: ignore[attr-defined]
        driver._health.counters["connects"] = driver._health.counters.get("connects", 0) + 1

    hooks = Hooks({30: moved})
    with caplog.at_level("INFO"):
        result = run_app(cfg, scenario="servo", duration=40 * 60, observers=[hooks], on_ready=hooks.ready)
    tr = result.trend
    e = tr["r_y1"][31] - tr["y1"][31]
    assert abs(tr["u1"][31] - 0.7) <= abs(KI1 * e) + 1e-12  # one sample of integral action from 0.7
    assert abs(tr["u1"][30] - 0.7) > 0.1  # where the loop was before: a bump had it carried on
    assert "driver plant connected again" in caplog.text
    assert "output taken from the readback of u1 = 0.7" in caplog.text
    assert set(tr["state_y1"]) == {"AUTO"} and math.isfinite(tr["u1"][31])


def test_startup_policy_is_validated_with_its_key_and_line(tmp_path: Any) -> None:
    text = CFG.read_text().replace(
        "    failsafe: {action: hold}\n", "    failsafe: {action: hold}\n    startup: {without_readback: wait}\n", 1
    )
    path = tmp_path / "cfg.yaml"
    path.write_text(text)
    data, lines = load_yaml_with_lines(path)
    with pytest.raises(ConfigError) as err:
        parse_config(data, lines, str(path))
    line = text.splitlines().index("    startup: {without_readback: wait}") + 1
    assert f"{path}:{line}: loops[0].startup.without_readback:" in str(err.value), str(err.value)
    assert "'hold' or 'initial_output'" in str(err.value)


def test_edge_run_release_starts_a_loop_without_readback_from_its_initial_output(tmp_path: Any) -> None:
    import subprocess
    import sys

    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(_data(readback=False)))
    cmd = [sys.executable, "-m", "edge.cli", "--log-level", "INFO", "run", str(path), "--out", str(tmp_path / "out")]
    cmd += ["--scenario", "servo", "--duration", "5 min", "--no-progress", "--release", "top"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "source=command line user=- top release: INIT -> released accepted" in done.stderr, done.stderr
    assert "loop bottom: AUTO -> INIT (no readback of u2" in done.stderr
    summary = yaml.safe_load((tmp_path / "out" / "summary.json").read_text())
    assert summary["init_samples"] == {"top": 0, "bottom": 5}
    wrong = subprocess.run([*cmd[:-1], "nope"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert wrong.returncode == 2 and "--release nope: no such loop" in wrong.stderr, wrong.stderr


def test_with_the_network_on_the_total_output_starts_at_the_held_value() -> None:
    """initial_output 0.5 / -0.3 but the plant holds 0: the loops start from 0, and the
    network's share (LEARNING from fresh weights: Un != 0) does not add to the first write."""
    data = yaml.safe_load((ROOT / "config" / "woodberry-neural.yaml").read_text())
    data["neural"]["checkpoint"] = None
    for loop, start in zip(data["loops"], (0.5, -0.3)):
        loop["initial_output"] = start
    tr = run_app(parse_config(data, source="test"), scenario="servo", duration=3 * 60).trend
    assert tr["network"][0] == "LEARNING" and abs(tr["u1_n"][0]) > 1e-5 and abs(tr["u2_n"][0]) > 1e-5
    assert tr["u1"][0] == pytest.approx(0.0 + KI1 * (tr["r_y1"][0] - tr["y1"][0]), abs=1e-12)
    assert tr["u2"][0] == pytest.approx(0.0, abs=1e-12)  # e2 = 0: no integral step either
