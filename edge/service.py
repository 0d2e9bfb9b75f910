"""A systemd service unit for one configuration (``edge service unit CONFIG``).

A site runs the controller as a service that comes back after a reboot or a crash. The
unit is made from the configuration, not copied from a template, because what the
sandbox must allow depends on it: the folders the run writes (``run.out_dir``, the
checkpoint, audit files, trust lists, CAN recordings), whether a listening port needs
CAP_NET_BIND_SERVICE, whether a CAN adapter needs its device node.

What the unit promises (docs/SERVICE.md):

* ``Restart=on-failure`` every 5 s without a start limit (a controller is wanted back),
  but not after exit 2: a bad configuration does not get better by retrying.
* ``KillSignal=SIGTERM``: ``edge run`` stops at the next sample boundary and writes every
  loop's safe output through its driver before it exits 0; ``TimeoutStopSec`` bounds it.
* the working directory (where relative paths of the configuration resolve: runs/,
  checkpoints, pki) is the only place written, with ``ProtectSystem=strict``.
* hardening that the drivers survive: sockets limited to IP, UNIX, CAN and netlink
  (socketcan needs both), no new privileges, no capabilities, no W+X memory (numpy,
  asyncua's cryptography and ctypes callbacks run under the kernel's PR_SET_MDWE, the
  same rule, docs/SERVICE.md), system calls limited to systemd's ``@system-service`` set less
  ``@privileged`` and ``@resources`` (the drivers' closed-loop tests pass under that seccomp filter), kernel and control
  groups read-only. Not set: ``PrivateDevices`` when a CAN adapter may need /dev (pcan,
  kvaser, slcan, ...).
"""

from __future__ import annotations

import contextlib
import os.path
import pwd
import re
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from edge import __version__
from edge.config import AppConfig
from edge.errors import ConfigError

UNIT_NAME = "edge-controller"
RESTART_SEC = "5s"
TIMEOUT_STOP_SEC = "30s"  # the safe outputs go out through each driver's own write timeout, well inside this
ADDRESS_FAMILIES = "AF_INET AF_INET6 AF_UNIX AF_CAN AF_NETLINK"  # socketcan: AF_CAN, and netlink for the link
#: CAN interfaces that reach no device node: the kernel's socketcan, python-can's in-process and remote buses
_NO_DEVICE_CAN = {"socketcan", "virtual", "remote", "udp_multicast"}
_KNOWN_DRIVERS = {"simulator", "modbus", "opcua", "can"}
_USER = re.compile(r"^[a-z_][a-z0-9_-]{0,30}\$?$")  # useradd's portable names
_PROTECTED_HOMES = (Path("/home"), Path("/root"), Path("/run/user"))


@dataclass(frozen=True)
class UnitSpec:
    """Everything the unit says, decided from the configuration (``spec_for``)."""

    config: Path
    user: str
    working_directory: Path
    exec_start: tuple[str, ...]
    write_paths: tuple[Path, ...]
    protect_home: str = "yes"
    private_devices: bool = True
    bind_low_port: bool = False
    notes: list[str] = field(default_factory=list)  # for stderr: what the installer must do or know


def edge_command() -> list[str]:
    """The absolute command of the installed entry point: ``bin/edge`` beside this
    interpreter (its venv's), else this interpreter with ``-m edge.cli`` (a source tree)."""
    exe = Path(sys.executable).absolute()  # not resolved: a venv's python is a symlink out of it
    script = exe.parent / "edge"
    if script.is_file():
        return [str(script)]
    return [str(exe), "-m", "edge.cli"]


def _under(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def written_paths(cfg: AppConfig, working_directory: Path) -> list[Path]:
    """Where a run of ``cfg`` writes, absolute (relative paths resolve from the working
    directory, docs/CONFIG.md): folders as such, files by their folder."""
    folders: list[str] = [cfg.run.out_dir]
    files: list[str | None] = [cfg.run.audit_file]
    rt = cfg.neural_runtime()
    if rt is not None:
        files.append(rt.checkpoint)
    if cfg.face is not None:
        folders.append(cfg.face.pki)  # its certificate is made on first use
        files.append(cfg.face.audit_file)
    for driver in cfg.drivers.values():
        if driver.type == "opcua":
            folders.append(str(driver.options.get("pki", "pki")))  # rejected peers are written there
        if driver.type == "can" and driver.options.get("record"):
            files.append(str(driver.options["record"]))
    out = [working_directory / f for f in folders]
    out += [(working_directory / f).parent for f in files if f]
    return [Path(os.path.normpath(p)) for p in out]


def _low_port(cfg: AppConfig) -> bool:
    ports = [cfg.run.metrics_port, cfg.face.port if cfg.face is not None else None]
    return any(p is not None and 0 < p < 1024 for p in ports)


def _devices_unneeded(cfg: AppConfig) -> bool:
    """True when no driver may need a device node (a USB CAN adapter, a third-party driver)."""
    for driver in cfg.drivers.values():
        if driver.type not in _KNOWN_DRIVERS:
            return False
        if driver.type == "can" and str(driver.options.get("interface", "virtual")) not in _NO_DEVICE_CAN:
            return False
    return True


def _check_path(what: str, path: Path) -> None:
    if any(c in str(path) for c in "\n\r\0"):
        raise ConfigError(f"{what} {str(path)!r}: a path in a unit file cannot hold a line break")


def spec_for(config: str | Path, user: str = "edge", working_directory: str | Path | None = None) -> UnitSpec:
    """Validate ``config`` as ``edge validate`` does, from the working directory (where the
    service resolves its relative paths), and decide the unit. Raises ConfigError."""
    from edge.build import check_buildable
    from edge.config import load_config

    if not _USER.match(user):
        raise ConfigError(f"--user {user!r}: not a valid system user name (lower case letters, digits, _ and -)")
    wd = Path(working_directory if working_directory is not None else Path.cwd()).absolute()
    _check_path("--working-directory", wd)
    if not wd.is_dir():
        raise ConfigError(f"--working-directory {wd}: not a directory")
    config_path = Path(config).absolute()
    _check_path("CONFIG", config_path)
    with contextlib.chdir(wd):
        cfg = load_config(config_path)
        check_buildable(cfg)
    command = edge_command()
    writes = [wd] + [p for p in written_paths(cfg, wd) if not _under(p, wd)]
    notes: list[str] = []
    try:
        pwd.getpwnam(user)
    except KeyError:
        notes.append(
            f"user {user!r} does not exist yet: sudo useradd --system --home-dir {wd} --shell /usr/sbin/nologin {user}"
        )
    for p in writes[1:]:
        notes.append(f"{p} is written by the run and lies outside {wd}: create it, writable by {user!r}")
    if cfg.run.duration is not None:
        notes.append(
            "the configuration sets run.duration: the service stops by itself after it (exit 0, not restarted)"
        )
    # the entry point, and the code it imports: an editable install (pip -e) runs the checkout's
    read = [Path(command[0]), Path(__file__).resolve().parent, config_path, *writes]
    home = "read-only" if any(_under(p, h) for p in read for h in _PROTECTED_HOMES) else "yes"
    return UnitSpec(
        config=config_path,
        user=user,
        working_directory=wd,
        exec_start=(*command, "--log-level", "INFO", "run", str(config_path)),
        write_paths=tuple(writes),
        protect_home=home,
        private_devices=_devices_unneeded(cfg),
        bind_low_port=_low_port(cfg),
        notes=notes,
    )


def quote(arg: str) -> str:
    """One word of a unit file's command line or path list: ``%`` (a specifier) and ``$``
    (a variable) doubled, backslashes and quotes escaped, quoted when it holds a blank."""
    text = arg.replace("\\", "\\\\").replace('"', '\\"').replace("%", "%%").replace("$", "$$")
    return f'"{text}"' if re.search(r"[\s\"']", arg) or not arg else text


def _path_value(path: Path) -> str:
    """A single path setting (WorkingDirectory=): specifiers escaped, no quoting needed."""
    return str(path).replace("%", "%%")


def _joined(words: Iterable[str]) -> str:
    return " ".join(quote(w) for w in words)


def render_unit(spec: UnitSpec) -> str:
    """The unit file's text."""
    caps = "CAP_NET_BIND_SERVICE" if spec.bind_low_port else ""
    lines = [
        f"# {UNIT_NAME} for {spec.config}",
        f"# made by `edge service unit` (edge {__version__}); install, start, watch, stop: docs/SERVICE.md",
        "[Unit]",
        f"Description=edge-controller ({spec.config.name})",
        "After=network-online.target",
        "Wants=network-online.target",
        "# restarted however often it fails (a plant wants its controller back), every RestartSec",
        "StartLimitIntervalSec=0",
        "",
        "[Service]",
        "Type=exec",
        f"User={spec.user}",
        f"WorkingDirectory={_path_value(spec.working_directory)}",
        f"ExecStart={_joined(spec.exec_start)}",
        f"SyslogIdentifier={UNIT_NAME}",
        "Restart=on-failure",
        f"RestartSec={RESTART_SEC}",
        "# exit 2 is a bad configuration or argument: retrying does not mend it",
        "RestartPreventExitStatus=2",
        "# on SIGTERM the controller writes every loop's safe output through its drivers, then exits 0",
        "KillSignal=SIGTERM",
        f"TimeoutStopSec={TIMEOUT_STOP_SEC}",
        "UMask=0027",
        "",
        "# sandbox: the drivers need IP, UNIX, CAN and netlink sockets and nothing privileged",
        "NoNewPrivileges=yes",
        f"CapabilityBoundingSet={caps}",
        f"AmbientCapabilities={caps}",
        "ProtectSystem=strict",
        f"ReadWritePaths={_joined(str(p) for p in spec.write_paths)}",
        f"ProtectHome={spec.protect_home}",
        "PrivateTmp=yes",
        "PrivateMounts=yes",
        "RemoveIPC=yes",
    ]
    if spec.private_devices:
        lines.append("PrivateDevices=yes")
    else:
        lines.append("# no PrivateDevices: a CAN adapter (pcan, kvaser, slcan, ...) or another driver may need /dev")
    lines += [
        "ProtectKernelTunables=yes",
        "ProtectKernelModules=yes",
        "ProtectKernelLogs=yes",
        "ProtectControlGroups=yes",
        "ProtectClock=yes",
        "ProtectHostname=yes",
        "ProtectProc=invisible",
        f"RestrictAddressFamilies={ADDRESS_FAMILIES}",
        "RestrictNamespaces=yes",
        "RestrictRealtime=yes",
        "RestrictSUIDSGID=yes",
        "LockPersonality=yes",
        "MemoryDenyWriteExecute=yes",
        "SystemCallArchitectures=native",
        "# system calls of ordinary services only; any other fails with EPERM instead of killing the controller",
        "SystemCallFilter=@system-service",
        "SystemCallFilter=~@privileged @resources",
        "SystemCallErrorNumber=EPERM",
        "",
        "[Install]",
        "WantedBy=multi-user.target",
    ]
    return "\n".join(lines) + "\n"
