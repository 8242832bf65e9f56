"""The lab file: shipped default loads; every error names the file, the field and what was expected."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from powderbot.controller.lab.config import default_lab_text, load_lab, parse_lab
from powderbot.drivers.errors import ConfigError
from powderbot.drivers.lab.geometry import CameraConfig


def test_shipped_simulated_lab_loads_with_the_papers_defaults() -> None:
    lab = load_lab()
    assert lab.is_simulated
    assert (lab.scoop.t_empty, lab.scoop.t_clumps) == (16.0, 28.0)
    assert (lab.scoop.pitch_step_deg, lab.scoop.depth_step_mm) == (5.0, 1.0)
    assert (lab.fill.tau_colour, lab.fill.samples, lab.fill.update_interval_s) == (30.0, 5, 2.0)
    assert CameraConfig().spoon_roi.as_tuple() == (175, 220, 90, 55)  # authors' code, 640×480
    assert CameraConfig().container_roi.as_tuple() == (340, 320, 50, 35)
    # The shipped lab keeps the authors' ROI sizes, placed on its rendered camera view.
    assert lab.camera.spoon_roi.as_tuple()[2:] == (90, 55) and lab.camera.container_roi.as_tuple()[2:] == (50, 35)
    assert lab.dispense.episode_length == 10 and lab.dispense.error_threshold_mg == 1.0


def _with(replacement: tuple[str, str]) -> str:
    text = default_lab_text()
    assert replacement[0] in text
    return text.replace(replacement[0], replacement[1])


def _with_roi(name: str, roi: str) -> str:
    """The shipped lab file with `name` (spoon_roi or container_roi) set to `roi`."""
    text, n = re.subn(rf"^{name} = {{[^}}]*}}", f"{name} = {roi}", default_lab_text(), flags=re.M)
    assert n == 1
    return text


def test_roi_outside_the_frame_is_rejected_naming_the_roi() -> None:
    text = _with_roi("spoon_roi", "{ x = 600, y = 220, w = 90, h = 55 }")
    with pytest.raises(
        ConfigError, match=r"my_lab.toml: field 'camera'.*spoon_roi .* outside the 640×480 frame"
    ):
        parse_lab(text, "my_lab.toml")


def test_zero_size_roi_is_rejected() -> None:
    text = _with_roi("container_roi", "{ x = 340, y = 320, w = 0, h = 35 }")
    with pytest.raises(ConfigError, match=r"field 'camera.container_roi.w'"):
        parse_lab(text, "lab.toml")


def test_unknown_key_is_an_error_not_ignored() -> None:
    text = _with(("t_empty = 16.0", "t_empty = 16.0\nt_emtpy = 12.0"))
    with pytest.raises(ConfigError, match=r"field 'scoop.t_emtpy'"):
        parse_lab(text, "lab.toml")


def test_thresholds_out_of_order_are_rejected() -> None:
    text = _with(("t_empty = 16.0", "t_empty = 30.0"))
    with pytest.raises(ConfigError, match="t_empty .* must be below t_clumps"):
        parse_lab(text, "lab.toml")


def test_unknown_driver_names_the_allowed_ones() -> None:
    text = _with(('[devices.scale]\ndriver = "sim"', '[devices.scale]\ndriver = "quantos"'))
    with pytest.raises(ConfigError, match=r"devices.scale.*sartorius-sbi"):
        parse_lab(text, "lab.toml")


def test_malformed_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        parse_lab("[scoop\nt_empty = 1", "broken.toml")
    with pytest.raises(ConfigError, match="lab file not found"):
        load_lab(tmp_path / "nope.toml")


def test_inverted_safe_zone_is_rejected() -> None:
    text = _with(("x_min_m = 0.25", "x_min_m = 0.95"))
    with pytest.raises(ConfigError, match="x_min_m .* must be below x_max_m"):
        parse_lab(text, "lab.toml")
