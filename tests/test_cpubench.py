"""``python -m app.cpubench``: it runs on the shipped models and names every figure it measures
(the figures themselves are reports, never asserted)."""

from __future__ import annotations

from pathlib import Path

import pytest

from app import cpubench

REPO = Path(__file__).resolve().parents[1]


def test_it_reports_the_notification_path_and_every_variant(
        shared_data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cpubench.main(["--data", str(shared_data), "--manifest",
                          str(REPO / "models" / "emg-raw"), "--windows", "2"]) == 0
    out = capsys.readouterr().out
    for name in ("SampleRing.write", "MyoDriver._on_emg", "int8:", "fp32:", "baseline:"):
        assert name in out, out


def test_thread_cpu_not_wall_time_is_counted() -> None:
    """A call that only sleeps costs next to no CPU, however long it takes."""
    import time

    assert cpubench.per_call_us(lambda i: time.sleep(0.02), 3) < 20_000
