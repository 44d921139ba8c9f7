"""Fig. 3 drawing: red box per object, green centre, id and state text."""

from __future__ import annotations

import numpy as np
import pytest

from service.annotate import annotate
from service.messages import Detection, Track


def track(confirmed: bool = True) -> Track:
    return Track(
        track_id=12,
        bbox_px=(20, 30, 40, 20),
        center_px=(40.0, 40.0),
        velocity_px_per_frame=(1.0, 0.0),
        confirmed=confirmed,
        age_frames=4,
        hits=4,
        misses=0,
        growth_per_frame=0.0,
        time_to_contact_s=None,
        last_detection=None,
    )


def detection() -> Detection:
    return Detection(
        bbox_px=(20, 30, 40, 20),
        center_px=(40.0, 40.0),
        velocity_px_per_frame=(3.0, 4.0),
        direction_deg=53.1,
        area_blocks=4,
        score=2.0,
    )


def test_box_and_centre_are_drawn() -> None:
    """A red rectangle on the bbox edge and a green dot at the centre; the input is untouched."""
    image = np.zeros((120, 160, 3), np.uint8)
    out = annotate(image, [track()], "AVOID")
    assert out.shape == image.shape
    assert out.dtype == np.uint8
    assert tuple(out[30, 35]) == (0, 0, 255)  # top edge: BGR red
    assert tuple(out[40, 40]) == (0, 255, 0)  # centre: green
    assert not image.any()  # drawn on a copy
    assert out[:20, :80].any()  # the state text in the corner


def test_grey_input_and_detections() -> None:
    """A grey frame comes back BGR; detections (no track id) are drawn too."""
    image = np.full((120, 160), 50, np.uint8)
    out = annotate(image, [detection()])
    assert out.shape == (120, 160, 3)
    assert tuple(out[30, 35]) == (0, 0, 255)


def test_no_objects_no_state_is_a_plain_copy() -> None:
    """Nothing to draw: the same pixels, in BGR."""
    image = np.random.default_rng(0).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    assert np.array_equal(annotate(image, []), image)


def test_bad_shape_is_rejected() -> None:
    """A 4-channel or 1-D array is not a frame."""
    with pytest.raises(ValueError, match="expected an"):
        annotate(np.zeros((10, 10, 4), np.uint8), [])
