"""tools.bench_wake: the flow step timed back to back, after a sleep and after a busy wait."""

from __future__ import annotations

import json

import pytest

from tools.bench_wake import MODES, main


def test_one_round_reports_each_way_of_waiting(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--frames", "4", "--rounds", "2", "--gap-ms", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["frames"], out["rounds"], out["gap_ms"]) == (4, 2, 1.0)
    assert set(out["ms"]) == set(MODES) == set(out["median_ms"])
    for mode in MODES:
        assert len(out["ms"][mode]) == 2
        assert all(ms > 0.0 for ms in out["ms"][mode])  # a real flow step took CPU time


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--frames", "2"], "--frames must be >= 3, got 2"),
        (["--gap-ms", "0"], "--gap-ms must be > 0, got 0"),
        (["--rounds", "0"], "--rounds must be >= 1, got 0"),
    ],
)
def test_bad_arguments_are_refused(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    assert message in capsys.readouterr().err
