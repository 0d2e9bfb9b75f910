"""Validate means it runs: the shipped configurations, mutated (keys dropped, lines
duplicated, values retyped or re-valued), either fail validation with located
``FILE:LINE`` messages and exit 2, or run a few samples and end. Never a traceback."""

from __future__ import annotations

import copy
import math
import re
import shutil
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import ROOT
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge.cli import main

CONFIGS = [
    "woodberry-sim.yaml",
    "woodberry-neural.yaml",
    "woodberry-modbus.yaml",
    "woodberry-opcua.yaml",
    "woodberry-can.yaml",
    "woodberry-face.yaml",  # validated only: a run would serve the face on its fixed port
]
RUNNABLE = {"woodberry-sim.yaml", "woodberry-neural.yaml"}  # in-process: run a few samples too

REPLACEMENTS = [
    None,
    True,
    0,
    -1,
    1e9,
    -1e-9,
    math.inf,
    math.nan,
    "",
    "x",
    "1 min",
    "-3 s",
    "0 s",
    "5",
    [],
    [1, 2, 3],
    {},
    {"unknown": 1},
]


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for key, value in node.items():
            out += _paths(value, (*prefix, key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            out += _paths(value, (*prefix, i))
    return out


def _parent(data: Any, path: tuple[Any, ...]) -> Any:
    for key in path[:-1]:
        data = data[key]
    return data


@st.composite
def mutated(draw: st.DrawFn) -> tuple[str, str]:
    name = draw(st.sampled_from(CONFIGS))
    text = (ROOT / "config" / name).read_text()
    kind = draw(st.sampled_from(["drop", "duplicate_line", "replace", "scale"]))
    if kind == "duplicate_line":
        lines = text.splitlines()
        i = draw(st.integers(0, len(lines) - 1))
        return name, "\n".join([*lines[: i + 1], lines[i], *lines[i + 1 :]]) + "\n"
    data = yaml.safe_load(text)
    paths = _paths(data)
    path = draw(st.sampled_from(paths))
    data = copy.deepcopy(data)
    parent = _parent(data, path)
    key = path[-1]
    if kind == "drop":
        del parent[key]
    elif kind == "replace":
        parent[key] = draw(st.sampled_from(REPLACEMENTS))
    else:
        value = parent[key]
        factor = draw(st.sampled_from([-1.0, 0.0, 1e-6, 1e6]))
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            m = re.match(r"^\s*([-+]?\d+\.?\d*)\s*(\S+)$", str(value))
            parent[key] = f"{float(m.group(1)) * factor:g} {m.group(2)}" if m else factor
        else:
            parent[key] = value * factor
    return name, yaml.safe_dump(data, sort_keys=False)


@settings(
    max_examples=80,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(case=mutated())
def test_mutated_config_is_rejected_with_a_line_or_runs(
    case: tuple[str, str], tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    name, text = case
    monkeypatch.chdir(tmp_path)  # relative paths in a mutated config (checkpoints, audit files) land here
    (tmp_path / "config").mkdir(exist_ok=True)
    shutil.copy(ROOT / "config" / "woodberry.dbc", tmp_path / "config" / "woodberry.dbc")  # the CAN config's database
    path = tmp_path / name
    path.write_text(text)
    capsys.readouterr()
    code = main(["validate", str(path)])
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    if code != 0:
        assert code == 2, err
        located = [line for line in err.splitlines() if re.match(rf"^(edge: )?(\S*{re.escape(name)})(:\d+)?: ", line)]
        assert located, f"error without file (and line): {err!r}"
        return
    if name not in RUNNABLE:
        return
    from edge.config import load_config

    period = load_config(path).sample_period
    code = main(["run", str(path), "--duration", f"{3 * period:g} s", "--out", str(tmp_path / "out"), "--no-progress"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "3 samples" in out and "Traceback" not in err
