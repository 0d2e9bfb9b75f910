"""Storage faults: the control goes on; one clear line says what is not recorded; no traceback."""

from __future__ import annotations

from pathlib import Path

from proc_harness import Controller, fsize_limit, sim_config


def test_a_full_disk_stops_the_trend_with_one_line_and_the_control_goes_on(tmp_path: Path) -> None:
    ctl = Controller(
        sim_config(tmp_path), tmp_path / "out", preexec=fsize_limit(2000)
    )  # summary.json (~1.1 kB) fits, the trend does not
    rc, stdout, stderr = ctl.finish()
    assert rc == 0, stderr
    assert "Traceback" not in stderr, stderr
    errors = [line for line in stderr.splitlines() if "trend" in line and "File too large" in line]
    assert len(errors) == 1, stderr
    assert "trend.csv" in errors[0] and "control goes on" in errors[0]
    summary = ctl.summary()
    assert summary["samples"] == 20 and summary["failsafe_samples"] == {"top": 0, "bottom": 0}
    assert "trend incomplete" in stdout


def test_an_out_dir_that_cannot_be_created_is_one_line_before_the_run(tmp_path: Path) -> None:
    blocker = tmp_path / "afile"
    blocker.write_text("not a folder")
    ctl = Controller(sim_config(tmp_path), blocker / "out")
    rc, _, stderr = ctl.finish()
    assert rc == 1
    assert "Traceback" not in stderr, stderr
    assert "afile/out" in stderr and "Not a directory" in stderr
    assert "running:" not in stderr  # refused before any driver started
