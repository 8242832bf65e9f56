"""The powder library: the paper's seven powders and user powders from TOML.

A material needs only five measured properties; everything the simulated lab needs beyond them
(cohesion, flow hysteresis, clump sizes) is derived by the documented formulas below and may be
overridden per material in the TOML file.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from powderbot.drivers.errors import ConfigError, format_validation_error


class MaterialSpec(BaseModel):
    """One `[[material]]` table of a materials file."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1)
    aliases: list[str] = []
    angle_of_repose_deg: float = Field(gt=10.0, lt=75.0)
    bulk_density_g_per_cm3: float = Field(gt=0.05, lt=5.0)
    particle_size_um: float = Field(gt=0.1, lt=5000.0)
    color: str
    # Optional overrides of the derived simulation parameters.
    cohesion: float | None = Field(default=None, ge=0.0, le=1.0)
    hysteresis_deg: float | None = Field(default=None, ge=0.0, le=30.0)
    clump_diameter_mm: float | None = Field(default=None, gt=0.0, le=10.0)
    lump_diameter_mm: float | None = Field(default=None, gt=0.0, le=20.0)
    lump_rate: float | None = Field(default=None, ge=0.0, le=20.0)
    stroke_shedding_per_mm: float = Field(default=0.0, ge=0.0, le=0.5)

    @field_validator("color")
    @classmethod
    def _hex_colour(cls, value: str) -> str:
        text = value.strip()
        if len(text) != 7 or text[0] != "#" or any(c not in "0123456789abcdefABCDEF" for c in text[1:]):
            raise ValueError(f"expected an sRGB hex colour like '#f2efe6', got {value!r}")
        return text.lower()


@dataclass(frozen=True)
class Material:
    """A powder with its measured properties and the derived simulation parameters."""

    name: str
    angle_of_repose_deg: float
    bulk_density_g_per_cm3: float
    particle_size_um: float
    color_rgb: tuple[int, int, int]
    cohesion: float
    hysteresis_deg: float
    clump_diameter_mm: float
    lump_diameter_mm: float
    lump_rate: float
    stroke_shedding_per_mm: float = 0.0
    aliases: tuple[str, ...] = field(default=())

    @property
    def density_mg_per_mm3(self) -> float:
        return self.bulk_density_g_per_cm3  # 1 g/cm³ == 1 mg/mm³

    @property
    def color_bgr(self) -> tuple[int, int, int]:
        r, g, b = self.color_rgb
        return (b, g, r)

    @property
    def flow_unit_mg(self) -> float:
        """Mass of the unit powder leaves the spoon in: a grain, or an agglomerate if larger."""
        d_mm = max(self.particle_size_um / 1000.0, self.clump_diameter_mm)
        return self.density_mg_per_mm3 * math.pi / 6.0 * d_mm**3

    @property
    def lump_mass_mg(self) -> float:
        """Mean mass of a scoop-scale lump that a cohesive powder can hang on the spoon."""
        return self.density_mg_per_mm3 * math.pi / 6.0 * self.lump_diameter_mm**3


def derived_cohesion(angle_of_repose_deg: float) -> float:
    """0 for a powder flowing like dry sand (25°), 1 at the top of USP's 'poor' class (55°)."""
    return min(1.0, max(0.0, (angle_of_repose_deg - 25.0) / 30.0))


def material_from_spec(spec: MaterialSpec) -> Material:
    """Apply the derivations (powder-physics notes):

    - cohesion c = clip((AoR − 25°) / 30°, 0, 1), USP ⟨1174⟩ classes mapped onto [0, 1];
    - start/stop hysteresis δθ = 2° + 8°·c (2–5° free-flowing, up to 10° cohesive);
    - agglomerate diameter 0.3 mm + 2.2 mm·c² (≈2 mm for flour, a grain's size for sand);
    - scoop-scale lumps of diameter 1.5 mm + 2.5 mm·c, at a rate 3·max(0, c − 0.45) per scoop;
    - no stroke-length shedding unless measured on the user's own powder (`stroke_shedding_per_mm`,
      fraction lost per mm; no built-in powder sets it: the paper's results are never a target).
    """
    c = spec.cohesion if spec.cohesion is not None else derived_cohesion(spec.angle_of_repose_deg)
    hex_rgb = spec.color.lstrip("#")
    rgb = (int(hex_rgb[0:2], 16), int(hex_rgb[2:4], 16), int(hex_rgb[4:6], 16))
    return Material(
        name=spec.name,
        aliases=tuple(spec.aliases),
        angle_of_repose_deg=spec.angle_of_repose_deg,
        bulk_density_g_per_cm3=spec.bulk_density_g_per_cm3,
        particle_size_um=spec.particle_size_um,
        color_rgb=rgb,
        cohesion=c,
        hysteresis_deg=spec.hysteresis_deg if spec.hysteresis_deg is not None else 2.0 + 8.0 * c,
        clump_diameter_mm=(
            spec.clump_diameter_mm if spec.clump_diameter_mm is not None else 0.3 + 2.2 * c * c
        ),
        lump_diameter_mm=spec.lump_diameter_mm if spec.lump_diameter_mm is not None else 1.5 + 2.5 * c,
        lump_rate=spec.lump_rate if spec.lump_rate is not None else 3.0 * max(0.0, c - 0.45),
        stroke_shedding_per_mm=spec.stroke_shedding_per_mm,
    )


# Table 1 of the paper (angle of repose); density, size and colour are typical public values
# (shared/reference/powder-physics.md), not the paper's measurements.
_BUILTIN: list[dict[str, object]] = [
    dict(
        name="SiO2",
        aliases=["sand", "silica"],
        angle_of_repose_deg=27.69,
        bulk_density_g_per_cm3=1.60,
        particle_size_um=300,
        color="#d8c9a3",
    ),
    dict(
        name="sugar",
        aliases=["sucrose"],
        angle_of_repose_deg=30.93,
        bulk_density_g_per_cm3=0.84,
        particle_size_um=550,
        color="#f4f1ea",
    ),
    dict(
        name="NaCl",
        aliases=["salt"],
        angle_of_repose_deg=35.8,
        bulk_density_g_per_cm3=1.30,
        particle_size_um=350,
        color="#eef0f2",
    ),
    dict(
        name="semolina",
        aliases=[],
        angle_of_repose_deg=40.91,
        bulk_density_g_per_cm3=0.68,
        particle_size_um=290,
        color="#e8c872",
    ),
    dict(
        name="NaHCO3",
        aliases=["bicarbonate", "baking_soda", "sodium_bicarbonate"],
        angle_of_repose_deg=43.14,
        bulk_density_g_per_cm3=0.78,
        particle_size_um=100,
        color="#f7f7f5",
    ),
    dict(
        name="pectin",
        aliases=[],
        angle_of_repose_deg=46.35,
        bulk_density_g_per_cm3=0.60,
        particle_size_um=180,
        color="#d9c48e",
    ),
    dict(
        name="flour",
        aliases=["wheat_flour"],
        angle_of_repose_deg=51.21,
        bulk_density_g_per_cm3=0.585,
        particle_size_um=45,
        color="#f2efe6",
    ),
]


class MaterialLibrary:
    """Case-insensitive lookup by name or alias."""

    def __init__(self, materials: list[Material]) -> None:
        self._by_key: dict[str, Material] = {}
        self.materials: list[Material] = []
        for material in materials:
            self.add(material)

    def add(self, material: Material) -> None:
        keys = [material.name, *material.aliases]
        self.materials = [m for m in self.materials if m.name.lower() != material.name.lower()]
        self.materials.append(material)
        for key in keys:
            self._by_key[key.lower()] = material

    def get(self, name: str) -> Material:
        try:
            return self._by_key[name.strip().lower()]
        except KeyError:
            known = ", ".join(sorted(m.name for m in self.materials))
            raise ConfigError(f"unknown material {name!r}; known materials: {known}") from None

    def names(self) -> list[str]:
        return [m.name for m in self.materials]



def builtin_library() -> MaterialLibrary:
    return MaterialLibrary([material_from_spec(MaterialSpec.model_validate(d)) for d in _BUILTIN])


def load_materials_file(path: Path) -> list[Material]:
    """Read `[[material]]` tables; errors name the file, the table and the field."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: materials file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: the materials file is a directory") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: the materials file is not UTF-8 text (binary?)") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the materials file: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    entries = data.get("material")
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{path}: expected one or more [[material]] tables")
    materials = []
    for i, entry in enumerate(entries):
        try:
            materials.append(material_from_spec(MaterialSpec.model_validate(entry)))
        except ValidationError as exc:
            raise ConfigError(format_validation_error(path, exc, prefix=f"material[{i}]")) from None
    return materials


def library_with(path: Path | None) -> MaterialLibrary:
    """The built-in library, extended (or overridden by name) with a user materials file."""
    library = builtin_library()
    if path is not None:
        seen: dict[str, str] = {}
        for material in load_materials_file(path):
            for key in (material.name, *material.aliases):
                if key.lower() in seen:
                    raise ConfigError(
                        f"{path}: material {material.name!r}: {key!r} is already {seen[key.lower()]!r} in this file"
                    )
                seen[key.lower()] = material.name
                shipped = library._by_key.get(key.lower())
                if shipped is not None and shipped.name.lower() != material.name.lower() or (
                    shipped is not None and key.lower() != material.name.lower()
                ):
                    raise ConfigError(
                        f"{path}: material {material.name!r}: {key!r} already names the shipped {shipped.name!r}; "
                        "choose another name or alias"
                    )
            library.add(material)
    return library
