"""Tracking: motion-compensated association, m-of-n confirmation, ending, looming."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import pytest

from service.config import TrackConfig
from service.messages import Detection, Track
from service.vision.track import TrackerState, associate, predicted_centers, update

CFG = TrackConfig(confirm_hits=3, confirm_window=5, max_misses=3)


def _det(x: float, y: float, vx: float = 2.0, vy: float = 0.0, size: int = 16) -> Detection:
    """A detection centred on (x, y) whose residual flow is (vx, vy) px/frame."""
    half = size // 2
    return Detection(
        bbox_px=(int(x) - half, int(y) - half, size, size),
        center_px=(x, y),
        velocity_px_per_frame=(vx, vy),
        direction_deg=math.degrees(math.atan2(vy, vx)),
        area_blocks=1,
        score=2.0,
    )


def _run(
    frames: Sequence[tuple[Detection, ...]], cfg: TrackConfig = CFG, ego: np.ndarray | None = None
) -> list[tuple[Track, ...]]:
    state, out = TrackerState(), []
    for dets in frames:
        state, tracks = update(state, dets, cfg, fps=30.0, ego=ego)
        out.append(tracks)
    return out


def _moving(n: int, x0: float = 100.0, vx: float = 2.0) -> list[tuple[Detection, ...]]:
    """An object moving vx px/frame to the right, its flow saying so, seen in every frame."""
    return [(_det(x0 + vx * k, 200.0, vx),) for k in range(n)]


def test_confirmed_after_m_hits_in_n_frames() -> None:
    """A track is tentative after two hits and confirmed on the third (m = 3)."""
    out = _run(_moving(3))
    assert [t[0].confirmed for t in out] == [False, False, True]


def test_hits_with_gaps_still_confirm_within_the_window() -> None:
    """Three hits spread over four frames (one missed) confirm: m of n, not m in a row."""
    frames = _moving(4)
    frames[1] = ()
    out = _run(frames)
    assert out[-1][0].confirmed
    assert out[-1][0].hits == 3


def test_ids_are_stable_while_the_object_is_followed() -> None:
    """Two objects moving apart keep their own ids frame after frame."""
    frames = [
        (_det(100.0 + 2 * k, 100.0, 2.0), _det(400.0 - 3 * k, 300.0, -3.0)) for k in range(10)
    ]
    out = _run(frames)
    ids = [{round(t.center_px[1]): t.track_id for t in tracks} for tracks in out]
    assert all(i == ids[0] for i in ids)
    assert len(set(ids[0].values())) == 2


def test_track_ends_after_max_misses() -> None:
    """A confirmed track coasts through max_misses empty frames and is then dropped."""
    frames = _moving(5) + [()] * (CFG.max_misses + 1)
    out = _run(frames)
    assert out[4 + CFG.max_misses][0].misses == CFG.max_misses
    assert out[-1] == ()


def test_a_tentative_track_that_never_repeats_ends() -> None:
    """One stray detection leaves no track behind once it drops out of the window."""
    out = _run([(_det(50.0, 50.0),)] + [()] * CFG.confirm_window)
    assert out[-1] == ()


def test_flow_that_does_not_move_the_object_never_confirms() -> None:
    """A mismatch (its flow says 8 px/frame, it stays put against the background) stays
    tentative however often it is detected."""
    out = _run([(_det(300.0, 200.0, vx=8.0),) for _ in range(10)])
    assert all(not t.confirmed for tracks in out for t in tracks)


def test_prediction_follows_the_camera_motion() -> None:
    """Under a 20 px/frame pan an object keeps its track: the gate is centred where the
    background carried it, not where it was."""
    pan = np.array([[1.0, 0.0, 20.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # content moves -20
    frames = [(_det(500.0 - 18.0 * k, 200.0, vx=2.0),) for k in range(8)]
    out = _run(frames, TrackConfig(gate_px=8.0), ego=pan)
    assert len({t.track_id for tracks in out for t in tracks}) == 1
    assert out[-1][0].confirmed


def test_growing_object_has_a_time_to_contact() -> None:
    """An object whose size grows 3% a frame gets a time to contact of about 1/(0.03 fps)."""
    cfg = TrackConfig(growth_alpha=1.0)
    frames = []
    for k in range(20):
        size = round(16 * 1.03**k)
        frames.append((_det(320.0, 240.0, vx=0.0, size=size),))
    track = _run(frames, cfg)[-1][0]
    assert track.growth_per_frame == pytest.approx(math.log(1.03), rel=0.2)
    assert track.time_to_contact_s == pytest.approx(1.0 / (math.log(1.03) * 30.0), rel=0.2)


def test_an_object_of_constant_size_has_no_time_to_contact() -> None:
    """No looming, no time to contact."""
    track = _run(_moving(15))[-1][0]
    assert track.time_to_contact_s is None


def test_growth_comes_from_the_measured_size_not_the_blocks() -> None:
    """A detection's own size (``size_px``) drives the growth rate; its block box does not."""
    cfg = TrackConfig(growth_alpha=1.0)
    frames = []
    for k in range(20):
        det = _det(320.0, 240.0, vx=0.0, size=32)  # the blocks stay the same
        frames.append((replace(det, size_px=10.0 * 1.02**k),))
    track = _run(frames, cfg)[-1][0]
    assert track.growth_per_frame == pytest.approx(math.log(1.02), rel=0.05)


def test_a_presence_keeps_the_track_but_measures_no_size() -> None:
    """Every third frame the object is seen only by the change cue (its old and new place
    together: a box three times its size): the track keeps those hits, yet its size and growth
    rate (3% a frame) are those of the measured hits alone."""
    cfg = TrackConfig(growth_alpha=1.0)
    frames = []
    for k in range(21):
        det = replace(_det(320.0, 240.0, vx=0.0, size=32), size_px=10.0 * 1.03**k)
        if k % 3 == 2:
            det = replace(det, size_px=30.0 * 1.03**k, cue="change")
        frames.append((det,))
    out = _run(frames, cfg)
    track = out[-1][0]
    assert track.last_detection is not None
    assert track.last_detection.cue == "change"
    assert track.hits == 21
    assert track.growth_per_frame == pytest.approx(math.log(1.03), rel=0.1)
    measured = [10.0 * 1.03**k for k in range(21) if k % 3 != 2]
    assert track.size_px == pytest.approx(float(np.median(measured[-5:])))  # of the last 5


def test_a_tracks_size_is_the_median_of_its_recent_hits() -> None:
    """One bad extent (an object half hidden, a wing edge-on) does not set the track's size."""
    sizes = [12.0, 12.5, 3.0, 13.0, 12.0]
    frames = [
        (replace(det, size_px=s),) for (det,), s in zip(_moving(len(sizes)), sizes, strict=True)
    ]
    out = _run(frames)
    assert out[-1][0].size_px == pytest.approx(12.0)
    assert out[2][0].size_px == pytest.approx(12.0)  # median of 12, 12.5, 3


def test_growth_comes_from_the_span_where_the_extent_measures_one() -> None:
    """A bird's area halves as its wings beat while its span holds: the span sets the growth."""
    cfg = TrackConfig(growth_alpha=1.0)
    frames = []
    for k in range(20):
        area_size = 10.0 * 1.02**k * (0.6 if k % 2 else 1.0)  # wings up, wings level
        det = replace(_det(320.0, 240.0, vx=0.0, size=32), size_px=area_size)
        frames.append((replace(det, span_px=20.0 * 1.02**k),))
    track = _run(frames, cfg)[-1][0]
    assert track.growth_per_frame == pytest.approx(math.log(1.02), rel=0.05)


def test_sporadic_spans_leave_the_growth_to_the_sizes() -> None:
    """Fewer spans than the fit needs: the sizes, every hit's, give the growth."""
    cfg = TrackConfig(growth_alpha=1.0)
    frames = []
    for k in range(20):
        det = replace(_det(320.0, 240.0, vx=0.0, size=32), size_px=10.0 * 1.02**k)
        frames.append((replace(det, span_px=50.0 if k % 5 == 0 else 0.0),))
    track = _run(frames, cfg)[-1][0]
    assert track.growth_per_frame == pytest.approx(math.log(1.02), rel=0.05)


def test_association_wants_one_gate_per_prediction() -> None:
    """The compiled association reads one gate per prediction: fewer or more is refused, with
    the counts, before it runs."""
    predicted = np.array([[10.0, 10.0], [50.0, 50.0]])
    found = np.array([[11.0, 10.0]])
    assert associate(predicted, found, np.array([5.0, 5.0])) == {0: 0}
    for gates in (np.array([5.0]), np.array([5.0, 5.0, 5.0])):
        with pytest.raises(ValueError, match=r"2 predictions but \d gates"):
            associate(predicted, found, gates)


def test_predictions_handed_in_are_the_ones_it_would_make() -> None:
    """The perceiver hands in the predictions it focused detection on: the same tracks come
    out as when update predicts them itself, under a pan; a prediction per track or a clear
    error; and predictions elsewhere are used (the object beyond its gate is not joined)."""
    pan = np.array([[1.0, 0.0, 20.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    frames = [(_det(500.0 - 18.0 * k, 200.0, vx=2.0),) for k in range(6)]
    own, handed = TrackerState(), TrackerState()
    for dets in frames:
        own, expected = update(own, dets, CFG, ego=pan)
        handed, got = update(handed, dets, CFG, ego=pan, predicted=predicted_centers(handed, pan))
        assert got == expected
    assert got[0].confirmed
    with pytest.raises(ValueError, match="0 predicted centres for 1 tracks"):
        update(handed, frames[0], CFG, ego=pan, predicted=[])
    _, far = update(handed, frames[-1], CFG, ego=pan, predicted=[(0.0, 0.0)])
    old = {t.track_id: t for t in far}[got[0].track_id]
    assert old.misses == 1  # not joined: the detection lies beyond the gate of (0, 0)
    assert len(far) == 2  # it starts a track of its own
