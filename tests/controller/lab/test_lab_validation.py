"""Issue 19: the lab file is validated before any motion — every location inside the safe zone and
within reach, finite numbers, sane ranges, and a real arm never silently beside a simulated camera."""

from __future__ import annotations

import re

import pytest

from powderbot.controller.lab.config import default_lab_text, parse_lab
from powderbot.drivers.errors import ConfigError


def _edit(pattern: str, replacement: str) -> str:
    text, n = re.subn(pattern, replacement, default_lab_text(), count=1, flags=re.M)
    assert n == 1, pattern
    return text


def _error(text: str) -> str:
    with pytest.raises(ConfigError) as info:
        parse_lab(text, "my_lab.toml")
    return str(info.value)


def test_the_shipped_lab_passes() -> None:
    parse_lab(default_lab_text(), "sim_lab.toml")


def test_a_vial_outside_the_safe_zone_is_refused_naming_it() -> None:
    msg = _error(_edit(r"^vial = .*$", "vial = { x_m = 0.80, y_m = 0.18, z_m = 0.16 }"))
    assert "locations.vial" in msg and "outside the safe zone" in msg and "my_lab.toml" in msg


def test_a_scoop_start_outside_the_safe_zone_is_refused() -> None:
    msg = _error(_edit(r"^scoop_start = .*$", "scoop_start = { x_m = 0.4875, y_m = 0.00, z_m = 0.02 }"))
    assert "locations.scoop_start" in msg


def test_a_location_inside_the_zone_but_out_of_reach_is_refused() -> None:
    text = _edit(r"^x_max_m = .*$", "x_max_m = 1.50")
    text = re.sub(r"^tool_holder = .*$", "tool_holder = { x_m = 1.30, y_m = 0.25, z_m = 0.12 }", text, flags=re.M)
    msg = _error(text)
    assert "locations.tool_holder" in msg and "reach" in msg


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_a_non_finite_safe_zone_is_refused(value: str) -> None:
    msg = _error(_edit(r"^z_max_m = .*$", f"z_max_m = {value}"))
    assert "safe_zone.z_max_m" in msg


def test_a_negative_watchdog_is_refused() -> None:
    msg = _error(default_lab_text() + "\n[watchdogs]\ndispense_s = -1.0\n")
    assert "watchdogs.dispense_s" in msg


def test_a_huge_waypoint_count_is_refused_before_it_can_hang() -> None:
    msg = _error(_edit(r"^waypoints = .*$", "waypoints = 100000000"))
    assert "scoop.waypoints" in msg


@pytest.mark.parametrize("value", ["inf", "nan", "1e12"])
def test_a_non_finite_or_absurd_speedup_is_refused(value: str) -> None:
    assert "sim.speedup" in _error(_edit(r"^speedup = .*$", f"speedup = {value}"))


def test_a_transit_height_above_the_zone_is_refused() -> None:
    assert "transit_z_m" in _error(_edit(r"^transit_z_m = .*$", "transit_z_m = 0.90"))


def test_a_scoop_deeper_than_the_zone_floor_is_refused() -> None:
    assert "deepest scoop" in _error(_edit(r"^depth_max_mm = .*$", "depth_max_mm = 30.0"))


def test_a_real_arm_without_a_camera_table_is_an_error_not_a_simulated_camera() -> None:
    text = default_lab_text()
    text = text.replace('[devices.arm]\ndriver = "sim"', '[devices.arm]\ndriver = "franky"')
    start = text.index("\n[devices.camera]\n") + 1
    end = text.index("\n[sim]\n") + 1
    msg = _error(text[:start] + text[end:])
    assert "[devices.camera]" in msg and "franky" in msg
    parse_lab(text, "ok.toml")  # naming the simulated camera on purpose is allowed


def test_a_faults_table_with_a_rate_above_one_is_refused() -> None:
    assert "faults.scale_nan" in _error(default_lab_text() + "\n[faults]\nscale_nan = 1.5\n")
    lab = parse_lab(default_lab_text() + "\n[faults]\nseed = 3\nscale_glitch = 0.1\n", "f.toml")
    assert lab.faults.active and lab.faults.scale_glitch == 0.1
