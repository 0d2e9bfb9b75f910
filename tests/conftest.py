"""Shared fixtures: the paper's Wood-Berry PI setup and config-file helpers."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from edge.controller import FailSafe, MultiLoopController
from edge.pid import PID, Tunings

ROOT = Path(__file__).resolve().parents[1]
MIN = 60.0


def paper_pi(dt: float = MIN, **kwargs) -> MultiLoopController:  # type: ignore[no-untyped-def]
    """Wood & Berry's multi-loop PI (Kc1 0.2, Kc2 -0.04, tauI 4.44 / 2.67 min)."""
    pids = [PID(Tunings(0.2, 4.44 * MIN), dt, **kwargs), PID(Tunings(-0.04, 2.67 * MIN), dt, **kwargs)]
    return MultiLoopController(pids, [FailSafe(), FailSafe()])


@pytest.fixture
def write_config(tmp_path: Path):  # type: ignore[no-untyped-def]
    """Write a YAML text (dedented) to a temp file and return its path."""

    def _write(text: str, name: str = "cfg.yaml") -> Path:
        path = tmp_path / name
        path.write_text(textwrap.dedent(text).lstrip("\n"), encoding="utf-8")
        return path

    return _write
