"""tools.escape_model: the kinematic comparison of escapes behind ``decision.vertical_m_s``."""

from __future__ import annotations

import json

import pytest

from service.config import DecisionConfig
from service.sim.px4.kinematics import KinematicLimits
from tools import escape_model
from tools.escape_model import closest_approach_m, model

CFG = DecisionConfig()


def test_flying_on_meets_the_intruder() -> None:
    """The geometry is a collision course: without an escape the closest approach is ~0."""
    for intruder in escape_model.GEOMETRIES.values():
        miss = closest_approach_m(
            None,
            intruder_m_s=intruder,
            range_m=13.0,
            speed_m_s=4.6,
            latency_s=0.15,
            limits=KinematicLimits(),
        )
        assert miss < 0.1


def test_the_diagonal_sidestep_beats_the_others_against_what_comes_at_us() -> None:
    """Head-on, crossing and from above, the diagonal sidestep (the machine's) opens the most;
    straight away from an object above (straight down) the least of the sidesteps."""
    table = model([13.0, 16.0], speed_m_s=4.6, latency_s=0.15, cfg=CFG)
    for name in ("head_on", "crossing_left", "crossing_right", "descending"):
        for row in table[name].values():
            assert row["diagonal"] > row["level"] >= row["away"]
            assert row["diagonal"] > row["hold"]
    assert table["head_on"]["16"]["diagonal"] - table["head_on"]["16"]["level"] > 1.0
    assert table["descending"]["16"]["diagonal"] > 2.0 * table["descending"]["16"]["away"]


def test_no_vertical_part_makes_the_diagonal_level() -> None:
    """With vertical_m_s = 0 the machine's sidestep is the level one."""
    cfg = DecisionConfig(vertical_m_s=0.0)
    row = model([13.0], speed_m_s=4.6, latency_s=0.15, cfg=cfg)["head_on"]["13"]
    assert row["diagonal"] == pytest.approx(row["level"])


def test_json_output(capsys: pytest.CaptureFixture[str]) -> None:
    """--json: every geometry, every escape."""
    assert escape_model.main(["--json", "--ranges", "12"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["closest_approach_m"]) == set(escape_model.GEOMETRIES)
    escapes = {"fly_on", "hold", "away", "level", "diagonal"}
    assert set(out["closest_approach_m"]["head_on"]["12"]) == escapes


def test_bad_ranges_are_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    """A range that is no number: exit 2 naming --ranges."""
    with pytest.raises(SystemExit) as exc:
        escape_model.main(["--ranges", "ten"])
    assert exc.value.code == 2
    assert "--ranges" in capsys.readouterr().err
