"""The flow benchmark's command line and output shape, on a tiny configuration (no timings)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from tools import bench_flow

METHODS = {"block", "dis_ultrafast", "dis_fast", "farneback"}
TINY = ["--seeds", "1", "--pairs", "2", "--repeats", "1", "--resolutions", "96x72"]


def _check_methods(entry: dict[str, dict[str, float]]) -> None:
    assert set(entry) == METHODS
    for result in entry.values():
        assert set(result) == {"ms", "epe"}
        assert all(isinstance(v, float) and math.isfinite(v) for v in result.values())
        assert result["ms"] > 0.0
        assert result["epe"] >= 0.0


def _middlebury(folder: Path) -> Path:
    """A stand-in for the Dimetrodon pair: a textured frame shifted by (1, 0), with a band
    of unknown ground truth."""
    folder.mkdir()
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur((rng.random((80, 120)) * 255).astype(np.uint8), (0, 0), 1.5)
    cv2.imwrite(str(folder / "frame10.png"), tex)
    cv2.imwrite(str(folder / "frame11.png"), np.roll(tex, 1, axis=1))
    flow = np.zeros((80, 120, 2), np.float32)
    flow[..., 0] = 1.0
    flow[:8] = 1e10
    cv2.writeOpticalFlow(str(folder / "flow10.flo"), flow)
    return folder


def test_json_has_exactly_the_resolution_shape(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--json prints {"resolution": {WxH: {method: {ms, epe}}}} and nothing else."""
    code = bench_flow.main(["--json", *TINY, "--middlebury", str(tmp_path / "absent")])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert set(out) == {"resolution"}
    assert set(out["resolution"]) == {"96x72"}
    _check_methods(out["resolution"]["96x72"])


def test_missing_middlebury_is_skipped_with_a_note(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Without the Middlebury folder the run still succeeds and says it skipped the pair."""
    bench_flow.main(["--json", *TINY, "--middlebury", str(tmp_path / "absent")])
    assert "no Middlebury pair" in capsys.readouterr().err


def test_middlebury_pair_is_its_own_entry(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """With the pair present, "middlebury" sits next to "resolution" with the same methods."""
    folder = _middlebury(tmp_path / "mb")
    bench_flow.main(["--json", *TINY, "--middlebury", str(folder)])
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"resolution", "middlebury"}
    _check_methods(out["middlebury"])


def test_table_names_every_method(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The default output is a table with a row per method."""
    bench_flow.main([*TINY, "--middlebury", str(tmp_path / "absent")])
    text = capsys.readouterr().out
    for name in METHODS:
        assert name in text


def test_bad_counts_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A repeat count below one is a usage error (exit code 2)."""
    assert bench_flow.main(["--repeats", "0", "--middlebury", str(tmp_path)]) == 2
    assert "must be >= 1" in capsys.readouterr().err


def test_sampling_is_bilinear_and_marks_unknown() -> None:
    """Dense fields are sampled bilinearly at the centres; an unknown neighbour gives NaN."""
    field = np.zeros((4, 4, 2), np.float32)
    field[:, :, 0] = np.arange(4, dtype=np.float32)[None, :]
    field[3, 3] = np.nan
    xs = np.array([[1.5, 2.5]], np.float32)
    ys = np.array([[0.0, 2.5]], np.float32)
    out = bench_flow.sample(field, xs, ys)
    assert out[0, 0, 0] == pytest.approx(1.5)
    assert math.isnan(float(out[0, 1, 0]))
