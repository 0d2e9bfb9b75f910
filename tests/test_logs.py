"""The ``edge`` command's logs (edge/logs.py): what an operator sees at the default level,
JSON lines and their fields, the journal's format, file rotation, and bad options."""

from __future__ import annotations

import io
import json
import logging
import os
import subprocess
import sys
from datetime import datetime, timedelta
from pathlib import Path

import pytest

from edge.cli import build_parser, main
from edge.logs import (
    JSON_FIELDS,
    JsonFormatter,
    LogOptions,
    configured_logging,
    options_from_args,
    stream_is_journal,
)

ROOT = Path(__file__).resolve().parents[1]

# the bottom loop's mode follows r2 of a CSV scenario (>= 0.5 AUTO): MAN at 5 min, AUTO at 10 min;
# y1 reads bad from 20 to 25 min: the top loop fails safe and returns, with its alarm
_CONFIG = """
sample_period: 1 min
drivers:
  plant:
    type: simulator
    options:
      plant: {{model: wood-berry}}
      scenario: csv:{csv}
      faults: [{{tag: y1, start: 20 min, end: 25 min, kind: bad}}]
tags:
  y1: {{driver: plant, address: y1, limits: [-20, 20]}}
  y2: {{driver: plant, address: y2, limits: [-20, 20]}}
  r1: {{driver: plant, address: r1}}
  mode_bottom: {{driver: plant, address: r2}}
  u1: {{driver: plant, address: u1, writable: true, readback: true, limits: [-1.9, 1.9]}}
  u2: {{driver: plant, address: u2, writable: true, readback: true, limits: [-1.7, 1.7]}}
loops:
  - {{name: top, pv: y1, sp: r1, out: u1, kc: 0.2, ti: 4.44 min}}
  - {{name: bottom, pv: y2, sp: 0.0, out: u2, kc: -0.04, ti: 2.67 min, mode_tag: mode_bottom}}
"""


@pytest.fixture
def events_config(tmp_path: Path) -> Path:
    csv = tmp_path / "modes.csv"
    csv.write_text("time,r1,r2,d\n0,0,1,0\n5,0,0,0\n10,0,1,0\n30,0,1,0\n", encoding="utf-8")
    path = tmp_path / "events.yaml"
    path.write_text(_CONFIG.format(csv=csv), encoding="utf-8")
    return path


def _edge(
    *args: str, env: dict[str, str] | None = None, stderr: object = subprocess.PIPE
) -> subprocess.CompletedProcess:  # type: ignore[type-arg]
    return subprocess.run(
        [sys.executable, "-m", "edge.cli", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=stderr,  # type: ignore[arg-type]
        text=True,
        timeout=120,
        env=env,
    )


def test_mode_changes_commands_and_failsafe_show_at_the_default_level(events_config: Path, tmp_path: Path) -> None:
    """``edge run`` without --log-level: the operator's mode change (an INFO command and an
    INFO state change), the fail-safe entry and its return, and the alarm all show."""
    proc = _edge("run", str(events_config), "--out", str(tmp_path / "run"), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    err = proc.stderr
    assert "INFO edge.audit: source=tag mode_bottom user=- bottom mode: AUTO -> MAN accepted" in err, err
    assert "INFO edge.runtime: t=5 min loop bottom: AUTO -> MAN" in err, err
    assert "INFO edge.runtime: t=10 min loop bottom: MAN -> AUTO" in err, err
    assert "WARNING edge.runtime: t=20 min loop top: AUTO -> FAILSAFE (pv y1 bad" in err, err
    assert "INFO edge.runtime: t=25 min loop top: FAILSAFE -> AUTO" in err, err
    assert "WARNING edge.alarms: ALARM t=20 min loop top in FAILSAFE" in err, err
    assert "INFO edge.alarms: alarm cleared t=25 min" in err, err
    assert "Traceback" not in err


def test_json_lines_parse_and_carry_the_fields(events_config: Path, tmp_path: Path) -> None:
    """--log-format json with --log-file: every stderr line and every file line is one JSON
    object with ts (ISO 8601 UTC), level, logger, msg, and the events' own fields."""
    log_file = tmp_path / "edge.log"
    proc = _edge(
        "--log-format", "json", "--log-file", str(log_file),
        "run", str(events_config), "--out", str(tmp_path / "run"), "--no-progress",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.splitlines()
    assert lines and lines == log_file.read_text(encoding="utf-8").splitlines()
    records = [json.loads(line) for line in lines]
    for rec in records:
        assert list(rec)[:4] == list(JSON_FIELDS), rec
        ts = datetime.fromisoformat(rec["ts"])
        assert rec["ts"].endswith("Z") and ts.utcoffset() == timedelta(0), rec
        assert rec["level"] in ("INFO", "WARNING") and rec["logger"].startswith("edge."), rec
    states = [r for r in records if r.get("event") == "loop_state"]
    assert [(r["loop"], r["previous_state"], r["state"], r["run_time_s"]) for r in states] == [
        ("bottom", "AUTO", "MAN", 300.0),
        ("bottom", "MAN", "AUTO", 600.0),
        ("top", "AUTO", "FAILSAFE", 1200.0),
        ("top", "FAILSAFE", "AUTO", 1500.0),
    ]
    assert states[2]["level"] == "WARNING" and states[2]["reason"].startswith("pv y1 bad")
    (command,) = [r for r in records if r.get("event") == "command" and r["run_time_s"] == 300.0]
    assert command["command"] == "mode" and command["loop"] == "bottom" and command["accepted"] is True
    assert command["source"] == "tag mode_bottom" and command["user"] is None
    raised = [r for r in records if r.get("event") == "alarm_raised"]
    assert [(r["alarm"], r["loop"]) for r in raised] == [("failsafe.top", "top")]


def test_on_the_journal_lines_carry_the_priority_and_no_timestamp(events_config: Path, tmp_path: Path) -> None:
    """stderr that is the journal's stream ($JOURNAL_STREAM names its device and inode, as
    systemd sets it): sd-daemon priority prefixes, no timestamp (journald stamps)."""
    err_path = tmp_path / "stderr.txt"
    with err_path.open("w", encoding="utf-8") as err:
        st = os.fstat(err.fileno())
        env = dict(os.environ, JOURNAL_STREAM=f"{st.st_dev}:{st.st_ino}")
        proc = _edge("run", str(events_config), "--out", str(tmp_path / "run"), env=env, stderr=err)
    assert proc.returncode == 0
    lines = err_path.read_text(encoding="utf-8").splitlines()
    assert "<6>INFO edge.runtime: t=5 min loop bottom: AUTO -> MAN" in lines, lines
    assert any(line.startswith("<4>WARNING edge.runtime: t=20 min loop top: AUTO -> FAILSAFE") for line in lines)
    assert all(line[:3] in ("<6>", "<4>") for line in lines), lines
    # the variable inherited by a child whose stderr goes elsewhere, or unset: not the journal
    with err_path.open("a", encoding="utf-8") as err:
        assert stream_is_journal(err, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})
        assert not stream_is_journal(err, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino + 1}"})
        assert not stream_is_journal(err, {})
    assert not stream_is_journal(io.StringIO(), {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})


def test_the_file_rotates_at_its_size_and_keeps_its_backups(tmp_path: Path) -> None:
    """--log-max-bytes 2 kB --log-backups 2: no file grows past 2000 bytes, the newest lines
    are in FILE, the older in FILE.1, FILE.2, and nothing beyond."""
    path = tmp_path / "edge.log"
    args = build_parser().parse_args(
        ["--log-file", str(path), "--log-max-bytes", "2 kB", "--log-backups", "2", "validate", "x.yaml"]
    )
    options = options_from_args(args)
    assert (options.max_bytes, options.backups, options.level) == (2000, 2, "WARNING")
    with configured_logging(options, stream=io.StringIO()) as installed:
        log = logging.getLogger("edge.test_logs")
        for i in range(100):
            log.warning("line %03d %s", i, "x" * 50)  # ~100 bytes with the timestamp and names
    files = [path, path.with_name("edge.log.1"), path.with_name("edge.log.2")]
    assert all(f.exists() for f in files) and not path.with_name("edge.log.3").exists()
    sizes = [f.stat().st_size for f in files]
    assert all(1500 < s <= 2000 for s in sizes[1:]) and 0 < sizes[0] <= 2000, sizes
    numbers = [int(line.split("line ")[1][:3]) for f in reversed(files) for line in f.read_text().splitlines()]
    assert numbers == list(range(numbers[0], 100)), numbers  # in order, the newest last, no gap
    assert not set(installed) & set(logging.getLogger().handlers)  # removed after the block


def test_json_formatter_keeps_every_line_parseable() -> None:
    """A NaN field, an object field and a traceback still make one valid JSON line."""
    try:
        raise ValueError("boom")
    except ValueError:
        record = logging.LogRecord("edge.x", logging.ERROR, __file__, 1, "value %s", ("v",), sys.exc_info())
    record.__dict__.update(loop="top", reason=float("nan"), tag=Path("u1"), unlisted="not shown")
    line = JsonFormatter().format(record)
    assert "\n" not in line
    data = json.loads(line)
    assert data["msg"] == "value v" and data["loop"] == "top" and data["reason"] is None and data["tag"] == "u1"
    assert "unlisted" not in data and "ValueError: boom" in data["exc"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--log-format", "xml"], "argument --log-format: invalid choice: 'xml'"),
        (["--log-max-bytes", "ten"], "--log-max-bytes: cannot read size 'ten'"),
        (["--log-max-bytes", "10"], "--log-max-bytes must be at least 1000 bytes, got '10'"),
        (["--log-max-bytes", "5 parsecs"], "unknown size unit 'parsecs'"),
        (["--log-backups", "0"], "--log-backups must be 1..1000, got 0"),
        (["--log-level", "LOUD"], "argument --log-level: invalid choice: 'LOUD'"),
    ],
)
def test_bad_log_options_are_one_line_and_exit_2(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        main([*args, "validate", str(ROOT / "config" / "woodberry-sim.yaml")])
    err = capsys.readouterr().err
    assert info.value.code == 2 and message in err and "Traceback" not in err, err
    assert err.count("edge: error:") == 1


def test_a_log_file_that_cannot_be_opened_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "no" / "such" / "dir" / "edge.log"
    assert main(["--log-file", str(bad), "validate", str(ROOT / "config" / "woodberry-sim.yaml")]) == 2
    err = capsys.readouterr().err
    assert f"edge: --log-file {bad}: cannot open: No such file or directory" in err and "Traceback" not in err


def test_levels_by_command_and_libraries_held_at_warning() -> None:
    """run logs the controller's events from INFO, other commands from WARNING; a library's
    logger stays at WARNING unless DEBUG is asked; the levels found are put back after."""
    parser = build_parser()
    assert options_from_args(parser.parse_args(["run", "c.yaml"])).level == "INFO"
    assert options_from_args(parser.parse_args(["validate", "c.yaml"])).level == "WARNING"
    assert options_from_args(parser.parse_args(["--log-level", "ERROR", "run", "c.yaml"])).level == "ERROR"
    before = logging.getLogger().level, logging.getLogger("edge").level
    for level, library in (("INFO", logging.WARNING), ("DEBUG", logging.DEBUG)):
        with configured_logging(LogOptions(level=level), stream=io.StringIO()):
            assert logging.getLogger("edge.runtime").getEffectiveLevel() == getattr(logging, level)
            assert logging.getLogger("asyncua.client").getEffectiveLevel() == library
    assert (logging.getLogger().level, logging.getLogger("edge").level) == before


def test_stderr_is_looked_up_at_each_record(monkeypatch: pytest.MonkeyPatch) -> None:
    """The progress bar (rich) swaps sys.stderr for a proxy that prints lines above the bar;
    a record logged after that goes to the proxy, not to the stream found at start (where
    it was glued to the bar's line on a terminal)."""
    with configured_logging(LogOptions(level="INFO")):
        later = io.StringIO()
        monkeypatch.setattr(sys, "stderr", later)
        logging.getLogger("edge.test_logs").info("after the bar started")
    assert "INFO edge.test_logs: after the bar started" in later.getvalue()
