"""tools/evaluate: scoring rules and a tiny synthetic run end to end."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.config import Config
from service.messages import Detection, Detections, EgoMotion, Tracks
from service.vision.pipeline import Perception
from tools import evaluate as ev

KEYS = {"pd_frame", "pd_object", "fa_per_frame", "fps", "ms_per_frame", "frames", "by_motion"}


def _truth(box: tuple[float, float, float, float], counted: bool = True) -> ev.TruthObject:
    return ev.TruthObject("seq:1", box, counted)


def test_a_report_overlapping_the_truth_is_a_detection() -> None:
    """A reported box within the match margin of the truth counts as detected, not a false
    alarm; a report far away is a false alarm."""
    tally = ev.Tally()
    truth = (100.0, 100.0, 10.0, 10.0)
    ev.score_frame([(112.0, 100.0, 16.0, 16.0)], [_truth(truth)], tally)
    ev.score_frame([(300.0, 300.0, 16.0, 16.0)], [_truth(truth)], tally)
    assert (tally.counted, tally.detected, tally.false_alarms, tally.frames) == (2, 1, 1, 2)


def test_an_uncounted_truth_is_neither_a_hit_nor_a_miss() -> None:
    """Reporting an object that does not count (too small, too young) is not a false alarm."""
    tally = ev.Tally()
    ev.score_frame([(100.0, 100.0, 16.0, 16.0)], [_truth((100.0, 100.0, 3.0, 3.0), False)], tally)
    assert (tally.counted, tally.false_alarms) == (0, 0)


def _perceived(boxes: list[tuple[int, int, int, int]], ego_valid: bool) -> Perception:
    """A frame's perception with detections at ``boxes`` and no track."""
    ego = EgoMotion("homography", np.eye(3), ego_valid, 0.5, 0.1)
    dets = tuple(
        Detection(b, (b[0] + b[2] / 2, b[1] + b[3] / 2), (2.0, 0.0), 0.0, 1, 1.5) for b in boxes
    )
    return Perception(
        Detections(7, 0.2, True, dets, 1.0, ego, (480, 640)),
        Tracks(7, 0.2, True, (), (480, 640), ego_valid, 30.0),
        None,
    )


def test_a_missed_truth_counts_by_why() -> None:
    """An unreported counted truth that a detection of the frame covers is "unconfirmed"; one
    nothing covers is "undetected", or "no_ego" where the ego-motion was not fitted; a reported
    truth and an uncounted one count as no miss."""
    tally = ev.Tally()
    truth = (100.0, 100.0, 10.0, 10.0)
    ev.score_frame([], [_truth(truth)], tally, _perceived([(104, 98, 16, 16)], True))
    ev.score_frame([], [_truth(truth)], tally, _perceived([(300, 300, 16, 16)], True))
    ev.score_frame([], [_truth(truth)], tally, _perceived([], False))
    ev.score_frame([], [_truth(truth)], tally, _perceived([], True))
    ev.score_frame([(100.0, 100.0, 16.0, 16.0)], [_truth(truth)], tally, _perceived([], True))
    ev.score_frame([], [_truth(truth, False)], tally, _perceived([], True))
    assert tally.misses == {"unconfirmed": 1, "undetected": 2, "no_ego": 1}
    assert tally.counted - tally.detected == sum(tally.misses.values())
    both = ev.Tally()
    both.add(tally)
    both.add(tally)
    assert both.summary()["misses"] == {"unconfirmed": 2, "undetected": 4, "no_ego": 2}


def test_a_frame_without_a_label_is_not_scored() -> None:
    """A frame past the end of a clip's labels: what is reported there is unknown, neither a
    detection nor a false alarm, and the frame does not count towards false alarms a frame."""
    tally = ev.Tally()
    ev.score_frame([(300.0, 300.0, 16.0, 16.0)], None, tally)
    assert (tally.frames, tally.false_alarms, tally.unlabelled) == (0, 0, 1)
    assert tally.summary()["unlabelled_frames"] == 1


def test_a_clip_longer_than_its_labels_leaves_the_rest_unlabelled(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Six decoded frames, label rows for four (one target present, one absent row): the
    absent row is a frame without a target, the two frames past the rows have no label."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    clip = tmp_path / "V_BIRD_900.mp4"
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (64, 48))
    for k in range(6):
        writer.write(np.full((48, 64, 3), 60 + 20 * k, np.uint8))
    writer.release()
    (tmp_path / "V_BIRD_900_boxes.csv").write_text(
        "frame,present,x,y,w,h\n0,0,,,,\n1,1,11,11,8,8\n2,1,12,11,8,8\n3,0,,,,\n"
    )
    (seq,) = ev.real_sequences(tmp_path)
    truths = [f.truths for f in seq.frames]
    assert len(truths) == 6
    assert truths[0] == ()
    assert truths[3] == ()
    assert truths[1] is not None
    assert truths[1][0].bbox == (10.0, 10.0, 8.0, 8.0)
    assert truths[4] is None
    assert truths[5] is None


@pytest.fixture(scope="module")
def tiny() -> dict[str, object]:
    """Four 20-frame 320x240 synthetic sequences through the whole pipeline, with samples."""
    sequences = ev.synthetic_sequences(4, 20, 320, 240)
    return ev.evaluate(sequences, Config(), sweep=(3.0, 6.0), keep_samples=1)


def test_evaluate_reports_the_keys(tiny: dict[str, object]) -> None:
    """The JSON keys others read are there, with figures in range, per ego-motion too."""
    assert tiny.keys() >= KEYS
    assert tiny["frames"] == 80
    assert tiny["sequences"] == 4
    by_motion = tiny["by_motion"]
    assert isinstance(by_motion, dict)
    assert set(by_motion) == {"pan", "roll", "forward", "vibration"}
    for group in by_motion.values():
        assert {"pd_frame", "pd_object", "fa_per_frame", "frames"} <= group.keys()
    assert tiny["fa_per_frame"] >= 0.0  # type: ignore[operator]
    assert tiny["ms_per_frame"] > 0.0  # type: ignore[operator]


def test_evaluate_breaks_down_by_sequence(tiny: dict[str, object]) -> None:
    """Every sequence has its own row, and the rows add up to the total; every counted frame
    not detected is a miss of one kind."""
    rows = tiny["by_sequence"]
    assert isinstance(rows, dict)
    assert len(rows) == 4
    assert sum(r["frames"] for r in rows.values()) == tiny["frames"]
    assert sum(r["false_alarms"] for r in rows.values()) == tiny["false_alarms"]
    for r in [*rows.values(), tiny]:
        assert set(r["misses"]) == set(ev.MISS_KINDS)
        assert sum(r["misses"].values()) == r["counted"] - round(
            (r["pd_frame"] or 0.0) * r["counted"]
        )


def test_evaluate_sweeps_k(tiny: dict[str, object]) -> None:
    """The ROC has one point per K with the same keys as the totals."""
    roc = tiny["roc"]
    assert isinstance(roc, list)
    assert [r["k_sigma"] for r in roc] == [3.0, 6.0]
    assert all({"pd_frame", "fa_per_frame"} <= r.keys() for r in roc)


def test_plots_are_written(tiny: dict[str, object], tmp_path: Path) -> None:
    """The ROC and annotated sample frames land as PNGs."""
    written = ev.write_plots(tiny, tmp_path, "synthetic")
    names = [p.name for p in written]
    assert "roc_synthetic.png" in names
    assert any(n.startswith("synthetic_") for n in names)
    assert all(p.stat().st_size > 0 for p in written)


def test_frames_are_rendered_ahead_in_batches_in_their_order() -> None:
    """The timed steps run over frames already rendered: taking the first frame renders a
    whole batch, the next batch only when the first is used up; every frame comes once, in
    order, the last batch short."""
    pulled: list[int] = []

    def source() -> Iterator[int]:
        for i in range(7):
            pulled.append(i)
            yield i

    ahead = ev.rendered_ahead(source(), 3)
    assert next(ahead) == 0
    assert pulled == [0, 1, 2]
    assert [next(ahead), next(ahead)] == [1, 2]
    assert pulled == [0, 1, 2]
    assert next(ahead) == 3
    assert pulled == [0, 1, 2, 3, 4, 5]
    assert list(ahead) == [4, 5, 6]
    with pytest.raises(ValueError, match="n must be at least 1"):
        next(ev.rendered_ahead(source(), 0))


def test_the_cli_prints_json(capsys: pytest.CaptureFixture[str]) -> None:
    """`python -m tools.evaluate --json` on a small suite exits 0 with the keys."""
    import json

    code = ev.main(
        ["--json", "--sequences", "4", "--frames", "6", "--width", "160", "--height", "120"]
    )
    assert code == 0
    assert json.loads(capsys.readouterr().out).keys() >= KEYS


def test_a_tracks_presence_in_the_difference_keeps_slow_objects_over_ground_reported() -> None:
    """The suite's pan over ground (three objects over the texture, whose blocks' flow partly
    follows the ground): with the presence cue (the default) the confirmed tracks are reported
    in a tenth more of the counted frames than without it (measured: 298 against 241 of 339),
    at the cost of at most one false alarm more (3 against 2); the cue's own hits (cue
    "change") are among what is reported."""
    (seq,) = [
        s for s in ev.synthetic_sequences(24, 120, 640, 480) if s.name.endswith("12-pan-ground")
    ]
    on = Config().vision
    assert on.detect.presence_ratio > 0
    off = on.model_copy(update={"detect": on.detect.model_copy(update={"presence_ratio": 0.0})})
    result = ev.run_sequence(seq, on, variants=[off])  # the flow step is the same either way
    with_cue, (without,) = result.tally, result.variants
    assert with_cue.counted == without.counted > 200
    assert with_cue.detected >= without.detected + 0.1 * with_cue.counted
    assert with_cue.false_alarms <= without.false_alarms + 1
    assert with_cue.cues["change"] > 0
    assert without.cues["change"] == 0
