"""The controller as a separate process (`edge run`), for the faults that hit the process
itself: SIGSTOP / SIGCONT, SIGTERM, SIGKILL, and storage limits (RLIMIT_FSIZE)."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[2]
SIM_CFG = ROOT / "config" / "woodberry-sim.yaml"


def sim_config(
    tmp: Path, *, duration: str = "4 s", neural: bool = False, checkpoint_interval: str = "0.4 s", **run: Any
) -> Path:
    """woodberry-sim (or -neural, its checkpoint in ``tmp``) on the wall clock at 200 ms,
    servo scenario, trend flushed often."""
    src = ROOT / "config" / ("woodberry-neural.yaml" if neural else "woodberry-sim.yaml")
    data = yaml.safe_load(src.read_text(encoding="utf-8"))
    data["sample_period"] = "200 ms"
    data["run"].update(clock="wall", duration=duration, progress=False, trend={"flush_every": "0.1 s"}, **run)
    data["drivers"]["plant"]["options"]["scenario"] = "servo"
    if neural:
        data["neural"].update(checkpoint=str(tmp / "weights.npz"), checkpoint_interval=checkpoint_interval)
    path = tmp / "cfg.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def fsize_limit(limit: int) -> Callable[[], None]:
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


class Controller:
    """``edge run CFG --out OUT`` in its own process group; stderr collected by a thread;
    ``wait_for_line`` is the readiness wait (bounded)."""

    def __init__(self, cfg: Path, out: Path, *args: str, preexec: Callable[[], None] | None = None) -> None:
        cmd = [sys.executable, "-m", "edge.cli", "--log-level", "INFO", "run", str(cfg), "--out", str(out), *args]
        self.out = out
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, preexec_fn=preexec
        )
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()

    def wait_for_line(self, text: str, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                hit = next((line for line in self.lines if text in line), None)
                if hit is not None:
                    return hit
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._reader.is_alive()):
                    raise AssertionError(f"no line with {text!r} in {timeout} s; got: {self.lines[-10:]}")
                self._cv.wait(min(left, 0.1))

    def signal(self, sig: int) -> None:
        os.kill(self.proc.pid, sig)

    def finish(self, timeout: float = 60.0) -> tuple[int, str, str]:
        """Exit code, stdout, stderr (the process is killed if it does not end in time)."""
        try:  # not communicate(): the reader thread owns stderr (the run prints little to stdout)
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
        assert self.proc.stdout is not None
        stdout = self.proc.stdout.read()
        self._reader.join(10)
        return self.proc.returncode, stdout, "\n".join(self.lines)

    def summary(self) -> dict[str, Any]:
        return dict(json.loads((self.out / "summary.json").read_text(encoding="utf-8")))

    def trend_t(self) -> list[float]:
        """The run times (s) of the rows in trend.csv."""
        rows = (self.out / "trend.csv").read_text(encoding="utf-8").splitlines()[1:]
        return [float(r.split(",", 1)[0]) * 60.0 for r in rows if r and not r.startswith("#")]


__all__ = ["Controller", "fsize_limit", "signal", "sim_config"]
