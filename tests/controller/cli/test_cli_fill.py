"""`powderbot fill IMAGE` on PNGs written by the tests."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from powderbot.controller.cli import fill
from powderbot.controller.cli.exit_codes import EXIT_USAGE
from powderbot.controller.cli.main import COMMANDS, main
from powderbot.controller.lab.config import default_lab_text

POWDER_BGR = (123, 153, 197)
BACKGROUND_BGR = (40, 30, 20)


@pytest.fixture
def lab_file(tmp_path: Path) -> Path:
    """The shipped lab file with the authors' ROIs, so the drawn frame below matches it."""
    text = default_lab_text()
    text = re.sub(r"^spoon_roi = {[^}]*}", "spoon_roi = { x = 175, y = 220, w = 90, h = 55 }", text, flags=re.M)
    text = re.sub(r"^container_roi = {[^}]*}", "container_roi = { x = 340, y = 320, w = 50, h = 35 }", text, flags=re.M)
    path = tmp_path / "lab.toml"
    path.write_text(text)
    return path


@pytest.fixture
def frame_png(tmp_path: Path) -> Path:
    """A frame for the authors' ROIs (spoon 175,220,90,55; container 340,320,50,35) with a 20 % fill."""
    image = np.full((480, 640, 3), BACKGROUND_BGR, np.uint8)
    image[320:355, 340:390] = POWDER_BGR
    image[220:231, 175:265] = POWDER_BGR  # 11 rows × 90 = 990 px of 4950
    path = tmp_path / "frame.png"
    assert cv2.imwrite(str(path), image)
    return path


def test_fill_is_registered() -> None:
    assert fill in COMMANDS


def test_prints_p_fill_with_the_lab_rois(frame_png: Path, lab_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fill", str(frame_png), "--lab", str(lab_file)]) == 0
    out = capsys.readouterr().out
    assert "P_fill = 20.00 %" in out
    assert "[175, 220, 90, 55]" in out


def test_json_report(frame_png: Path, lab_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fill", str(frame_png), "--lab", str(lab_file), "--json", "--tau", "25"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["p_fill"] == pytest.approx(20.0)
    assert report["spoon_roi"] == [175, 220, 90, 55]
    assert report["container_roi"] == [340, 320, 50, 35]
    assert report["tau"] == 25.0
    assert report["low_confidence"] is False


def test_rois_from_the_command_line(frame_png: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["fill", str(frame_png), "--json", "--spoon-roi", "175,220,90,11", "--container-roi", "0,0,5,5"]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    # C_ref is now the background colour, and this spoon ROI holds only the 11 powder rows.
    assert report["spoon_roi"] == [175, 220, 90, 11]
    assert report["p_fill"] == 0.0


def test_overlay_marks_rois_mask_and_component(
    frame_png: Path, lab_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    overlay = tmp_path / "overlay.png"
    assert main(["fill", str(frame_png), "--lab", str(lab_file), "--overlay", str(overlay)]) == 0
    image = cv2.imread(str(overlay))
    original = cv2.imread(str(frame_png))
    assert image is not None and original is not None
    assert image.shape == original.shape
    assert not np.array_equal(image[225, 200], original[225, 200])  # the component is tinted
    assert np.array_equal(image[250, 200], original[250, 200])  # bare spoon is left alone
    assert np.array_equal(image[219, 200], (0, 200, 0))  # spoon ROI outline above its top row


def test_unreadable_image_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bogus = tmp_path / "not-an-image.png"
    bogus.write_text("hello")
    assert main(["fill", str(bogus)]) == EXIT_USAGE
    assert "not an image" in capsys.readouterr().err


def test_missing_image_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fill", str(tmp_path / "nope.png")]) == EXIT_USAGE
    assert "image not found" in capsys.readouterr().err


def test_malformed_roi_is_a_usage_error(frame_png: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fill", str(frame_png), "--spoon-roi", "1,2,3"]) == EXIT_USAGE
    assert "--spoon-roi" in capsys.readouterr().err


def test_roi_outside_the_image_is_a_usage_error_naming_it(frame_png: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fill", str(frame_png), "--container-roi", "600,450,50,35"]) == EXIT_USAGE
    assert "container_roi" in capsys.readouterr().err
