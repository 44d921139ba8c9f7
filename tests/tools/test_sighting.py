"""tools.sighting: the offline ranges of first tracking and first rating, per encounter."""

from __future__ import annotations

import json

import pytest

from tools.sighting import Sighting, main, summary


def _row(i: int, geometry: str, tracked: float, rated: float, false: int = 0) -> Sighting:
    return Sighting(i, geometry, "bird", tracked, rated, false, false)


def test_summary_takes_medians_the_smallest_and_the_never_rated() -> None:
    rows = [
        _row(0, "head_on", 30.0, 25.0),
        _row(1, "crossing_left", 20.0, 15.0, false=3),
        _row(2, "crossing_left", 10.0, 0.0),
    ]
    s = summary(rows)
    assert (s["n"], s["tracked_m"], s["rated_m"]) == (3, 20.0, 15.0)
    assert s["min_rated_m"] == 0.0
    assert s["never_rated"] == 1
    assert (s["false_track_frames"], s["false_rating_frames"]) == (3, 3)
    assert s["by_geometry"]["crossing_left"] == {"n": 2, "tracked_m": 15.0, "rated_m": 7.5}


def test_one_encounter_end_to_end(capsys: pytest.CaptureFixture[str]) -> None:
    """The first encounter (head-on) is tracked and rated far out, rated after it is tracked."""
    assert main(["--n", "1", "--workers", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    (row,) = out["configured"]["encounters"]
    assert row["geometry"] == "head_on"
    assert row["tracked_m"] >= row["rated_m"] > 20.0


def test_a_bad_count_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--n", "0"]) == 2
    assert "--n must be at least 1" in capsys.readouterr().err
