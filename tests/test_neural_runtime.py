"""The neural controller inside the runtime: edge train -> checkpoint -> edge run, the
DCS operator tags (through a real pymodbus server on 127.0.0.1), and bad checkpoints."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import ROOT

from edge.build import build_drivers
from edge.clock import SimClock
from edge.config import parse_config
from edge.errors import ConfigError
from edge.recommission import Recommissioner
from edge.runtime import ControlApp, _network_summary, run_async
from edge.training import adapt_responses, wood_berry_loops
from sim.modbus_server import RegisterBank
from sim.plant_config import PlantOptions

NEURAL_CFG = ROOT / "config" / "woodberry-neural.yaml"

# its edge train / edge run subprocesses are bounded at 300 s each; those bounds report first
pytestmark = pytest.mark.timeout(900)


def _cfg_data(checkpoint: Path) -> dict:
    data = yaml.safe_load(NEURAL_CFG.read_text())
    data["neural"]["checkpoint"] = str(checkpoint)
    return data


def _edge(*args: str) -> subprocess.CompletedProcess[str]:
    """`edge ARGS...` as a user runs it (a subprocess from the repository root), checked."""
    proc = subprocess.run(
        [sys.executable, "-m", "edge.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    return proc


def _train(tmp_path: Path, cycles: int = 3) -> tuple[Path, Path]:
    ckpt = tmp_path / "w.npz"
    cfg_path = tmp_path / "neural.yaml"
    cfg_path.write_text(yaml.safe_dump(_cfg_data(ckpt)))
    proc = _edge("train", str(cfg_path), "--cycles", str(cycles), "--out", str(tmp_path / "train"))
    assert f"{cycles} cycles in" in proc.stdout and "weights saved" in proc.stdout
    return ckpt, cfg_path


def test_train_then_run_loads_the_weights(tmp_path: Path) -> None:
    ckpt, cfg_path = _train(tmp_path)
    curve = (tmp_path / "train" / "learning_curve.csv").read_text().splitlines()
    assert curve[0].startswith("cycle,ise_y1,ise_y2,ise_pi_y1,ise_pi_y2") and len(curve) == 4
    assert ckpt.stat().st_size > 1000
    out = tmp_path / "run"
    proc = _edge("run", str(cfg_path), "--scenario", "servo-test:1", "--out", str(out))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["network"]["loaded_checkpoint"] is True
    # the checkpoint carried the plant-change detector's responses; the plant has not changed
    assert summary["network"]["adapt"] == "no change detected" and summary["network"]["learning_rate_factor"] == 1.0
    assert summary["network"]["adapter_updates"] == 0
    # the guard judged the run (responses from the checkpoint) and left the network on
    guard = summary["network"]["guard"]
    assert guard["active"] is True and guard["trips"] == 0 and len(guard["ratio"]) == 2
    assert all(v is None or v <= 1.0 for v in guard["level"])
    assert summary["samples"] == 600  # the scenario's length, chosen on the command line
    assert "network: LEARNING" in proc.stdout


def test_corrupt_checkpoint_is_kept_aside_and_run_starts_fresh(tmp_path: Path) -> None:
    ckpt = tmp_path / "w.npz"
    ckpt.write_bytes(b"PK\x03\x04 this is not a checkpoint")
    cfg = parse_config(_cfg_data(ckpt), source="test")
    result = asyncio.run(run_async(cfg, scenario="servo", duration=30 * 60))
    assert result.network is not None and result.network["loaded_checkpoint"] is False
    assert (tmp_path / "w.npz.rejected").read_bytes().startswith(b"PK\x03\x04 this is not")
    assert ckpt.exists()  # the fresh weights were saved at shutdown
    assert np.all(np.isfinite(result.trend["u1"]))


def test_operator_tags_switch_network_bumplessly(tmp_path: Path) -> None:
    ckpt, _ = _train(tmp_path, cycles=5)
    data = _cfg_data(ckpt)
    # the DCS is a register bank (a device to the runtime: no simulated clock in the YAML; the
    # test hands run_async its SimClock)
    data["drivers"]["dcs"] = {"type": "modbus", "options": {"host": "127.0.0.1", "port": 1, "timeout": "1 s"}}
    data["tags"]["net_on"] = {"driver": "dcs", "address": {"table": "holding", "address": 0, "type": "uint16"}}
    data["tags"]["learn"] = {"driver": "dcs", "address": {"table": "holding", "address": 1, "type": "uint16"}}
    data["neural"]["enable_tag"] = "net_on"
    data["neural"]["learn_tag"] = "learn"

    async def go():  # type: ignore[no-untyped-def]
        bank = RegisterBank(16)
        port = await bank.start()
        data["drivers"]["dcs"]["options"]["port"] = port
        bank.set_registers("holding", 0, [1, 1])
        cfg = parse_config(data, source="test")
        run = asyncio.create_task(run_async(cfg, scenario="training:7", duration=400 * 60, clock=SimClock()))
        plan = [(100, 0, 0), (200, 0, 1), (300, 1, 0)]  # (after n requests, register, value)
        try:
            for _ in range(200_000):  # bounded polling; each pass yields to the run
                if not plan or run.done():
                    break
                if bank.requests >= plan[0][0]:
                    _, reg, value = plan.pop(0)
                    bank.set_registers("holding", reg, [value])
                await asyncio.sleep(0.001)
            return await asyncio.wait_for(run, timeout=120)
        finally:
            await bank.stop()

    result = asyncio.run(go())
    tr = result.trend
    states = list(tr["network"])
    # the operator's changes, in order: on(learning) -> off -> on(learning) -> frozen
    changes = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
    assert changes == ["LEARNING", "OFF", "LEARNING", "FROZEN"], changes
    e1 = tr["r_y1"] - tr["y1"]
    e2 = tr["r_y2"] - tr["y2"]
    # off and on again are hand-overs: only one sample of PI action may show at the switch
    # (freezing changes nothing in the output path, so it has no such bound)
    switches = [i for i in range(1, len(states)) if states[i] != states[i - 1] and "OFF" in (states[i], states[i - 1])]
    assert len(switches) == 2
    for k in switches:
        for e, u, kc, ti in ((e1, tr["u1"], 0.2, 4.44), (e2, tr["u2"], -0.04, 2.67)):
            normal = abs(kc * (e[k] - e[k - 1])) + abs(kc / ti * e[k])  # one sample of PI action
            assert abs(u[k] - u[k - 1]) <= normal + 1e-9, (k, states[k])
        # a real share was handed over (measured ~0.009 after 5 training cycles)
        share = abs(tr["u1_n"][k - 1]) + abs(tr["u1_n"][k]) + abs(tr["u2_n"][k - 1]) + abs(tr["u2_n"][k])
        assert share > 2e-3
    off = np.array(states) == "OFF"
    assert np.all(tr["u1_n"][off] == 0.0) and np.abs(tr["u1_n"][~off]).max() > 1e-3


def test_run_time_learning_rate_scale(tmp_path: Path) -> None:
    from edge.runtime import NeuralWiring

    data = _cfg_data(tmp_path / "none.npz")
    data["neural"]["learning_rate_scale"] = 1.0
    full = NeuralWiring(parse_config(data, source="test")).controller.eta_sample
    data["neural"]["learning_rate_scale"] = 0.3
    slow = NeuralWiring(parse_config(data, source="test")).controller.eta_sample
    assert full > 0 and slow == full * 0.3
    data["neural"]["learning_rate_scale"] = 0
    with pytest.raises(ConfigError, match=r"neural\.learning_rate_scale"):
        parse_config(data, source="test")


def test_edge_train_learns_when_the_yaml_starts_edge_run_frozen(tmp_path: Path) -> None:
    """`neural.initial_state: frozen` starts `edge run` frozen; `edge train` on the same YAML still
    trains (it said "3 cycles" and saved before, but learned nothing), and `edge run` starts FROZEN."""
    data = _cfg_data(tmp_path / "w.npz")
    data["neural"]["initial_state"] = "frozen"
    cfg_path = tmp_path / "neural.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    _edge("train", str(cfg_path), "--cycles", "2", "--out", str(tmp_path / "t"))
    last = (tmp_path / "t" / "learning_curve.csv").read_text().splitlines()[-1].split(",")
    # cycle 2 of a learning network is already below PI alone (a frozen untrained one is 1.005 x PI)
    assert last[0] == "2" and float(last[1]) < 0.95 * float(last[3]) and last[5] == "LEARNING"
    out = tmp_path / "run"
    proc = _edge("run", str(cfg_path), "--scenario", "servo-test:1", "--out", str(out))
    assert "network: FROZEN" in proc.stdout


def test_edge_run_re_commissions_after_a_plant_change_and_says_so(tmp_path: Path) -> None:
    """The YAML's plant changes mid-run (gains x1.3, delays x0.7): the detector fires, the
    runtime's re-commissioning (attached from the simulator's model) fits the change, trains a
    copy in the background of the samples and adopts it; summary.json and the log say so."""
    _, cfg_path = _train(tmp_path, cycles=8)
    data = yaml.safe_load(cfg_path.read_text())
    data["drivers"]["plant"]["options"]["plant"]["changes"] = [{"at": "300 min", "gain": 1.3, "delay": 0.7}]
    data["neural"]["adapt"]["recommission"] = {
        "enabled": True,
        "record": "120 min",
        "cycles": 3,
        "steps_per_sample": 500,
    }
    changed = tmp_path / "changed.yaml"
    changed.write_text(yaml.safe_dump(data))
    out = tmp_path / "run"
    proc = _edge("run", str(changed), "--duration", "1500 min", "--out", str(out), "--no-progress")
    summary = json.loads((out / "summary.json").read_text())
    rc = summary["network"]["recommission"]
    assert rc["phase"] == "idle" and rc["adoptions"] == 1, rc
    assert rc["last"].startswith("copy adopted") and "delays x 0.7" in rc["last"], rc["last"]
    assert "WARNING edge.neural.recommission: recommission: copy adopted" in proc.stderr
    assert summary["samples"] == 1500


async def test_the_snapshot_and_summary_show_the_re_commissioning_and_nothing_without_one(tmp_path: Path) -> None:
    """The runtime's Snapshot carries the re-commissioning's phase, adoptions and last result
    from the controller's status each sample (what the metrics and the face publish), and the
    summary the same; without one attached: "" / 0 in the Snapshot, null in the summary."""

    def app_for(data: dict) -> tuple[ControlApp, SimClock]:
        clock = SimClock()
        cfg = parse_config(data, source="test")
        return ControlApp(cfg, clock, build_drivers(cfg, clock)), clock

    def summary_of(app: ControlApp) -> object:
        summary = _network_summary(app)  # summary.json's "network"
        assert summary is not None
        return summary["recommission"]

    async def step(app: ControlApp, clock: SimClock, ks: range) -> tuple[str, int, str]:
        for k in ks:
            await clock.sleep_until(k * 60.0)
            await app.sample(k, k * 60.0)
        assert app.last_snapshot is not None and app.last_snapshot.k == ks[-1]
        net = app.last_snapshot.network
        return net.recommission_phase, net.recommission_adoptions, net.recommission_last

    app, clock = app_for(_cfg_data(tmp_path / "none.npz"))  # no checkpoint there: fresh weights, LEARNING
    assert app.wiring is not None
    ctl = app.wiring.controller
    rc = ctl.recommission
    assert isinstance(rc, Recommissioner)  # from the YAML (enabled, the simulator's model)
    assert ctl.adapt is not None
    # the detector's responses, as `edge train` records them (the re-commissioning watches only then)
    ctl.set_adapt_responses(
        adapt_responses(PlantOptions(), wood_berry_loops(60.0), dt=60.0, duration=ctl.adapt.cfg.response_time), "test"
    )
    await app.io.activate()
    try:
        assert await step(app, clock, range(1, 4)) == ("idle", 0, "")
        assert summary_of(app) == {"phase": "idle", "adoptions": 0, "last": ""}
        ctl.adapt.detections += 1  # as the detector does when it fires
        assert await step(app, clock, range(4, 8)) == ("recording", 0, "")
        ctl.freeze("operator")  # a record must be one unbroken stretch of learning: dropped
        phase, adoptions, last = await step(app, clock, range(8, 9))
        assert (phase, adoptions) == ("idle", 0) and last.startswith("record dropped: the network is FROZEN"), last
        rc.adoptions += 1  # as the job does when it adopts a copy (the full job: tests/test_recommission.py)
        assert await step(app, clock, range(9, 10)) == ("idle", 1, last)
        assert summary_of(app) == {"phase": "idle", "adoptions": 1, "last": last}
    finally:
        await app.shutdown()
        app.observers.close()

    data = _cfg_data(tmp_path / "none.npz")
    data["neural"]["adapt"]["recommission"]["enabled"] = False
    app, clock = app_for(data)
    assert app.wiring is not None and app.wiring.controller.recommission is None
    await app.io.activate()
    try:
        assert await step(app, clock, range(1, 3)) == ("", 0, "")
        assert summary_of(app) is None
    finally:
        await app.shutdown()
        app.observers.close()
