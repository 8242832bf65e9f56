"""Powderbot's balance drivers offered as PyLabRobot `ScaleBackend`s.

PyLabRobot's `Scale` frontend (pylabrobot 0.2.2) forwards `zero`, `tare` and `read_weight` to its
backend and speaks grams; our `Scale` drivers (Sartorius SBI, Mettler MT-SICS, Fisherbrand/Ohaus)
speak milligrams and always wait for a stable reading after a tare or zero. This adapter converts
the unit and maps PyLabRobot's `timeout` keyword (the one its Mettler Toledo backend takes) onto
our waits:

- `read_weight()` / `timeout="stable"`: the next stable reading, within the adapter's `timeout_s`;
  `timeout=0`: the immediate reading, stable or not; `timeout=t`: a stable reading within `t` s,
  else the reading at that moment (as MT-SICS `SC` answers).
- `tare()` / `zero()`: issue the command and wait for the stable reading near zero, within
  `timeout_s` or the `timeout` given. Our drivers have no immediate tare, so `timeout=0` is refused.

Errors are our drivers' own (`DeviceTimeout`, `ScaleOverload`, …), naming device and port.

`serialize()` records a serial balance's settings (the lab file's `[devices.scale]` table), so
PyLabRobot's `deserialize()` rebuilds the same driver, on the real clock; a simulated balance has
no such record (it lives in a simulated lab) and is refused there with a one-line `ValueError`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Literal

from pydantic import TypeAdapter, ValidationError
from pylabrobot.scales.scale import Scale as PlrScale  # type: ignore[import-untyped]
from pylabrobot.scales.scale_backend import ScaleBackend  # type: ignore[import-untyped]

from powderbot.drivers.balances import serial_scale
from powderbot.drivers.errors import DeviceTimeout
from powderbot.drivers.protocols import Scale, ScaleReading
from powderbot.drivers.settings import BalanceSettings, FisherbrandSettings, MtSicsSettings, SartoriusSbiSettings

MG_PER_G = 1000.0
Timeout = Literal["stable"] | float


def _check_timeout(timeout: object) -> float | None:
    """Seconds to wait, or None for "stable"; PyLabRobot's own checks (TypeError, ValueError)."""
    if timeout == "stable":
        return None
    if isinstance(timeout, bool) or not isinstance(timeout, int | float):
        raise TypeError(f"timeout must be a number of seconds or 'stable', got {timeout!r}")
    if not math.isfinite(timeout) or timeout < 0:
        raise ValueError(f"timeout must be a finite number of seconds >= 0, got {timeout!r}")
    return float(timeout)


class PowderbotScaleBackend(ScaleBackend):
    """A powderbot `Scale` (mg) as a PyLabRobot `ScaleBackend` (g).

    `manage_connection`: `setup()` connects the driver and `stop()` closes it; pass False when the
    driver is already connected and owned elsewhere (e.g. by the cell's `Devices`).
    `last_reading` keeps the full reading (stability, timestamp) behind the last number returned.
    """

    def __init__(
        self, scale: Scale | Mapping[str, Any], *, timeout_s: float = 10.0, manage_connection: bool = True
    ) -> None:
        super().__init__()
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        self.scale = _scale_from_record(scale) if isinstance(scale, Mapping) else scale
        self.timeout_s = timeout_s
        self.manage_connection = manage_connection
        self.last_reading: ScaleReading | None = None

    async def setup(self) -> None:
        """Connect the driver (if this backend manages its connection)."""
        if self.manage_connection:
            await self.scale.connect()

    async def stop(self) -> None:
        """Close the driver (if this backend manages its connection)."""
        if self.manage_connection:
            await self.scale.close()

    def _settle_s(self, timeout: Timeout, what: str) -> float:
        wait_s = _check_timeout(timeout)
        if wait_s == 0:
            raise ValueError(f"{self.scale.name}: cannot {what} without waiting for a stable reading (timeout=0)")
        return self.timeout_s if wait_s is None else wait_s

    async def zero(self, timeout: Timeout = "stable") -> None:  # noqa: ASYNC109 - PyLabRobot's keyword
        """Zero the balance and wait for a stable reading near zero."""
        self.last_reading = await self.scale.zero(self._settle_s(timeout, "zero"))

    async def tare(self, timeout: Timeout = "stable") -> None:  # noqa: ASYNC109 - PyLabRobot's keyword
        """Tare the balance and wait for a stable reading near zero."""
        self.last_reading = await self.scale.tare(self._settle_s(timeout, "tare"))

    async def read_weight(self, timeout: Timeout = "stable") -> float:  # noqa: ASYNC109 - PyLabRobot's keyword
        """The weight in grams: stable by default, immediate with `timeout=0` (see module doc)."""
        wait_s = _check_timeout(timeout)
        if wait_s == 0:
            reading = await self.scale.read()
        elif wait_s is None:
            reading = await self.scale.read_stable(self.timeout_s)
        else:
            try:
                reading = await self.scale.read_stable(wait_s)
            except DeviceTimeout:
                reading = await self.scale.read()
        self.last_reading = reading
        return reading.mass_mg / MG_PER_G

    def serialize(self) -> dict[str, Any]:
        """PyLabRobot's record of the backend: enough to rebuild the driver (see the module doc)."""
        record: dict[str, Any] = {"name": self.scale.name}
        settings = getattr(self.scale, "settings", None)
        if isinstance(settings, BalanceSettings):
            record["settings"] = settings.model_dump(mode="json")
        return {
            **super().serialize(),
            "scale": record,
            "timeout_s": self.timeout_s,
            "manage_connection": self.manage_connection,
        }


_SERIAL_SETTINGS: TypeAdapter[SartoriusSbiSettings | FisherbrandSettings | MtSicsSettings] = TypeAdapter(
    SartoriusSbiSettings | FisherbrandSettings | MtSicsSettings
)


def _scale_from_record(record: Mapping[str, Any]) -> Scale:
    """The driver a `serialize()` record names; a record without settings cannot be rebuilt."""
    name = record.get("name")
    if "settings" not in record:
        raise ValueError(
            f"balance {name!r}: its record has no serial settings (a simulated balance), so it cannot be "
            "rebuilt; pass the Scale itself"
        )
    try:
        settings = _SERIAL_SETTINGS.validate_python(record["settings"])
    except ValidationError as exc:
        raise ValueError(f"balance {name!r}: bad settings in its record: {exc.errors()[0]['msg']}") from None
    return serial_scale(settings, name=str(name) if name is not None else None)


def plr_scale(
    scale: Scale,
    *,
    name: str | None = None,
    size_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
    timeout_s: float = 10.0,
    manage_connection: bool = True,
) -> PlrScale:
    """A PyLabRobot `Scale` frontend over `scale` (call its `setup()` before use)."""
    backend = PowderbotScaleBackend(scale, timeout_s=timeout_s, manage_connection=manage_connection)
    x, y, z = size_mm
    return PlrScale(name=name or scale.name, size_x=x, size_y=y, size_z=z, backend=backend)
