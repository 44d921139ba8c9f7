"""`sidestep detect`: the documented JSON lines, and clear errors for bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.__main__ import EX_CONFIG, EX_NOINPUT, main


def _moving_square_frames(n: int = 12, size: tuple[int, int] = (160, 120)) -> list[np.ndarray]:
    """A static textured background with a dark square crossing it."""
    rng = np.random.default_rng(3)
    w, h = size
    bg = cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.float32), (0, 0), 2.0)
    bg = cv2.normalize(bg, None, 40, 220, cv2.NORM_MINMAX).astype(np.uint8)
    frames = []
    for i in range(n):
        img = cv2.cvtColor(bg, cv2.COLOR_GRAY2BGR)
        x = 20 + 4 * i
        img[50:62, x : x + 12] = 10
        frames.append(img)
    return frames


@pytest.fixture
def video(tmp_path: Path) -> Path:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (160, 120))
    for f in _moving_square_frames():
        writer.write(f)
    writer.release()
    return path


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_video_gives_one_line_per_frame(video: Path, tmp_path: Path) -> None:
    """Every input frame has a line, frames without objects included, with the documented keys."""
    out = tmp_path / "out.jsonl"
    assert main(["detect", str(video), "--out", str(out)]) == 0
    recs = _records(out)
    assert [r["frame"] for r in recs] == list(range(12))
    assert recs[0]["t"] == 0.0
    assert recs[3]["t"] == pytest.approx(3 / 30.0, abs=1e-3)
    assert all(set(r) == {"frame", "t", "objects"} for r in recs)


def test_moving_square_is_reported_inside_the_frame(video: Path, tmp_path: Path) -> None:
    """The crossing square is found and confirmed, with boxes inside the frame."""
    out = tmp_path / "out.jsonl"
    assert main(["detect", str(video), "--out", str(out)]) == 0
    objects = [o for r in _records(out) for o in r["objects"]]
    confirmed = [o for o in objects if o["confirmed"]]
    assert confirmed, "the moving square was never confirmed"
    for o in objects:
        x, y, w, h = o["bbox"]
        assert x >= 0
        assert y >= 0
        assert x + w <= 160
        assert y + h <= 120
        assert set(o) == {"bbox", "center", "velocity", "track_id", "confirmed"}
    # It moves right at 4 px/frame over a static background.
    assert np.median([o["velocity"][0] for o in confirmed]) == pytest.approx(4.0, abs=1.0)


def test_image_folder_is_read_in_name_order(tmp_path: Path) -> None:
    """A folder of images becomes frames sorted by file name."""
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(_moving_square_frames(6)):
        cv2.imwrite(str(folder / f"img_{i:03d}.png"), f)
    out = tmp_path / "out.jsonl"
    assert main(["detect", str(folder), "--out", str(out), "--fps", "10"]) == 0
    recs = _records(out)
    assert len(recs) == 6
    assert recs[2]["t"] == pytest.approx(0.2)


def test_missing_input_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A path that does not exist: exit EX_NOINPUT, the path named, no output file."""
    out = tmp_path / "out.jsonl"
    assert main(["detect", str(tmp_path / "nope.mp4"), "--out", str(out)]) == EX_NOINPUT
    assert "nope.mp4: no such file" in capsys.readouterr().err
    assert not out.exists()


def test_empty_video_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A zero-byte video file is reported as unreadable."""
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    assert main(["detect", str(empty), "--out", str(tmp_path / "o.jsonl")]) == EX_NOINPUT
    assert "empty.mp4" in capsys.readouterr().err


def test_folder_without_images_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A folder with no image files says so."""
    (tmp_path / "notes.txt").write_text("no frames here")
    assert main(["detect", str(tmp_path), "--out", str(tmp_path / "o.jsonl")]) == EX_NOINPUT
    assert "no images in this folder" in capsys.readouterr().err


def test_bad_block_size_in_config_exits_78(
    video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A non-positive block size names its TOML path and value."""
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[vision.flow]\nblock_px = 0\n[vision.detect]\nk_sigma = -1\n")
    code = main(["detect", str(video), "--out", str(tmp_path / "o.jsonl"), "--config", str(cfg)])
    assert code == EX_CONFIG
    err = capsys.readouterr().err
    assert "vision.flow.block_px: 0" in err
    assert "vision.detect.k_sigma: -1" in err


def test_cli_user_error_has_no_traceback(tmp_path: Path) -> None:
    """Run as a process, a user's mistake prints one message and no traceback."""
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "service",
            "detect",
            str(tmp_path / "x.mp4"),
            "--out",
            str(tmp_path / "o.jsonl"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == EX_NOINPUT
    assert "Traceback" not in proc.stderr
