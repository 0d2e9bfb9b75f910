"""Configuration validation: every error names the key path and the line; exit code 2."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest
from conftest import ROOT

from edge.cli import main
from edge.config import load_config
from edge.errors import ConfigError

GOOD = """
sample_period: 1 min
drivers:
  plant:
    type: simulator
    options: {scenario: "servo"}
tags:
  y1: {driver: plant, address: y1, limits: [-20, 20]}
  y2: {driver: plant, address: y2}
  r1: {driver: plant, address: r1}
  u1: {driver: plant, address: u1, writable: true, limits: [-1.9, 1.9]}
  u2: {driver: plant, address: u2, writable: true, limits: [-1.7, 1.7]}
loops:
  - name: top
    pv: y1
    sp: r1
    out: u1
    kc: 0.2
    ti: 4.44 min
  - name: bottom
    pv: y2
    sp: 0.0
    out: u2
    kc: -0.04
    ti: 2.67 min
"""


def test_shipped_configs_are_valid() -> None:
    cfg = load_config(ROOT / "config" / "woodberry-sim.yaml")
    assert cfg.sample_period == 60.0
    assert [lp.kc for lp in cfg.loops] == [0.2, -0.04]
    assert [lp.ti for lp in cfg.loops] == pytest.approx([4.44 * 60, 2.67 * 60])


def test_good_config_and_units(write_config) -> None:  # type: ignore[no-untyped-def]
    cfg = load_config(write_config(GOOD.replace("sample_period: 1 min", "sample_period: 180 s")))
    assert cfg.sample_period == 180.0
    assert cfg.loop_out_limits(cfg.loops[0]) == (-1.9, 1.9)


def _error(write_config, text: str) -> str:  # type: ignore[no-untyped-def]
    with pytest.raises(ConfigError) as info:
        load_config(write_config(text))
    return str(info.value)


def _line_of(text: str, needle: str) -> int:
    for number, line in enumerate(text.lstrip("\n").splitlines(), start=1):
        if needle in line:
            return number
    raise AssertionError(needle)


@pytest.mark.parametrize(
    "case, edit, key, needle",
    [
        ("missing key", ("    kc: 0.2\n", ""), "loops[0].kc", "  - name: top"),
        ("wrong unit", ("ti: 4.44 min", "ti: 4.44 fortnights"), "loops[0].ti", "ti: 4.44 fortnights"),
        ("bare number time", ("ti: 2.67 min", "ti: 2.67"), "loops[1].ti", "ti: 2.67"),
        ("unknown driver", ("type: simulator", "type: profibus"), "drivers.plant.type", "type: profibus"),
        ("undefined tag", ("sp: r1", "sp: r1_missing"), "loops[0].sp", "sp: r1_missing"),
        ("limits lo >= hi", ("limits: [-1.9, 1.9]", "limits: [1.9, -1.9]"), "tags.u1.limits", "limits: [1.9, -1.9]"),
        ("unknown key", ("    kc: 0.2\n", "    kc: 0.2\n    kp: 1\n"), "loops[0].kp", "kp: 1"),
        ("output not writable", ("writable: true, limits: [-1.9", "limits: [-1.9"), "loops[0].out", "out: u1"),
        ("bad address", ("address: y2}", "address: y9}"), "drivers.plant", "plant:"),
        (
            "amplitudes per setpoint",
            ('options: {scenario: "servo"}', 'options: {scenario: "servo", amplitudes: {setpoints: [0.1, 0.2, 0.3]}}'),
            "drivers.plant.options",
            "amplitudes:",
        ),
        (
            "negative amplitude",
            ('options: {scenario: "servo"}', 'options: {scenario: "servo", amplitudes: {disturbances: -1}}'),
            "drivers.plant.options.amplitudes.disturbances",
            "amplitudes:",
        ),
    ],
)
def test_bad_config_names_key_and_line(write_config, case, edit, key, needle) -> None:  # type: ignore[no-untyped-def]
    text = GOOD.replace(*edit)
    assert text != GOOD, case
    message = _error(write_config, text)
    line = _line_of(text, needle)
    assert re.search(rf"cfg\.yaml:{line}: {re.escape(key)}:", message), message


def test_duplicate_key_is_an_error(write_config) -> None:  # type: ignore[no-untyped-def]
    text = GOOD.replace("    kc: 0.2\n", "    kc: 0.2\n    kc: 0.3\n")
    assert "duplicate key" in _error(write_config, text)


def test_yaml_syntax_error_has_line(write_config) -> None:  # type: ignore[no-untyped-def]
    message = _error(write_config, GOOD.replace("kc: 0.2", "kc: [0.2"))
    assert "YAML syntax error" in message and re.search(r"cfg\.yaml:\d+:", message)


def test_several_errors_reported_together(write_config) -> None:  # type: ignore[no-untyped-def]
    text = GOOD.replace("sp: r1", "sp: nope").replace("limits: [-1.7, 1.7]", "limits: [2, 1]")
    message = _error(write_config, text)
    assert "2 configuration error(s)" in message or "tags.u2.limits" in message


def test_failsafe_value_outside_limits(write_config) -> None:  # type: ignore[no-untyped-def]
    text = GOOD.replace("    ti: 4.44 min\n", "    ti: 4.44 min\n    failsafe: {action: value, value: 5}\n")
    assert "loops[0].failsafe.value" in _error(write_config, text)


def test_cli_validate_exit_codes(write_config, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["validate", str(write_config(GOOD))]) == 0
    assert "OK" in capsys.readouterr().out
    bad = write_config(GOOD.replace("ti: 4.44 min", "ti: 4.44 lightyears"), "bad.yaml")
    assert main(["validate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml:" in err and "loops[0].ti" in err and "Traceback" not in err


def test_cli_as_a_process_no_traceback(write_config) -> None:  # type: ignore[no-untyped-def]
    bad = write_config(GOOD.replace("type: simulator", "type: nope"))
    proc = subprocess.run(
        [sys.executable, "-m", "edge.cli", "run", str(bad)], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert proc.returncode == 2
    assert "drivers.plant.type" in proc.stderr and "Traceback" not in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "edge.cli", "run", str(bad), "--duration", "5"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert proc.returncode == 2 and "needs a unit" in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "edge.cli", "validate", "/nonexistent.yaml"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert proc.returncode == 2 and "no such file" in proc.stderr
