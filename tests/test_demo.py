"""`sidestep demo`: one closed-loop encounter and its summary, and its argument checks."""

from __future__ import annotations

import json
import re

import pytest

from service.__main__ import main

pytestmark = [
    pytest.mark.timeout(150),
    # service/vision/blockflow.py divides inside np.where and warns "divide by zero" now and
    # then; under filterwarnings=error that would kill the flow stage (reported to its owner).
    pytest.mark.filterwarnings("ignore:divide by zero encountered:RuntimeWarning"),
]


def test_demo_prints_a_summary_of_the_encounter(capsys: pytest.CaptureFixture[str]) -> None:
    """The README's command flies one encounter and says what happened, with the timeline,
    the commands, the minimum separation and whether the mission completed."""
    # Speed-up 4: a quick smoke of the whole loop; the measured figures come from x1 runs.
    code = main(["demo", "--geometry", "head_on", "--speedup", "4"])
    out = capsys.readouterr().out
    assert code == 0, out
    for heading in ("What happened", "State timeline", "Commands", "Result"):
        assert heading in out
    assert re.search(r"minimum separation  \d+\.\d\d m", out)
    assert re.search(r"mission completed   (yes|no) ", out)
    assert "0 out of bounds" in out  # whatever happened, no command broke the bounds


def test_demo_json_has_the_measurements(capsys: pytest.CaptureFixture[str]) -> None:
    """--json prints the encounter's measurements as one JSON object."""
    code = main(["demo", "--geometry", "hovering", "--no-avoid", "--speedup", "4", "--json"])
    result = json.loads(capsys.readouterr().out)
    assert code == 0
    assert result["mode"] == "no-avoid"
    assert result["geometry"] == "hovering"
    assert result["intruder_appeared"] is True
    assert result["min_separation_m"] is not None
    assert result["commands_sent"] == 0  # a dry run sends nothing


@pytest.mark.parametrize(
    ("argv", "complaint"),
    [
        (["demo", "--speedup", "0"], "must be above 0"),
        (["demo", "--speedup", "fast"], "expected a number"),
        (["demo", "--geometry", "loop"], "invalid choice"),
        (["demo", "--index", "-2"], "must be 0 or more"),
    ],
)
def test_bad_arguments_are_one_clear_message(
    argv: list[str], complaint: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """A bad option exits non-zero with a message naming it, and no traceback."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert complaint in err
    assert "Traceback" not in err


def test_bad_config_file_is_reported(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    """A configuration with an unknown key is refused with its path, exit 78."""
    bad = tmp_path / "bad.toml"
    bad.write_text("[decision]\nmax_sped_m_s = 3\n", encoding="utf-8")
    assert main(["demo", "--config", str(bad)]) == 78
    err = capsys.readouterr().err
    assert "decision.max_sped_m_s" in err
    assert "Traceback" not in err
