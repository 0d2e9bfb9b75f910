"""Config errors a driver finds across tags point at the tag's line, not the driver's."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from edge.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _line_of(text: str, start: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if line.startswith(start))


def test_modbus_overlap_points_at_the_tags_line(write_config: Callable[..., Path]) -> None:
    from edge.config import load_config

    text = (ROOT / "config/woodberry-modbus.yaml").read_text(encoding="utf-8")
    text = text.replace(
        "{table: input, address: 2, type: float32}, unit: mol%", "{table: input, address: 1, type: float32}, unit: mol%"
    )
    with pytest.raises(ConfigError) as info:
        load_config(write_config(text))
    msg = str(info.value)
    line = _line_of(text, "  y2:")
    assert f"cfg.yaml:{line}: tags.y2.address: tags 'y1' and 'y2' overlap on device 1 input" in msg, msg


def test_can_tag_problem_points_at_the_tags_line(write_config: Callable[..., Path]) -> None:
    from edge.config import load_config

    text = (ROOT / "config/woodberry-can.yaml").read_text(encoding="utf-8")
    text = text.replace("config/woodberry.dbc", str(ROOT / "config/woodberry.dbc"))
    text = text.replace("{message: WB_Setpoints, signal: R1}", "{message: WB_Setpoints, signal: R9}")
    with pytest.raises(ConfigError) as info:
        load_config(write_config(text))
    msg = str(info.value)
    line = _line_of(text, "  r1:")
    assert f"cfg.yaml:{line}: tags.r1.address: tag 'r1': signal 'R9' is not in message WB_Setpoints" in msg, msg


def test_tag_error_is_a_value_error_naming_every_tag() -> None:
    from drivers.base import TagError

    exc = TagError("b", "b overlaps a", more=[("c", "c overlaps b")])
    assert isinstance(exc, ValueError)
    assert exc.tag == "b"
    assert exc.problems == [("b", "b overlaps a"), ("c", "c overlaps b")]
    assert str(exc) == "b overlaps a; c overlaps b"
