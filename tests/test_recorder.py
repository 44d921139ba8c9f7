"""Flight recorder: JSONL round trip, numpy conversion, rotation, video, robustness."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.config import RecorderConfig
from service.errors import InputError
from service.messages import (
    Command,
    CommandKind,
    Detection,
    Detections,
    EgoMotion,
    Frame,
    Telemetry,
)
from service.recorder import FlightRecorder, read_records, recording_files, to_jsonable


def config(tmp_path: Path, **overrides: object) -> RecorderConfig:
    values: dict[str, object] = {"enabled": True, "directory": str(tmp_path / "rec")}
    values.update(overrides)
    return RecorderConfig.model_validate(values)


def detections(frame_id: int) -> Detections:
    obj = Detection(
        bbox_px=(1, 2, 3, 4),
        center_px=(np.float32(2.5), np.float64(4.0)),  # type: ignore[arg-type]
        velocity_px_per_frame=(np.float32(1.25), 0.0),  # type: ignore[arg-type]
        direction_deg=0.0,
        area_blocks=np.int64(3),  # type: ignore[arg-type]
        score=float("nan"),
    )
    ego = EgoMotion("affine", np.eye(3), True, 0.9, 0.1)
    return Detections(frame_id, 10.0 + frame_id, True, (obj,), 1.5, ego, (48, 64))


def telemetry() -> Telemetry:
    return Telemetry(
        t_receive=12.5,
        valid=True,
        link_up=True,
        armed=True,
        in_air=True,
        flight_mode="MISSION",
        position_ned_m=(1.0, 2.0, -30.0),
        velocity_ned_m_s=(3.0, 0.0, 0.0),
        attitude_deg=(0.0, 0.0, 90.0),
        altitude_rel_m=30.0,
    )


def test_round_trip(tmp_path: Path) -> None:
    """Every kind of record comes back in order, with type, t and plain JSON values."""
    with FlightRecorder(config(tmp_path), clock=lambda: 99.0) as recorder:
        recorder.record("detections", detections(0))
        recorder.record("state", {"old": "CRUISE", "new": "AVOID", "cause": "threat"})
        recorder.record(
            "command", Command(CommandKind.HOLD, {"yaw_deg": np.float32(90)}, t_decided=11.0)
        )
        recorder.record("telemetry", telemetry())
    records = list(read_records(tmp_path / "rec"))
    assert [r["type"] for r in records] == ["header", "detections", "state", "command", "telemetry"]
    assert [r["t"] for r in records[1:]] == [10.0, 99.0, 11.0, 12.5]
    det = records[1]
    assert det["objects"][0]["center_px"] == [2.5, 4.0]
    assert det["objects"][0]["area_blocks"] == 3
    assert det["objects"][0]["score"] is None  # NaN is not JSON
    assert det["ego"]["matrix"] == np.eye(3).tolist()
    assert records[2]["new"] == "AVOID"
    assert records[3]["kind"] == "hold"
    assert records[3]["args"] == {"yaw_deg": 90.0}
    assert records[4]["position_ned_m"] == [1.0, 2.0, -30.0]


def test_records_are_on_disk_before_close(tmp_path: Path) -> None:
    """Lines reach the file as they are written: a crash loses at most the last one."""
    recorder = FlightRecorder(config(tmp_path))
    recorder.record("state", {"old": "A", "new": "B", "cause": "x"})
    assert recorder.path is not None
    assert [r["type"] for r in read_records(recorder.path)] == ["header", "state"]
    recorder.close()


def test_rotation_keeps_the_newest_files(tmp_path: Path) -> None:
    """Files rotate at max_bytes; only keep_files remain, holding the newest records."""
    cfg = config(tmp_path, max_bytes=1000, keep_files=3)
    with FlightRecorder(cfg) as recorder:
        for i in range(200):
            recorder.record("state", {"old": "A", "new": "B", "cause": "x", "i": i})
    files = recording_files(tmp_path / "rec")
    assert len(files) == 3
    assert all(f.stat().st_size <= 1000 for f in files)
    seen = [r["i"] for r in read_records(tmp_path / "rec") if r["type"] == "state"]
    assert seen == list(range(seen[0], 200))  # contiguous and ends with the last record
    headers = [r for r in read_records(tmp_path / "rec") if r["type"] == "header"]
    assert [h["segment"] for h in headers] == sorted(h["segment"] for h in headers)


def test_a_record_larger_than_max_bytes_gets_its_own_file(tmp_path: Path) -> None:
    """An oversized record does not loop rotation: it is written, alone."""
    with FlightRecorder(config(tmp_path, max_bytes=50, keep_files=5)) as recorder:
        recorder.record("state", {"blob": "x" * 200})
        recorder.record("state", {"blob": "y" * 200})
    blobs = [r["blob"][0] for r in read_records(tmp_path / "rec") if r["type"] == "state"]
    assert blobs == ["x", "y"]


def test_video_beside_the_jsonl(tmp_path: Path) -> None:
    """With video on, frames go to an MJPG .avi and each is noted in the JSONL."""
    with FlightRecorder(config(tmp_path, video=True), video_fps=10.0) as recorder:
        for i in range(5):
            image = np.full((48, 64, 3), 40 * i, np.uint8)
            recorder.frame(Frame(i, 1.0 + i, True, image))
    notes = [r for r in read_records(tmp_path / "rec") if r["type"] == "frame"]
    assert [(n["frame_id"], n["index"]) for n in notes] == [(i, i) for i in range(5)]
    video = tmp_path / "rec" / notes[0]["video"]
    capture = cv2.VideoCapture(str(video))
    count = 0
    while capture.read()[0]:
        count += 1
    capture.release()
    assert count == 5


def test_disabled_recorder_writes_nothing(tmp_path: Path) -> None:
    """enabled = false: no directory, no files, calls are no-ops."""
    recorder = FlightRecorder(config(tmp_path, enabled=False, video=True))
    recorder.record("state", {"old": "A", "new": "B", "cause": "x"})
    recorder.frame(Frame(0, 1.0, True, np.zeros((4, 4, 3), np.uint8)))
    recorder.close()
    assert not (tmp_path / "rec").exists()


def test_unwritable_directory_stops_recording_not_the_flight(tmp_path: Path) -> None:
    """A directory that cannot be made disables the recorder with the reason; nothing raises."""
    (tmp_path / "file").write_text("in the way")
    recorder = FlightRecorder(config(tmp_path, directory=str(tmp_path / "file" / "rec")))
    recorder.record("state", {"old": "A", "new": "B", "cause": "x"})
    assert not recorder.enabled
    assert recorder.failed is not None
    recorder.close()


def test_bad_messages_are_refused(tmp_path: Path) -> None:
    """Frames belong in the video, and 'type' / 't' are reserved."""
    with FlightRecorder(config(tmp_path)) as recorder:
        with pytest.raises(TypeError, match="frame"):
            recorder.record("frame", Frame(0, 1.0, True, np.zeros((2, 2), np.uint8)))
        with pytest.raises(ValueError, match="reserved"):
            recorder.record("state", {"type": "x"})


def test_cut_last_line_is_skipped_bad_middle_line_is_an_error(tmp_path: Path) -> None:
    """Power lost mid-write leaves a partial last line, which replay skips; other junk fails."""
    good = json.dumps({"type": "state", "t": 1.0})
    cut = tmp_path / "flight-cut.jsonl"
    cut.write_text(good + "\n" + good[:10])
    assert [r["type"] for r in read_records(cut)] == ["state"]
    bad = tmp_path / "flight-bad.jsonl"
    bad.write_text(good[:10] + "\n" + good + "\n")
    with pytest.raises(InputError, match=r"flight-bad\.jsonl:1"):
        list(read_records(bad))
    with pytest.raises(InputError, match="no such recording"):
        list(read_records(tmp_path / "missing.jsonl"))


def test_to_jsonable_types() -> None:
    """Enums, numpy scalars and arrays, tuples and non-finite floats become plain JSON."""
    value = {"k": CommandKind.GOTO, "a": np.arange(3), "b": np.bool_(True), "c": (1, float("inf"))}
    assert to_jsonable(value) == {"k": "goto", "a": [0, 1, 2], "b": True, "c": [1, None]}
    with pytest.raises(TypeError, match="cannot record"):
        to_jsonable(object())
