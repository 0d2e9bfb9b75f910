"""The ``edge`` command's logging: which events show, where the lines go, in which format.

An operator runs ``edge run`` and expects to see what the controller does: loop state and
mode changes, commands, fail-safe entries and alarms. Those are INFO and WARNING records of
the ``edge.*`` loggers, so ``edge run`` logs ``edge.*`` from INFO by default; every other
command keeps WARNING (a plant server or ``edge validate`` has nothing to report on a good
day). Third-party libraries stay at WARNING unless ``--log-level DEBUG`` is asked: at INFO
asyncua alone logs a ~2 kB PublishResult every sample.

Where: stderr always; ``--log-file PATH`` adds a file rotated by size
(``logging.handlers.RotatingFileHandler``: ``--log-max-bytes``, ``--log-backups``), so a
run of months keeps a bounded log that outlives the terminal.

Format (``--log-format``):

* ``text``: ``2026-12-22 05:01:55,123 INFO edge.runtime: t=12 min loop top: AUTO -> MAN``.
  When stderr is connected to the journal (systemd sets ``$JOURNAL_STREAM`` to its
  ``device:inode``, systemd.exec(5)), the stderr lines carry no timestamp of their own
  (journald stamps every line) and start with the sd-daemon(3) priority prefix (``<6>``
  INFO, ``<4>`` WARNING, ...), which journald turns into the entry's priority
  (``SyslogLevelPrefix=``, on by default), so ``journalctl -p warning`` filters. A pipe or
  a file that is not the journal keeps the timestamps.
* ``json``: one object a line, the fields in ``JSON_FIELDS`` (docs/LOGS.md): ``ts`` (ISO
  8601 UTC), ``level``, ``logger``, ``msg``, then those of ``EXTRA_FIELDS`` the record
  carries (the runtime passes them with ``extra=``), and ``exc`` for a traceback. On the
  journal each line gets the priority prefix too (journald strips it: the entry's message
  is the bare object).

``configured_logging`` installs this for the length of one command and removes it after,
so ``main()`` called many times in one process (the tests) never stacks handlers.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import logging.handlers
import math
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

from edge.errors import ConfigError

LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
FORMATS = ("text", "json")
#: the level of the ``edge.*`` loggers per command when ``--log-level`` is not given
COMMAND_LEVELS = {"run": "INFO"}
DEFAULT_LEVEL = "WARNING"
DEFAULT_MAX_BYTES = 10 * 1000**2  # 10 MB a file ...
DEFAULT_BACKUPS = 5  # ... and 5 rotated ones: at most 60 MB of log
MIN_MAX_BYTES = 1000  # below this a file holds a handful of lines: a typo, not a choice
MAX_BACKUPS = 1000

#: always in a JSON line
JSON_FIELDS = ("ts", "level", "logger", "msg")
#: in a JSON line when the record carries them (``log.info(..., extra={"loop": ...})``)
EXTRA_FIELDS = (
    "event",  # loop_state, alarm_raised, alarm_cleared, command, write_refused
    "run_time_s",  # the run's time of the event, seconds from its first sample
    "loop",
    "tag",
    "driver",
    "alarm",
    "state",
    "previous_state",
    "reason",
    "command",
    "source",
    "user",
    "target",
    "accepted",
)

#: sd-daemon(3) priority prefixes (syslog levels) by Python level
_PRIORITY = ((logging.ERROR, 3), (logging.WARNING, 4), (logging.INFO, 6))
_TEXT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
_JOURNAL_TEXT = "%(levelname)s %(name)s: %(message)s"


@dataclass(frozen=True)
class LogOptions:
    """What ``--log-*`` asked for, with each command's default level filled in."""

    level: str = DEFAULT_LEVEL
    format: str = "text"
    file: Path | None = None
    max_bytes: int = DEFAULT_MAX_BYTES
    backups: int = DEFAULT_BACKUPS


# ---------------------------------------------------------------- command line


def _max_bytes(text: str) -> int:
    """``--log-max-bytes``: bytes, or a size with a unit ('10 MB', '512 KiB')."""
    from edge.trend import parse_size

    try:
        value = int(text) if text.strip().isdigit() else parse_size(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--log-max-bytes: {exc}") from None
    if value < MIN_MAX_BYTES:
        raise argparse.ArgumentTypeError(f"--log-max-bytes must be at least {MIN_MAX_BYTES} bytes, got {text!r}")
    return value


def _backups(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--log-backups must be an integer, got {text!r}") from None
    if not 1 <= value <= MAX_BACKUPS:
        raise argparse.ArgumentTypeError(f"--log-backups must be 1..{MAX_BACKUPS}, got {value}")
    return value


def add_logging_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--log-*`` options, before the subcommand (``edge --log-file x.log run ...``)."""
    parser.add_argument(
        "--log-level",
        choices=LEVELS,
        help="level of the controller's own loggers (default INFO for run, else WARNING; "
        "libraries log from WARNING unless DEBUG)",
    )
    parser.add_argument(
        "--log-format", choices=FORMATS, default="text", help="text (default) or json: one object a line"
    )
    parser.add_argument("--log-file", type=Path, help="also log to this file, rotated by size")
    parser.add_argument(
        "--log-max-bytes",
        type=_max_bytes,
        default=DEFAULT_MAX_BYTES,
        help=f"rotate the log file at this size (default {DEFAULT_MAX_BYTES // 1000**2} MB; '512 KiB' works)",
    )
    parser.add_argument(
        "--log-backups",
        type=_backups,
        default=DEFAULT_BACKUPS,
        help=f"rotated log files kept: FILE.1 (newest) .. FILE.N (default {DEFAULT_BACKUPS})",
    )


def options_from_args(args: argparse.Namespace) -> LogOptions:
    """The options of one invocation; the level defaults by command (``COMMAND_LEVELS``)."""
    level = args.log_level or COMMAND_LEVELS.get(getattr(args, "command", ""), DEFAULT_LEVEL)
    return LogOptions(level, args.log_format, args.log_file, args.log_max_bytes, args.log_backups)


# ---------------------------------------------------------------- formats


def stream_is_journal(stream: TextIO, environ: dict[str, str] | None = None) -> bool:
    """True when ``stream`` is the journal's stream for this service: ``$JOURNAL_STREAM``
    (``device:inode``, decimal) names the very file ``stream`` writes to, as
    systemd.exec(5) advises to check (the variable is inherited by children whose
    stderr may go elsewhere)."""
    value = (os.environ if environ is None else environ).get("JOURNAL_STREAM", "")
    dev, _, ino = value.partition(":")
    if not (dev.isdigit() and ino.isdigit()):
        return False
    try:
        st = os.fstat(stream.fileno())
    except (OSError, ValueError, AttributeError):  # a stream without a descriptor (a test's capture)
        return False
    return (st.st_dev, st.st_ino) == (int(dev), int(ino))


def priority(levelno: int) -> int:
    """The syslog priority of a Python level (sd-daemon(3) prefixes: 3 err .. 7 debug)."""
    for threshold, prio in _PRIORITY:
        if levelno >= threshold:
            return prio
    return 7


class JsonFormatter(logging.Formatter):
    """One JSON object a line: ``JSON_FIELDS``, then the record's ``EXTRA_FIELDS``, then
    ``exc``. Values that JSON cannot hold (NaN, objects) become null or their text, so
    every line parses."""

    def format(self, record: logging.LogRecord) -> str:
        ts = datetime.fromtimestamp(record.created, tz=UTC).isoformat(timespec="milliseconds")
        line: dict[str, Any] = {
            "ts": ts.replace("+00:00", "Z"),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for name in EXTRA_FIELDS:
            if name in record.__dict__:
                line[name] = _plain(record.__dict__[name])
        if record.exc_info:
            line["exc"] = self.formatException(record.exc_info)
        elif record.exc_text:
            line["exc"] = record.exc_text
        return json.dumps(line, ensure_ascii=False)


def _plain(value: Any) -> Any:
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    return str(value)


class JournalFormatter(logging.Formatter):
    """Another formatter's lines, each with the record's sd-daemon(3) priority prefix: a
    traceback's lines stay at the record's priority instead of journald's default."""

    def __init__(self, inner: logging.Formatter) -> None:
        super().__init__()
        self.inner = inner

    def format(self, record: logging.LogRecord) -> str:
        prefix = f"<{priority(record.levelno)}>"
        return "\n".join(prefix + line for line in self.inner.format(record).splitlines())


def _formatter(fmt: str, journal: bool) -> logging.Formatter:
    if fmt == "json":
        inner: logging.Formatter = JsonFormatter()
    else:
        inner = logging.Formatter(_JOURNAL_TEXT if journal else _TEXT)
    return JournalFormatter(inner) if journal else inner


# ---------------------------------------------------------------- installing


class CurrentStderr(logging.StreamHandler):
    """A handler on ``sys.stderr`` as it is at each record, not as it was at start: while
    the progress bar runs, rich puts a proxy there that prints each line above the bar
    (through the saved stream a log line was glued to the bar's line)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, value: TextIO) -> None:  # StreamHandler.__init__ sets it; sys.stderr rules
        pass


def _open_file(options: LogOptions) -> logging.Handler:
    """The rotating file handler, opened now so a path that cannot be written is one
    clear line before anything runs."""
    assert options.file is not None
    try:
        handler = logging.handlers.RotatingFileHandler(
            options.file, maxBytes=options.max_bytes, backupCount=options.backups, encoding="utf-8"
        )
    except OSError as exc:
        raise ConfigError(f"--log-file {options.file}: cannot open: {exc.strerror or exc}") from None
    handler.setFormatter(_formatter(options.format, journal=False))
    return handler


@contextlib.contextmanager
def configured_logging(options: LogOptions, stream: TextIO | None = None) -> Iterator[list[logging.Handler]]:
    """Log as ``options`` say while the block runs (to ``stream``, default stderr), then
    put back the levels and handlers found. Yields the handlers installed."""
    level = getattr(logging, options.level)
    root, own = logging.getLogger(), logging.getLogger("edge")
    saved = (root.level, own.level)
    handlers: list[logging.Handler] = []
    if options.file is not None:
        handlers.append(_open_file(options))
    console = CurrentStderr() if stream is None else logging.StreamHandler(stream)
    console.setFormatter(_formatter(options.format, journal=stream_is_journal(stream or sys.stderr)))
    handlers.insert(0, console)
    root.setLevel(level if level <= logging.DEBUG else max(level, logging.WARNING))
    own.setLevel(level)
    for handler in handlers:
        root.addHandler(handler)
    try:
        yield handlers
    finally:
        for handler in handlers:
            root.removeHandler(handler)
            handler.close()
        root.setLevel(saved[0])
        own.setLevel(saved[1])
