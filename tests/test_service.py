"""``edge service unit`` (edge/service.py): the systemd unit of a configuration, checked
line by line and by systemd's own ``systemd-analyze verify``."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from edge.cli import main
from edge.service import edge_command, quote, spec_for

ROOT = Path(__file__).resolve().parents[1]
MODBUS = ROOT / "config" / "woodberry-modbus.yaml"
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
needs_systemd_analyze = pytest.mark.skipif(
    SYSTEMD_ANALYZE is None, reason="systemd-analyze is not installed (Debian: apt-get install systemd; .ci/run does)"
)


def _unit(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[str, str]:
    assert main(["service", "unit", *args]) == 0
    out = capsys.readouterr()
    return out.out, out.err


def _settings(text: str) -> dict[str, list[str]]:
    """KEY -> its values in order (a key may repeat), comments and sections left out."""
    found: dict[str, list[str]] = {}
    for line in text.splitlines():
        if line and not line.startswith(("#", "[")):
            key, _, value = line.partition("=")
            found.setdefault(key, []).append(value)
    return found


def _verify(path: Path) -> subprocess.CompletedProcess:  # type: ignore[type-arg]
    assert SYSTEMD_ANALYZE is not None
    return subprocess.run([SYSTEMD_ANALYZE, "verify", str(path)], capture_output=True, text=True, timeout=60)


def test_the_unit_of_a_shipped_config(capsys: pytest.CaptureFixture[str]) -> None:
    """The Modbus HIL config, run from the repository: the installed entry point and the
    config by absolute paths, INFO logs, restart on failure, SIGTERM for the safe outputs,
    the working directory the only place written, and the hardening."""
    text, err = _unit(capsys, str(MODBUS.relative_to(ROOT)), "--working-directory", str(ROOT))
    s = _settings(text)
    command = edge_command()
    assert Path(command[0]).is_absolute() and Path(command[0]).exists()
    assert s["ExecStart"] == [" ".join([*command, "--log-level", "INFO", "run", str(MODBUS)])]
    assert s["WorkingDirectory"] == [str(ROOT)] and s["ReadWritePaths"] == [str(ROOT)]
    assert s["User"] == ["edge"] and s["Type"] == ["exec"]
    assert s["Restart"] == ["on-failure"] and s["RestartSec"] == ["5s"] and s["RestartPreventExitStatus"] == ["2"]
    assert s["KillSignal"] == ["SIGTERM"] and s["TimeoutStopSec"] == ["30s"]
    assert s["RestrictAddressFamilies"] == ["AF_INET AF_INET6 AF_UNIX AF_CAN AF_NETLINK"]
    for key in ("NoNewPrivileges", "PrivateTmp", "PrivateDevices", "ProtectKernelTunables", "ProtectKernelModules",
                "ProtectKernelLogs", "ProtectControlGroups", "LockPersonality", "MemoryDenyWriteExecute",
                "RestrictSUIDSGID", "RestrictNamespaces"):  # fmt: skip
        assert s[key] == ["yes"], key
    assert s["ProtectSystem"] == ["strict"] and s["SystemCallArchitectures"] == ["native"]
    assert s["SystemCallFilter"] == ["@system-service", "~@privileged @resources"]
    assert s["SystemCallErrorNumber"] == ["EPERM"]
    assert s["CapabilityBoundingSet"] == [""] and s["WantedBy"] == ["multi-user.target"]
    assert "run.duration" in err  # the shipped HIL config ends by itself: said on stderr, not in the unit


@needs_systemd_analyze
def test_systemd_analyze_verify_passes_on_the_unit(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """systemd's own check: no error, and no warning either (verify prints a line and still
    exits 0 for a setting it ignores, e.g. an unknown signal name)."""
    text, _ = _unit(capsys, str(MODBUS), "--working-directory", str(ROOT))
    unit = tmp_path / "edge-controller.service"  # verify wants the name to end in .service
    unit.write_text(text, encoding="utf-8")
    proc = _verify(unit)
    assert proc.returncode == 0 and proc.stdout + proc.stderr == "", proc.stdout + proc.stderr
    # and it does catch a damaged one: the check is not vacuous
    unit.write_text(text.replace("KillSignal=SIGTERM", "KillSignal=SIGNOPE"), encoding="utf-8")
    assert "SIGNOPE" in _verify(unit).stderr


@needs_systemd_analyze
def test_awkward_paths_are_quoted_and_writes_outside_are_allowed(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """A working directory with a blank and a '%' (a specifier in unit files) and a trend
    folder outside it: quoted and escaped, listed in ReadWritePaths, said on stderr."""
    wd = tmp_path / "plant 50%"
    wd.mkdir()
    outside = tmp_path / "trends"
    config = (ROOT / "config" / "woodberry-sim.yaml").read_text(encoding="utf-8")
    cfg = wd / "site.yaml"
    cfg.write_text(config.replace("out_dir: runs/latest", f"out_dir: {outside}"), encoding="utf-8")
    text, err = _unit(capsys, str(cfg), "--working-directory", str(wd), "--user", "plant_a")
    s = _settings(text)
    assert s["WorkingDirectory"] == [str(wd).replace("%", "%%")]
    assert s["ReadWritePaths"] == [f'"{str(wd).replace("%", "%%")}" {outside}']
    assert s["ExecStart"][0].endswith(f'run "{str(cfg).replace("%", "%%")}"') and s["User"] == ["plant_a"]
    assert f"{outside} is written by the run and lies outside {wd}" in err
    assert "user 'plant_a' does not exist yet: sudo useradd --system" in err
    unit = tmp_path / "edge-controller.service"
    unit.write_text(text, encoding="utf-8")
    proc = _verify(unit)
    assert proc.returncode == 0 and proc.stdout + proc.stderr == "", proc.stdout + proc.stderr


def test_what_the_config_needs_decides_devices_ports_and_home(write_config, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A CAN adapter other than socketcan may need /dev: no PrivateDevices; a metrics port
    below 1024 gets CAP_NET_BIND_SERVICE; a venv or folder under /home: ProtectHome=read-only."""
    can = (ROOT / "config" / "woodberry-can.yaml").read_text(encoding="utf-8")
    database = ROOT / "config" / "woodberry.dbc"
    for interface, private in (("remote", True), ("socketcan", True), ("pcan", False)):
        path = write_config(can.replace("interface: remote", f"interface: {interface}"), f"can-{interface}.yaml")
        assert spec_for(path, working_directory=ROOT).private_devices is private, interface
    assert database.exists()
    sim = (ROOT / "config" / "woodberry-sim.yaml").read_text(encoding="utf-8")
    low = write_config(sim.replace("  out_dir: runs/latest", "  out_dir: runs/latest\n  metrics_port: 443"), "low.yaml")
    spec = spec_for(low, working_directory=tmp_path)
    assert spec.bind_low_port and spec.protect_home == "yes"
    assert quote("/a b/c%d$e") == '"/a b/c%%d$$e"' and quote("/plain") == "/plain"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["no/such.yaml"], "no such file"),
        ([str(MODBUS), "--working-directory", "/no/such/dir"], "--working-directory /no/such/dir: not a directory"),
        ([str(MODBUS), "--user", "Root Admin"], "--user 'Root Admin': not a valid system user name"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["service", "unit", *args]) == 2
    out = capsys.readouterr()
    assert message in out.err and "Traceback" not in out.err and out.out == "", out.err


def test_an_invalid_config_is_reported_as_validate_does(write_config, capsys: pytest.CaptureFixture[str]) -> None:  # type: ignore[no-untyped-def]
    bad = write_config(
        (ROOT / "config" / "woodberry-sim.yaml").read_text().replace("ti: 4.44 min", "ti: 4.44"), "bad.yaml"
    )
    assert main(["service", "unit", str(bad), "--working-directory", str(ROOT)]) == 2
    out = capsys.readouterr()
    assert "bad.yaml:" in out.err and "loops[0].ti" in out.err and "Traceback" not in out.err and out.out == ""
