"""The fault campaign (issue 11): every fault of the table against every driver with a real
counterpart, on the wall clock (200 ms samples) and the simulated clock (1 min samples at
300x, i.e. 0.2 s of wall time each); results in benchmarks/results/faults.md.

The harness is tests/faults/fault_harness.py (in-process controller, counterpart on
127.0.0.1, faults at known samples, writes observed at the device; the CAN faults in
tests/faults/can_faults.py) and tests/faults/proc_harness.py (the controller as `edge run`
in a subprocess, for the faults of its own process and its storage). CI runs a quick
subset (tests/faults/).

    python benchmarks/faults.py [--outage 5] [--stop 10] [--only TEXT] [--driver modbus|can|opcua]...
    python benchmarks/faults.py --driver modbus --driver opcua --driver can --only 'edge run'

``--driver`` runs one driver's rows and replaces only those (and that driver's paragraph
and closing note) in the existing results file; with ``--only`` just the rows run again
(the second line: only the controller-process rows, `edge run` against each protocol's
plant server, tests/faults/proc_harness.py).
The OPC UA faults are in tests/faults/opcua_faults.py (both input modes, and the kill also
with security).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import platform
import signal
import sys
import tempfile
import time
from collections.abc import Callable, Coroutine, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "faults"))

from can_faults import CAN_FAULTS, can_fault  # noqa: E402
from fault_harness import MODBUS_FAULTS, modbus_fault  # noqa: E402
from opcua_faults import MODES, NOT_IN_MODE, OPCUA_FAULTS, SECURE, opcua_fault  # noqa: E402
from proc_harness import Controller, fsize_limit, sigterm_run, sim_config, stopped_run  # noqa: E402

HEADER = (
    "| driver | clock | fault | samples to fail-safe | outputs during the fault | bad writes | largest step at "
    "recovery | learning lost | exit | note | log (warnings, first of each) |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|"
)


def process_rows(tmp: Path, stop_s: float) -> list[str]:
    """The controller's own process and its storage (simulator driver, wall clock, 200 ms)."""
    rows = []
    # stopped: SIGSTOP then SIGCONT
    d = tmp / "stop"
    d.mkdir()
    ctl = Controller(sim_config(d, duration=f"{stop_s + 8:g} s"), d / "out")
    ctl.wait_for_line("running:")
    time.sleep(1.0)
    ctl.signal(signal.SIGSTOP)
    time.sleep(stop_s)
    ctl.signal(signal.SIGCONT)
    rc, _, err = ctl.finish(timeout=stop_s + 60)
    t = ctl.trend_t()
    gap = max(b - a for a, b in zip(t, t[1:]))
    s = ctl.summary()
    rows.append(
        f"| simulator | wall | controller stopped {stop_s:g} s (SIGSTOP, SIGCONT) | - | nothing written while "
        f"stopped | 0 | - | n/a | {rc} | no catch-up burst: a {gap:.1f} s gap in the trend, {s['skipped_samples']} "
        f"deadlines skipped, {s['samples']} samples run, last sample at {t[-1]:.1f} s of a {stop_s + 8:g} s run | {_warn(err)} |"
    )
    # SIGTERM
    d = tmp / "term"
    d.mkdir()
    ctl = Controller(sim_config(d, duration="60 s"), d / "out")
    ctl.wait_for_line("running:")
    time.sleep(1.0)
    ctl.signal(signal.SIGTERM)
    rc, _, err = ctl.finish(timeout=30)
    safe = next((x.split("INFO edge.runtime: ")[-1] for x in err.splitlines() if "safe outputs written" in x), "-")
    rows.append(
        f"| simulator | wall | SIGTERM | - | safe outputs written at exit | 0 | - | n/a | {rc} | "
        f"summary.json written ({ctl.summary()['samples']} samples) | {safe} |"
    )
    # SIGKILL while checkpointing (a checkpoint every sample), 5 times, then a restart
    d = tmp / "kill"
    d.mkdir()
    cfg = sim_config(d, duration="60 s", neural=True, checkpoint_interval="0.2 s")
    lost = []
    for i in range(5):
        ctl = Controller(cfg, d / f"out{i}")
        ctl.wait_for_line("checkpoint saved")
        time.sleep(0.03 + 0.04 * i)
        at = time.time()
        ctl.signal(signal.SIGKILL)
        ctl.finish(timeout=30)
        lost.append(at - (d / "weights.npz").stat().st_mtime)
    ctl = Controller(cfg, d / "final", "--duration", "0.4 s")
    rc, _, err = ctl.finish(timeout=60)
    loaded = "loads after every kill" if "neural weights loaded" in err else "NOT LOADED"
    rows.append(
        f"| simulator + neural | wall | SIGKILL mid-checkpoint (x5) | - | - | 0 | - | <= {max(lost):.2f} s "
        f"(interval 0.2 s) | {rc} (restart) | checkpoint {loaded}; written to a temp file, fsync, rename | "
        f"{_warn(err)} |"
    )
    # SIGKILL while the trend streams (flushed every 0.1 s), 5 times in one out_dir, then a restart there
    d = tmp / "killtrend"
    d.mkdir()
    cfg = sim_config(d, duration="60 s")
    out = d / "out"
    partial, rows_at_kill = 0, []
    for i in range(5):
        ctl = Controller(cfg, out)
        ctl.wait_for_line("running:")
        time.sleep(0.3 + 0.13 * i)  # the fault's moment: somewhere in the stream
        ctl.signal(signal.SIGKILL)
        ctl.finish(timeout=30)
        text = (out / "trend.csv").read_text(encoding="utf-8")
        rows_at_kill.append(max(0, text.count("\n") - 1))
        partial += 0 if text.endswith("\n") else 1
    ctl = Controller(cfg, out, "--duration", "0.4 s")
    rc, _, err = ctl.finish(timeout=60)
    kept = sorted(out.glob("unfinished-*/trend.csv"))
    kept_rows = [max(0, k.read_text(encoding="utf-8").count("\n") - 1) for k in kept]
    rows.append(
        f"| simulator | wall | SIGKILL mid-trend-write (x5), restarted in the same out_dir | - | - | 0 | - | n/a | "
        f"{rc} (restart) | every killed run's trend kept ({len(kept)} unfinished-* folders, rows "
        f"{'/'.join(map(str, kept_rows))} as at the kills {'/'.join(map(str, rows_at_kill))}); a partial last line "
        f"in {partial} of 5 | {_warn(err)} |"
    )
    # storage: RLIMIT_FSIZE (a full disk) on trend and checkpoint
    d = tmp / "full"
    d.mkdir()
    ctl = Controller(sim_config(d, duration="4 s", neural=True), d / "out", preexec=fsize_limit(1500))
    rc, out, err = ctl.finish(timeout=60)
    s = ctl.summary()
    fs = sum(s["failsafe_samples"].values())
    rows.append(
        f"| simulator + neural | wall | storage full (RLIMIT_FSIZE 1500 B) | - | not affected ({fs} fail-safe "
        f"samples) | 0 | - | checkpoints fail, logged | {rc} | {s['samples']} samples; "
        f"{'trend incomplete reported' if 'trend incomplete' in out else 'no report'} | {_warn(err)} |"
    )
    d = tmp / "nodir"
    d.mkdir()
    (d / "afile").write_text("x")
    ctl = Controller(sim_config(d), d / "afile" / "out")
    rc, _, err = ctl.finish(timeout=60)
    rows.append(
        f"| simulator | wall | out_dir cannot be created | - | nothing started | 0 | - | n/a | {rc} | refused "
        f"before any driver starts | {_warn(err)} |"
    )
    return rows


#: the controller's own process faults against a protocol's plant server (``--only 'edge run'``: just these)
PROC_FAULTS = ("edge run: controller stopped {stop:g} s (SIGSTOP, SIGCONT)", "edge run: SIGTERM")
PROC_DRIVER = {"modbus": "modbus", "opcua": "opcua (subscription)", "can": "can"}


def proc_driver_rows(proto: str, tmp: Path, stop_s: float, only: str | None) -> list[str]:
    """`edge run` on the protocol's campaign config (wall clock, 200 ms) against `edge sim
    serve --protocol PROTO --lockstep` in its own process: stopped (SIGSTOP for ``stop_s``,
    SIGCONT) and SIGTERM, the writes as the server received them."""
    rows = []
    drv = PROC_DRIVER[proto]
    stopped, term = (f.format(stop=stop_s) for f in PROC_FAULTS)
    if not only or only in stopped:
        d = Path(tempfile.mkdtemp(dir=tmp))
        r = stopped_run(proto, d, stop_s)
        s = r["summary"]
        det = "-" if r["failsafe_after_resume"] is None else str(r["failsafe_after_resume"])
        reasons = f" ({'; '.join(r['reasons'])[:120]})" if r["reasons"] else ""
        rows.append(
            f"| {drv} | wall | {stopped} | {det} | nothing written while stopped ({r['written_while_stopped']} writes "
            f"at the server in {stop_s:g} s) | {r['bad_writes'] + r['written_while_stopped']} | "
            f"{r['step_at_resume']:.3g} (normal {r['normal_step']:.3g}) | n/a (no neural block) | {r['rc']} | "
            f"no catch-up burst: {r['u1_first_s_after']} writes of u1 at the server in the 1 s after SIGCONT (the "
            f"first {r['first_write_after'] * 1000:.0f} ms after it, then >= {r['min_u1_interval_after']:.2f} s "
            f"apart); a {r['gap']:.1f} s gap in the trend, {s['skipped_samples']} deadlines skipped, "
            f"{s['samples']} samples run, last at {r['last_t']:.1f} s of {stop_s + 8:g} s; "
            f"{r['failsafe_samples_after_resume']} fail-safe samples after it{reasons} | {_warn(r['stderr'])} |"
        )
        print(rows[-1], flush=True)
    if not only or only in term:
        d = Path(tempfile.mkdtemp(dir=tmp))
        r = sigterm_run(proto, d)
        got = ", ".join(f"{n}={v:.4g}" for n, v in sorted(r["last"].items()))
        safe = ", ".join(f"{n}={v:.4g}" for n, v in sorted(r["safe"].items())) or "NONE LOGGED"
        same = all(n in r["last"] and abs(r["last"][n] - v) <= max(1e-4, 1e-3 * abs(v)) for n, v in r["safe"].items())
        after = max(r["last_after_term"].values(), default=math.nan) * 1000
        n = r["summary"]["samples"] if r["summary"] else "no summary.json"
        rows.append(
            f"| {drv} | wall | {term} | - | safe outputs written at exit: the server's last {got} "
            f"{'=' if same and r['safe'] else 'DIFFER FROM'} the logged {safe} (fail-safe hold) | {r['bad_writes']} "
            f"| - | n/a (no neural block) | {r['rc']} | the server's last write {after:.0f} ms after SIGTERM; "
            f"summary.json written ({n} samples) | {_warn(r['stderr'])} |"
        )
        print(rows[-1], flush=True)
    return rows


def _warn(stderr: str) -> str:
    keep = []
    for line in stderr.splitlines():
        for level in (" WARNING ", " ERROR "):
            if level in line:
                text = line.split(level, 1)[1].split(": ", 1)[-1]
                keep.append(text.replace("|", "/")[:110])
        if line.startswith("edge:"):
            keep.append(line.replace("|", "/")[:110])
    return "; ".join(dict.fromkeys(keep))[:300] or "-"


async def _rows(faults: Sequence[str], run: Any, tmp: Path, outage: float, only: str | None) -> list[str]:
    """Each fault on both clocks (the in-process controller)."""
    rows = []
    for fault in faults:
        if only and only not in fault:
            continue
        for clock in ("wall", "simulated"):
            d = Path(tempfile.mkdtemp(dir=tmp))
            o = await run(fault, clock, d, outage=outage)
            print(o.row(), flush=True)
            rows.append(o.row())
    return rows


async def modbus_rows(tmp: Path, outage: float, only: str | None, stop: float) -> list[str]:
    rows = await _rows(MODBUS_FAULTS, modbus_fault, tmp, outage, only)
    return rows + await asyncio.to_thread(proc_driver_rows, "modbus", tmp, stop, only)


async def can_rows(tmp: Path, outage: float, only: str | None, stop: float) -> list[str]:
    rows = await _rows(CAN_FAULTS, can_fault, tmp, outage, only)
    return rows + await asyncio.to_thread(proc_driver_rows, "can", tmp, stop, only)


async def opcua_rows(tmp: Path, outage: float, only: str | None, stop: float) -> list[str]:
    """Every OPC UA fault in both input modes (read, subscription) on both clocks, and the
    kill with Basic256Sha256 + SignAndEncrypt; then the controller's own process faults."""
    rows = []
    for fault in OPCUA_FAULTS:
        if only and only not in fault:
            continue
        for mode in MODES:
            if (fault, mode) in NOT_IN_MODE:
                continue
            for clock in ("wall", "simulated"):
                d = Path(tempfile.mkdtemp(dir=tmp))
                o = await opcua_fault(fault, clock, d, mode=mode, outage=outage)
                print(o.row(), flush=True)
                rows.append(o.row())
    kill = "peer killed, back after {outage:g} s"  # once more with security, in the default mode
    for clock in ("wall", "simulated") if not only or only in kill else ():
        d = Path(tempfile.mkdtemp(dir=tmp))
        o = await opcua_fault(kill, clock, d, mode="subscription", outage=outage, security=SECURE)
        print(o.row(), flush=True)
        rows.append(o.row())
    return rows + await asyncio.to_thread(proc_driver_rows, "opcua", tmp, stop, only)


CAMPAIGNS: dict[str, Callable[[Path, float, str | None, float], Coroutine[Any, Any, list[str]]]] = {
    "modbus": modbus_rows,
    "can": can_rows,
    "opcua": opcua_rows,
}


def _key(row: str) -> tuple[str, ...]:
    """A row's driver (with its input mode), clock and fault."""
    return tuple(c.strip() for c in row.split("|")[1:4])


def merge(
    text: str,
    driver: str,
    rows: list[str],
    paragraph: list[str],
    note: list[str],
    command: str,
    *,
    partial: bool = False,
) -> str:
    """``text`` (a results file) with ``driver``'s rows, its paragraph and its closing note
    replaced (``partial``: only the rows run again); the other drivers' rows and text kept."""
    lines = text.splitlines()

    def of_driver(x: str) -> bool:
        return x.startswith((f"| {driver} |", f"| {driver} ("))

    at = next((i for i, x in enumerate(lines) if of_driver(x)), None)
    if partial:  # a re-run of some rows: each replaces its namesake in place, the others stay
        new = {_key(r): r for r in rows}
        kept = [new.pop(_key(x), x) if of_driver(x) else x for x in lines]
        rows = list(new.values())  # rows not in the file before
        last = max((i for i, x in enumerate(kept) if of_driver(x)), default=None)
        at = None if last is None else last + 1
    else:
        kept = [x for x in lines if not of_driver(x)]
    if at is None:  # before the controller's own rows, or at the end of the table
        at = next((i for i, x in enumerate(kept) if x.startswith("| simulator")), None)
        if at is None:
            at = max(i for i, x in enumerate(kept) if x.startswith("|")) + 1
    kept[at:at] = rows

    def replace_block(new: list[str], before: str) -> None:
        """The block (up to a blank line) that starts like ``new``; absent: put before ``before``."""
        start = new[0].split(":")[0] + ":"
        i = next((j for j, x in enumerate(kept) if x.startswith(start)), None)
        if i is None:
            j = next((j for j, x in enumerate(kept) if x.startswith(before)), len(kept))
            kept[j:j] = [*new, ""]
            return
        end = next((j for j in range(i, len(kept)) if not kept[j].strip()), len(kept))
        kept[i:end] = new

    if paragraph:
        replace_block(paragraph, "| driver |")
    if note:
        replace_block(note, "Not yet in the table")
    for i, x in enumerate(kept):
        if x.startswith("Command:"):
            if partial:
                kept[i] = f"{x.rstrip().removesuffix('.')}; then {command}."
            else:
                head = x.split(f"; {driver} rows:")[0].rstrip().removesuffix(".")
                kept[i] = f"{head}; {driver} rows: {command}."
            break
    return "\n".join(kept) + "\n"


CAN_TEXT = [
    "CAN: config/woodberry-can.yaml against the plant node: `edge sim serve --protocol can --lockstep` in",
    "its own process (down at start, killed by PID and restarted on the same port; the writes are",
    "those a second client on the bridge decoded from the bus), or the same `PlantCanNode` in",
    "process with faults on its own frames (`FaultNode`; the writes are the commands the plant took).",
    "All over python-can-remote bridges on 127.0.0.1. Lockstep rows: `sync` on WB_Status.K (echo CmdAlive), 80 ms;",
    "`real time` rows: the node advances every 0.2 s by itself and the driver has no `sync` (a real",
    "bus: only `max_age` tells a silent or slow node; k gets 5 samples there, it is sent every 500",
    "ms). `max_age` and `frozen_after` 3 samples, outputs read back (`readback: true`). Slow: the",
    "node's frames come only every 0.8x / 1.5x `max_age`; in lockstep, each answer 1.5 samples late",
    "(`sync.echo`: WB_Status.CmdAlive tells it answers the previous command). The second writer is python-can's own",
    "`can.player` replaying a WB_Command frame (valid CRC) onto the bus, its alive counter out of",
    "sequence or the successor of the controller's last.",
]
CAN_NOTE = [
    "CAN notes: CAN has no application-level acknowledgment (the ACK slot says only that some node",
    "received the frame), so a command the node refused shows only as its missing answer (`sync`).",
    "A second writer cannot be told by its source (frames carry none): the node accepts a command",
    "only in the alive-counter sequence, and the controller flags any frame with its own transmit",
    "id that it did not send (logged, read back, the next write reported `contested`). An intruder",
    "that uses the successor of the controller's counter is taken by the plant (the row with 1 bad",
    "write); the database has no float signal, so there is no NaN/+inf encoding to inject.",
]

OPCUA_TEXT = [
    "OPC UA (tests/faults/opcua_faults.py): config/woodberry-opcua.yaml with security none, in both",
    "input modes (`read`: one batched Read per sample; `subscription`, the driver's default:",
    "monitored items), against the lockstep OPC UA plant server (`PlantOpcUaServer` in process, or",
    "`edge sim serve --protocol opcua` in its own process for the kill, which is also run with",
    "Basic256Sha256 + SignAndEncrypt, certificates exchanged as docs/OPCUA.md says); timeout 80 ms,",
    "keep-alive 200 ms, `max_age` and `frozen_after` 3 samples. Faults injected through the server: a",
    "node's StatusCode (BadNodeIdUnknown on y1 for one sample), a ServiceFault on one Read",
    "(BadCommunicationError; read mode only: subscriptions send no Read) or one Write",
    "(BadNotWritable), u1 refused per node for one sample (BadOutOfRange: its declared limits",
    "narrowed), a forced value on y1. Silent: the server stops listening (its connections dropped)",
    "and a peer that accepts and never answers takes its port; hung: the connection stays open and a",
    "proxy drops every answer; slow: the proxy delivers every answer late by the same time (several",
    "OPC UA requests are in flight at once). The second writer is another asyncua client writing U1.",
    "Writes are counted as the server accepted them.",
]
OPCUA_NOTE = [
    "OPC UA notes: every fault of the table that concerns the driver and its server: down at start,",
    "killed by PID and restarted, silent, hung, slow (0.8x and 1.5x the timeout), a bad StatusCode on",
    "one node, a ServiceFault on one Read and on one Write, one write refused per node",
    "(BadOutOfRange), NaN, +inf, out of limits, frozen, a jump, a second writer; in both input modes",
    "and on both clocks; the kill also with security. Not covered: the other OPC UA faults with",
    "security (they run with none).",
]
PROC_TEXT = [
    "Controller process (`edge run: ...` rows): `edge run` in a subprocess on woodberry-modbus.yaml,",
    "woodberry-opcua.yaml (subscription) or woodberry-can.yaml with the campaign's settings above (wall",
    "clock, 200 ms), against `edge sim serve --protocol modbus|opcua|can --lockstep` in its own process;",
    "the writes are those the server received (its write log; on CAN the WB_Command frames a second",
    "client on the bridge decoded), stamped with CLOCK_MONOTONIC like the signals. Stopped: SIGSTOP",
    "after 5 writes, SIGCONT after the stop, the run's duration the stop + 8 s. SIGTERM after 5 writes.",
]
TEXTS = {"can": (CAN_TEXT, CAN_NOTE), "opcua": (OPCUA_TEXT, OPCUA_NOTE)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outage", type=float, default=5.0, help="seconds a killed / silent / slow peer lasts")
    parser.add_argument("--stop", type=float, default=10.0, help="seconds the controller is SIGSTOPped")
    parser.add_argument("--only", help="only the protocol faults whose name contains this")
    parser.add_argument(
        "--driver",
        choices=sorted(CAMPAIGNS),
        action="append",
        help="only this driver's rows, merged into --out (repeatable; with --only 'edge run': just the "
        "controller-process rows)",
    )
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "faults.md"))
    ns = parser.parse_args()
    if ns.driver:
        for driver in dict.fromkeys(ns.driver):
            started = time.monotonic()
            with tempfile.TemporaryDirectory() as tmp:
                rows = asyncio.run(CAMPAIGNS[driver](Path(tmp), ns.outage, ns.only, ns.stop))
            took = time.monotonic() - started
            only = f" --only '{ns.only}'" if ns.only else ""
            command = f"`python benchmarks/faults.py --driver {driver}{only}` ({took:.0f} s)"
            out = Path(ns.out)
            paragraph, note = TEXTS.get(driver, ([], []))
            text = merge(out.read_text(encoding="utf-8"), driver, rows, paragraph, note, command, partial=bool(ns.only))
            out.write_text(text, encoding="utf-8")
            print(f"written {ns.out} ({took:.0f} s)")
        return 0
    started = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for run in CAMPAIGNS.values():
            rows += asyncio.run(run(Path(tmp), ns.outage, ns.only, ns.stop))
        if ns.only is None:
            rows += process_rows(Path(tmp), ns.stop)
    took = time.monotonic() - started
    cmd = "python benchmarks/faults.py" + (f" --outage {ns.outage:g}" if ns.outage != 5.0 else "")
    text = "\n".join(
        [
            "# Fault campaign (issue 11)",
            "",
            f"Command: `{cmd}` ({took:.0f} s; "
            f"{platform.system()}, Python {platform.python_version()}, {os.cpu_count()} cores shared).",
            "",
            "Modbus: config/woodberry-modbus.yaml against the lockstep plant server (`PlantModbusServer`, or",
            "`edge sim serve` in its own process for the kill), a register bank that fails chosen requests, a",
            "silent peer or a delaying proxy, all on 127.0.0.1; timeout 60 ms, `max_age` and `frozen_after`",
            "3 samples, `max_failed_writes` 3, fail-safe `hold`. Wall clock: 200 ms samples; simulated",
            "clock: 1 min samples at 300x. Samples to fail-safe: from the first sample that could see the",
            "fault (0: that sample). Bad writes are counted at the device: not finite, outside the tag's",
            "limits, or not the held value while the loop was in fail-safe. The step at recovery is the",
            "largest output change in the samples around the return to AUTO, beside the largest step",
            "before the fault.",
            "",
            *CAN_TEXT,
            "",
            *OPCUA_TEXT,
            "",
            HEADER,
            *rows,
            "",
            *CAN_NOTE,
            "",
            *OPCUA_NOTE,
            "",
            *PROC_TEXT,
            "",
            "Not yet in the table: SIGKILL mid-checkpoint, storage full and no out_dir run with the",
            "simulator driver only.",
            "",
        ]
    )
    Path(ns.out).write_text(text, encoding="utf-8")
    print(f"written {ns.out} ({took:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
