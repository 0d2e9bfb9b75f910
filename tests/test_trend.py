"""The streamed trend: rolling CSV files, bounded memory, read-back and the decimated plot."""

from __future__ import annotations

import csv
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from snapshots import make_snapshot

from drivers.base import Quality
from edge.trend import TrendOptions, TrendWriter, _decimate

OLD_COLUMNS = ("t_min", "r_y1", "y1", "u1", "u1_p", "u1_i", "u1_d", "u1_n", "state_y1", "q_y1", "d", "q_d", "network")


def _feed(trend: TrendWriter, n: int, start: int = 0) -> None:
    for k in range(start, start + n):
        trend.on_snapshot(make_snapshot(k, pv=(0.001 * k, -0.5), out=(math.sin(k / 50), 0.2)))


def _read(path: Path) -> list[list[str]]:
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.reader(fh))


def test_columns_values_and_read_back(tmp_path: Path) -> None:
    trend = TrendWriter(tmp_path, keep_in_memory=0)
    trend.on_snapshot(make_snapshot(0))
    trend.on_snapshot(
        make_snapshot(
            1,
            pv=(math.nan, -0.25),
            pv_quality=(Quality.BAD, Quality.GOOD),
            mode=("FAILSAFE", "AUTO"),
            failsafe_reason=("pv y1 bad", ""),
            status=("BadCommunicationError, no answer", ""),
            network="FROZEN",
        )
    )
    trend.close()
    rows = _read(tmp_path / "trend.csv")
    header = rows[0]
    for col in OLD_COLUMNS + ("failsafe_y1", "status_y1", "failsafe_y2", "status_y2", "status_d"):
        assert col in header
    assert len(rows) == 3
    line = dict(zip(header, rows[2]))
    assert line["t_min"] == "1" and line["y1"] == "nan" and line["q_y1"] == "bad"
    assert line["state_y1"] == "FAILSAFE" and line["failsafe_y1"] == "pv y1 bad"
    assert line["status_y1"] == "BadCommunicationError, no answer"  # quoted by csv, read back whole
    assert line["network"] == "FROZEN" and line["r_y1"] == "1" and line["u1_p"] == "0.05"
    data = trend.as_arrays()  # no ring: read back from the file
    assert list(data) == header
    assert data["t_min"].tolist() == [0.0, 1.0] and data["u1"].tolist() == [0.1, 0.1]
    assert math.isnan(data["y1"][1]) and list(data["q_y1"]) == ["good", "bad"]
    assert list(data["status_y1"]) == ["", "BadCommunicationError, no answer"]


def test_times_in_minutes_from_run_time(tmp_path: Path) -> None:
    trend = TrendWriter(None, keep_in_memory=10)
    for k in range(3):
        trend.on_snapshot(make_snapshot(k, period=0.1))
    assert trend.as_arrays(["t_min"])["t_min"] == pytest.approx([0.0, 0.1 / 60, 0.2 / 60])


def test_rotates_by_size_and_keeps_the_newest_files(tmp_path: Path) -> None:
    trend = TrendWriter(tmp_path, TrendOptions.model_validate({"rotate_size": "4 kB", "keep": 3}))
    _feed(trend, 400)
    trend.close()
    files = trend.files()
    assert [p.name for p in files[:-1]] == sorted(p.name for p in files[:-1])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in files)
    assert len(files) == 3 and files[-1].name == "trend.csv" and files[0].name.startswith("trend-")
    sizes = [p.stat().st_size for p in files[:-1]]
    row_bytes = len((tmp_path / "trend.csv").read_text().splitlines()[1]) + 2
    assert all(4000 <= s < 4000 + row_bytes for s in sizes)  # the file that reaches 4 kB ends there
    for p in files:
        assert _read(p)[0] == trend.columns  # every file opens with the header
    t = trend.as_arrays(["t_min"])["t_min"]
    kept = sum(len(_read(p)) - 1 for p in files)
    assert len(t) == kept < 400
    assert np.array_equal(t, np.arange(400 - kept, 400, dtype=float))  # contiguous, newest rows


def test_rotates_by_run_time(tmp_path: Path) -> None:
    trend = TrendWriter(
        tmp_path, TrendOptions.model_validate({"rotate_size": None, "rotate_every": "10 min", "keep": 100})
    )
    _feed(trend, 35)  # one sample a minute
    trend.close()
    counts = [len(_read(p)) - 1 for p in trend.files()]
    assert counts == [10, 10, 10, 5]
    assert _read(trend.files()[1])[1][0] == "10"


def test_buffered_and_flushed_by_wall_time(tmp_path: Path) -> None:
    wall = [0.0]
    trend = TrendWriter(tmp_path, TrendOptions.model_validate({"flush_every": "2 s"}), wall=lambda: wall[0])
    _feed(trend, 5)
    on_disk = _read(tmp_path / "trend.csv")
    assert len(on_disk) <= 1  # buffered: not a write per row
    wall[0] = 2.5
    _feed(trend, 1, start=5)
    assert len(_read(tmp_path / "trend.csv")) == 7  # header + 6 rows, before close
    _feed(trend, 3, start=6)
    trend.close()
    assert len(_read(tmp_path / "trend.csv")) == 10
    with pytest.raises(RuntimeError):
        _feed(trend, 1, start=9)


def test_memory_is_bounded_and_files_preferred_when_it_is_not_complete(tmp_path: Path) -> None:
    only_memory = TrendWriter(None, keep_in_memory=100)
    _feed(only_memory, 1000)
    t = only_memory.as_arrays()["t_min"]
    assert np.array_equal(t, np.arange(900, 1000, dtype=float))  # the newest 100
    assert only_memory._ring is not None and len(only_memory._ring._num) == 100

    both = TrendWriter(tmp_path, keep_in_memory=100)
    _feed(both, 1000)
    assert len(both.as_arrays(["t_min"])["t_min"]) == 1000  # the ring is partial: read from the file
    both.close()


def test_memory_copy_is_exact_and_matches_the_file(tmp_path: Path) -> None:
    trend = TrendWriter(tmp_path, keep_in_memory=5000)
    _feed(trend, 4500)  # the ring grows past its first allocation
    mem = trend.as_arrays()
    trend.close()
    files = TrendWriter(tmp_path)
    files._layout, files._rotated, files._rows = trend._layout, trend._rotated, trend._rows  # read the same files
    disk = files.as_arrays()
    assert mem["u1"].tolist() == [math.sin(k / 50) for k in range(4500)]  # full precision
    for col in trend.columns:
        if mem[col].dtype == object:
            assert list(mem[col]) == list(disk[col])
        else:
            assert np.allclose(mem[col], disk[col], rtol=1e-8, atol=0, equal_nan=True)


def test_an_earlier_runs_files_are_replaced(tmp_path: Path) -> None:
    (tmp_path / "trend-000007.csv").write_text("old\n")
    (tmp_path / "trend.csv").write_text("old\n")
    (tmp_path / "notes.csv").write_text("mine\n")
    trend = TrendWriter(tmp_path)
    _feed(trend, 2)
    trend.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.csv", "trend.csv"]
    assert len(trend.as_arrays()["t_min"]) == 2


def test_plot_is_decimated_from_the_files(tmp_path: Path) -> None:
    trend = TrendWriter(tmp_path, TrendOptions.model_validate({"rotate_size": "200 kB", "plot_points": 500}))
    _feed(trend, 30_000)
    trend.close()
    assert len(trend.files()) > 3
    trend.plot(tmp_path / "trend.png", title="long run")
    assert (tmp_path / "trend.png").stat().st_size > 10_000


def test_plot_of_an_empty_trend_says_so(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no samples"):
        TrendWriter(tmp_path).plot(tmp_path / "trend.png")


def test_decimate_across_block_boundaries() -> None:
    rng = np.random.default_rng(3)
    data = rng.normal(size=(1003, 3))
    data[5, 1] = np.nan
    data[500:520, 2] = np.nan
    cuts = [0, 4, 11, 11, 250, 251, 700, 1003]  # uneven blocks, one empty
    blocks = iter([data[a:b] for a, b in zip(cuts, cuts[1:])])
    first, lo, hi = _decimate(blocks, 7)
    starts = range(0, 1003, 7)
    assert np.array_equal(first, data[list(starts)], equal_nan=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the all-NaN runs of column 2
        want_lo = np.array([np.nanmin(data[s : s + 7], axis=0) for s in starts])
        want_hi = np.array([np.nanmax(data[s : s + 7], axis=0) for s in starts])
    assert np.isnan(want_lo[72, 2])  # a run that is all NaN stays NaN
    assert np.array_equal(lo, want_lo, equal_nan=True)
    assert np.array_equal(hi, want_hi, equal_nan=True)


def test_options() -> None:
    assert TrendOptions.model_validate({"rotate_size": "50 MB"}).rotate_size == 50_000_000
    assert TrendOptions.model_validate({"rotate_size": "1.5 KiB"}).rotate_size == 1536
    assert TrendOptions.model_validate({"rotate_size": 2048}).rotate_size == 2048
    assert TrendOptions.model_validate({"rotate_every": "1 h"}).rotate_every == 3600.0
    assert TrendOptions().keep == 10
    for bad in (
        {"rotate_size": "1000"},  # a string needs its unit
        {"rotate_size": "50 parsecs"},
        {"rotate_size": 10},  # below 1 kB: a file per row
        {"rotate_every": 600},  # a duration needs its unit
        {"keep": 0},
        {"flush_every": "0 s"},
        {"rotate": "50 MB"},  # unknown key
    ):
        with pytest.raises(ValidationError):
            TrendOptions.model_validate(bad)


def test_runtime_streams_the_trend_to_the_out_dir(tmp_path: Path) -> None:
    from conftest import ROOT

    from edge.config import load_config
    from edge.runtime import run_app

    cfg = load_config(ROOT / "config" / "woodberry-sim.yaml")
    result = run_app(cfg, scenario="servo", duration=60 * 60, out_dir=tmp_path)
    rows = _read(tmp_path / "trend.csv")
    assert len(rows) == 1 + result.samples == 61
    assert (tmp_path / "trend.png").stat().st_size > 10_000
    t = result.trend["t_min"]  # read back from the file on first access
    assert np.array_equal(t, np.arange(60, dtype=float))
    assert [float(v) for v in (r[rows[0].index("y1")] for r in rows[1:])] == pytest.approx(result.trend["y1"])
    in_memory = run_app(cfg, scenario="servo", duration=60 * 60)  # no folder: the whole run in memory
    assert len(in_memory.trend["y1"]) == 60
    assert np.allclose(in_memory.trend["y1"], result.trend["y1"], rtol=1e-8, atol=1e-12)  # the file: 9 digits
    assert float(np.max(np.abs(in_memory.trend["y1"]))) > 0.1  # the servo step moved the plant
