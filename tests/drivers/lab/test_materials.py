"""The powder library: the paper's seven powders, aliases, derived parameters and user files."""

from __future__ import annotations

from pathlib import Path

import pytest

from powderbot.drivers.errors import ConfigError
from powderbot.drivers.lab.materials import (
    builtin_library,
    derived_cohesion,
    library_with,
    load_materials_file,
)


def test_seven_powders_with_table_1_angles_of_repose() -> None:
    lib = builtin_library()
    assert lib.names() == ["SiO2", "sugar", "NaCl", "semolina", "NaHCO3", "pectin", "flour"]
    assert lib.get("flour").angle_of_repose_deg == 51.21
    assert lib.get("SiO2").angle_of_repose_deg == 27.69


@pytest.mark.parametrize(
    ("alias", "name"),
    [
        ("sand", "SiO2"),
        ("SALT", "NaCl"),
        ("bicarbonate", "NaHCO3"),
        ("wheat_flour", "flour"),
        ("Sugar", "sugar"),
    ],
)
def test_lookup_is_case_insensitive_with_aliases(alias: str, name: str) -> None:
    assert builtin_library().get(alias).name == name


def test_unknown_material_names_the_known_ones() -> None:
    with pytest.raises(ConfigError, match="unknown material 'unobtainium'; known materials: .*flour"):
        builtin_library().get("unobtainium")


def test_cohesion_orders_the_powders_by_flowability() -> None:
    lib = builtin_library()
    cohesions = [m.cohesion for m in lib.materials]
    assert cohesions == sorted(cohesions)
    assert derived_cohesion(20.0) == 0.0 and derived_cohesion(60.0) == 1.0
    assert lib.get("flour").flow_unit_mg > lib.get("SiO2").flow_unit_mg  # agglomerates vs grains


def test_user_file_adds_a_powder_and_may_override_derived_parameters(tmp_path: Path) -> None:
    path = tmp_path / "powders.toml"
    path.write_text(
        '[[material]]\nname = "lactose"\nangle_of_repose_deg = 42.0\nbulk_density_g_per_cm3 = 0.6\n'
        'particle_size_um = 120\ncolor = "#fafaf5"\ncohesion = 0.8\n'
    )
    lib = library_with(path)
    lactose = lib.get("LACTOSE")
    assert lactose.cohesion == 0.8 and lactose.color_rgb == (250, 250, 245)
    assert "flour" in lib.names()


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("[[material]]\nname = 'x'\n", "field 'material\\[0\\].angle_of_repose_deg'"),
        (
            "[[material]]\nname='x'\nangle_of_repose_deg=40\nbulk_density_g_per_cm3=0.5\nparticle_size_um=10\n"
            "color='white'\n",
            "sRGB hex colour",
        ),
        (
            "[[material]]\nname='x'\nangle_of_repose_deg=400\nbulk_density_g_per_cm3=0.5\nparticle_size_um=10\n"
            "color='#ffffff'\n",
            "angle_of_repose_deg",
        ),
        ("title = 'no materials'\n", "expected one or more \\[\\[material\\]\\] tables"),
        ("[[material]\n", "not valid TOML"),
    ],
)
def test_malformed_materials_file_is_a_clear_error(tmp_path: Path, body: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(ConfigError, match=message):
        load_materials_file(path)
