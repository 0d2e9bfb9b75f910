"""Configuration traps found while deploying (issue 21, item 4): the simulated clock against a
device and a ``--speed`` that cannot apply, each refused with its key and line."""

from __future__ import annotations

import re
import socket
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import ROOT

from edge.cli import main
from edge.clock import SimClock, WallClock
from edge.config import clock_mode, load_config, parse_config
from edge.errors import ConfigError
from edge.runtime import choose_clock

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
