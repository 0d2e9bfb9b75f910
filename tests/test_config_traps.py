"""Configuration traps found while deploying (issue 21, item 4): the simulated clock against a
device, a ``--speed`` that cannot apply, and a default readback tolerance below what an
integer register can hold. Each is refused with its key and line, or, for the tolerance,
derived from the device's resolution, checked against a real Modbus register bank."""

from __future__ import annotations

import re
import socket
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import ROOT

from drivers.base import Resolution, TagBinding
from drivers.modbus import ModbusDriver, ModbusOptions
from drivers.modbus_map import ModbusAddress
from edge.cli import main
from edge.clock import SimClock, WallClock
from edge.config import clock_mode, driver_options, load_config, parse_config, tag_bindings
from edge.errors import ConfigError
from edge.runtime import choose_clock, run_async
from edge.snapshot import Snapshot
from sim.modbus_server import RegisterBank

LOCKSTEP = ["woodberry-modbus.yaml", "woodberry-opcua.yaml", "woodberry-can.yaml"]


def _line_of(text: str, pattern: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if re.match(pattern, line))


def _copy_config(tmp_path: Path, name: str, edit: Any) -> Path:
    """A shipped configuration with ``edit(text) -> text`` applied, in tmp_path (the CAN
    config's database beside it)."""
    (tmp_path / "config").mkdir(exist_ok=True)
    (tmp_path / "config" / "woodberry.dbc").write_bytes((ROOT / "config" / "woodberry.dbc").read_bytes())
    path = tmp_path / name
    path.write_text(edit((ROOT / "config" / name).read_text(encoding="utf-8")), encoding="utf-8")
    return path


def _without_peer(text: str) -> str:
    return "\n".join(line for line in text.splitlines() if not line.startswith("    peer: ")) + "\n"


# ---------------------------------------------------------------- 1. the simulated clock against a device


@pytest.mark.parametrize("name", LOCKSTEP)
def test_shipped_lockstep_configs_declare_their_peer_and_run_simulated(name: str) -> None:
    cfg = load_config(ROOT / "config" / name)
    assert cfg.drivers["plant"].peer == "lockstep-simulator"
    assert clock_mode(cfg)[0] == "simulated"
    assert isinstance(choose_clock(cfg, None), SimClock)


@pytest.mark.parametrize("name", LOCKSTEP)
def test_simulated_clock_with_a_device_is_refused_with_its_line(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    path = _copy_config(tmp_path, name, _without_peer)
    line = _line_of(path.read_text(), r"^  clock: simulated")
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}:{line}: run.clock: the simulated clock runs samples back to back" in err
    assert "talks to a device" in err and "'drivers.plant.peer: lockstep-simulator'" in err
    assert "Traceback" not in err
    # edge run refuses the same, before any I/O
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert "run.clock" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_an_in_process_driver_has_no_peer_to_declare() -> None:
    data = yaml.safe_load((ROOT / "config" / "woodberry-sim.yaml").read_text())
    data["drivers"]["plant"]["peer"] = "lockstep-simulator"
    with pytest.raises(ConfigError, match=r"drivers\.plant\.peer: driver 'plant' \(simulator\) is in-process"):
        parse_config(data, source="test")
    data["drivers"]["plant"]["peer"] = "plc"
    with pytest.raises(ConfigError, match=r"drivers\.plant\.peer: Input should be 'device' or 'lockstep-simulator'"):
        parse_config(data, source="test")


def test_auto_clock_is_wall_with_a_device_even_beside_a_simulator() -> None:
    data = yaml.safe_load((ROOT / "config" / "woodberry-sim.yaml").read_text())
    data["drivers"]["dcs"] = {"type": "modbus", "options": {"host": "127.0.0.1", "port": 1502}}
    data["tags"]["mode"] = {"driver": "dcs", "address": {"table": "holding", "address": 0, "type": "uint16"}}
    cfg = parse_config(data, source="test")
    mode, why = clock_mode(cfg)
    assert mode == "wall" and "driver 'dcs' (modbus) talks to a device" in why
    assert isinstance(choose_clock(cfg, None), WallClock)
    data["run"]["clock"] = "simulated"  # explicitly: refused, the device is not declared a lockstep simulator
    with pytest.raises(ConfigError, match=r"test:?\d*: run\.clock: .*driver 'dcs' \(modbus\) talks to a device"):
        parse_config(data, source="test")


# ---------------------------------------------------------------- 2. a speed on the wall clock


def _wall_modbus(text: str) -> str:
    text = re.sub(r"(?m)^  clock: simulated .*\n(^ {20,}#.*\n)?", "  clock: wall\n", text)
    return re.sub(r"(?m)^  speed: 0 .*\n(^ {20,}#.*\n)?", "", text)


def test_speed_argument_on_a_wall_clock_run_is_refused_before_any_io(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--speed 60` against a device: exit 2 with one line, before a connection or an output
    folder; the device (a listening socket here) never sees a connection attempt."""
    monkeypatch.chdir(tmp_path)
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        listener.setblocking(False)
        port = listener.getsockname()[1]
        path = _copy_config(tmp_path, "woodberry-modbus.yaml", lambda t: _wall_modbus(t).replace("5020", str(port)))
        assert main(["validate", str(path)]) == 0
        capsys.readouterr()
        assert main(["run", str(path), "--speed", "60", "--out", str(tmp_path / "out"), "--no-progress"]) == 2
        err = capsys.readouterr().err
        with pytest.raises(BlockingIOError):
            listener.accept()  # nobody connected
    assert err.count("\n") == 1, err
    assert err.startswith(f"edge: {path}: --speed 60 applies to the simulated clock only")
    assert "run.clock: wall" in err and "drop --speed" in err
    assert not (tmp_path / "out").exists()


def test_speed_key_on_the_wall_clock_is_refused_with_its_line(tmp_path: Path) -> None:
    path = _copy_config(tmp_path, "woodberry-modbus.yaml", _wall_modbus)
    text = path.read_text().replace("  clock: wall\n", "  clock: wall\n  speed: 60\n")
    path.write_text(text)
    line = _line_of(text, r"^  speed: 60")
    with pytest.raises(
        ConfigError, match=rf"{re.escape(str(path))}:{line}: run\.speed: speed applies to the simulated"
    ):
        load_config(path)


def test_speed_argument_on_the_simulated_clock_still_applies() -> None:
    cfg = load_config(ROOT / "config" / "woodberry-modbus.yaml")
    clock = choose_clock(cfg, 60.0)
    assert isinstance(clock, SimClock) and clock.speed == 60.0


# ---------------------------------------------------------------- 3. readback tolerance from the device's resolution


def test_modbus_reports_each_data_types_resolution() -> None:
    types = ["int16", "uint16", "int32", "uint32", "float32", "float64"]
    tags = [TagBinding(t, ModbusAddress(table="holding", address=4 * i, type=t), True) for i, t in enumerate(types)]
    tags.append(TagBinding("run", ModbusAddress(table="coil", address=0), True))
    res = ModbusDriver.resolution(ModbusOptions(host="127.0.0.1"), tags)
    assert res == {
        **{t: Resolution(step=1.0) for t in ("int16", "uint16", "int32", "uint32", "run")},
        "float32": Resolution(relative=2.0**-24),
        "float64": Resolution(relative=2.0**-53),
    }


def test_can_reports_each_signals_resolution(monkeypatch: pytest.MonkeyPatch) -> None:
    from drivers.can import CanDriver

    monkeypatch.chdir(ROOT)  # the config names its database relative to the repository root
    cfg = load_config(ROOT / "config" / "woodberry-can.yaml")
    tags = [t for t in tag_bindings(cfg, "plant") if t.name in ("u1", "k")]
    res = CanDriver.resolution(driver_options(cfg)["plant"], tags)
    assert res["u1"] == Resolution(step=1e-5)  # SG_ U1 : 0|24@1- (1E-005,0)
    assert res["k"].step == 1.0 and res["k"].relative == 0.0


SCALE = {"raw": [0, 4095], "eu": [0, 100]}  # a 12-bit transmitter range in an int16 register
COUNT = 100 / 4095  # EU per count: 0.0244, above the old default 1e-4 x 100 = 0.01


def _bank_config(port: int, **out: Any) -> dict[str, Any]:
    return {
        "sample_period": "1 s",
        "drivers": {"dev": {"type": "modbus", "options": {"host": "127.0.0.1", "port": port, "timeout": "0.3 s"}}},
        "tags": {
            "pv": {"driver": "dev", "address": {"table": "input", "address": 0, "type": "int16"}, "scale": SCALE},
            "out": {
                "driver": "dev",
                "address": {"table": "holding", "address": 0, "type": "int16"},
                "scale": SCALE,
                "writable": True,
                "readback": True,
                "limits": [0, 100],
                **out,
            },
        },
        # PV held at 40 EU by the bank, SP 60: the PI ramps its output by about 0.7 counts a
        # sample, so nearly every write is rounded to a whole count by the register
        "loops": [
            {"name": "lvl", "pv": "pv", "sp": 60.0, "out": "out", "kc": 0.05, "ti": "60 s", "initial_output": 10}
        ],
    }


def test_default_tolerance_covers_half_a_count_through_the_scale() -> None:
    cfg = parse_config(_bank_config(502), source="test")
    tag = cfg.tags["out"]
    assert tag.tolerance(37.3) == pytest.approx(COUNT / 2, rel=1e-6)
    assert tag.tolerance(37.3) > COUNT / 2  # plus the scaling's float arithmetic
    assert tag.tolerance(37.3) < COUNT * 0.51  # a count off is still a mismatch
    float_cfg = load_config(ROOT / "config" / "woodberry-modbus.yaml")
    assert float_cfg.tags["u1"].tolerance(1.0) == pytest.approx(1e-4 * 3.8)  # float32: the span's 1e-4 stays


def test_float32_tolerance_follows_the_written_value() -> None:
    """A float32 register holds 24 bits: at 1e6 that is 0.06, far above the 1e-6 a tag
    without limits had."""
    data = _bank_config(502)
    out = data["tags"]["out"]
    out["address"]["type"] = "float32"
    del out["scale"], out["limits"]
    data["loops"][0]["out_limits"] = [0, 2e6]
    tag = parse_config(data, source="test").tags["out"]
    assert tag.tolerance(1e6) == pytest.approx(1e6 * 2.0**-24, rel=1e-6)
    assert tag.tolerance(1.0) == 1e-6  # the floor where the rounding is smaller


def test_a_readback_tolerance_below_half_a_count_is_refused_with_its_line() -> None:
    with pytest.raises(ConfigError, match=r"tags\.out\.readback_tolerance: 0\.01 is below half a step") as err:
        parse_config(_bank_config(502, readback_tolerance=0.01), source="test")
    assert "0.0122" in str(err.value)
    assert parse_config(_bank_config(502, readback_tolerance=0.05), source="test").tags["out"].tolerance(1.0) == 0.05


class _Injector:
    """An observer that, after the outputs of sample ``at`` are written, sets the holding
    register one count (then, at ``at2``, 400 counts) above what the controller wrote: a
    second writer on the device (above: the loop starts from the device's 0, so below would
    leave the tag's limits, a BAD readback rather than a mismatch). Keeps every snapshot."""

    def __init__(self, bank: RegisterBank, at: int, at2: int) -> None:
        self.bank, self.at, self.at2 = bank, at, at2
        self.snaps: list[Snapshot] = []
        self.written: dict[int, int] = {}

    def on_snapshot(self, snap: Snapshot) -> None:
        self.snaps.append(snap)
        held = self.bank.registers("holding", 0, 1)[0]
        self.written[snap.k] = held
        if snap.k == self.at:
            self.bank.set_registers("holding", 0, [held + 1])
        if snap.k == self.at2:
            self.bank.set_registers("holding", 0, [held + 400])

    def close(self) -> None:
        pass


async def test_int16_scaled_output_raises_no_nuisance_readback_alarm_but_a_count_off_does() -> None:
    bank = RegisterBank(16)
    port = await bank.start()
    try:
        bank.set_registers("input", 0, [round(40 / COUNT)])
        cfg = parse_config(_bank_config(port), source="test")
        rec = _Injector(bank, at=30, at2=45)
        result = await run_async(cfg, clock=SimClock(), duration=60.0, observers=[rec])
    finally:
        await bank.stop()
    assert result.samples == 60 and result.never_connected == []
    assert len(set(rec.written.values())) > 30  # the output moved through many counts
    outs = [s.loops[0].out for s in rec.snaps]
    rounded_by = [abs(round(o / COUNT) - o / COUNT) * COUNT for o in outs]
    assert sum(r > 0.01 for r in rounded_by) >= 5  # the old default (0.01) called these mismatches
    alarmed = [s.k for s in rec.snaps if any(a.key == "readback.out" for a in s.health.alarms)]
    assert alarmed == [31, 46]  # the sample after each foreign write, and no other
    text = next(a.text for a in rec.snaps[31].health.alarms if a.key == "readback.out")
    assert text.startswith("readback of out: device holds")
