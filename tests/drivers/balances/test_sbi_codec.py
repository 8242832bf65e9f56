"""Sartorius SBI codec: vectors from the reference, then round trips and fuzzing."""

from __future__ import annotations

import re
from decimal import Decimal

import pytest
from hypothesis import given
from hypothesis import strategies as st

from powderbot.drivers.balances import sbi_codec as sbi
from powderbot.drivers.balances.mass_units import MG_PER_UNIT
from powderbot.drivers.balances.sbi_codec import SbiCommand, SbiStatus, SbiWeight
from powderbot.drivers.errors import DeviceFault, ProtocolError, ScaleOverload, ScaleUnderload


@pytest.mark.parametrize(
    ("command", "wire"),
    [
        (SbiCommand.PRINT, b"\x1bP\r\n"),
        (SbiCommand.TARE_ZERO, b"\x1bT\r\n"),
        (SbiCommand.TARE, b"\x1bU\r\n"),
        (SbiCommand.ZERO, b"\x1bV\r\n"),
        (SbiCommand.MODEL, b"\x1bx1_\r\n"),
        (SbiCommand.SERIAL, b"\x1bx2_\r\n"),
        (SbiCommand.SOFTWARE, b"\x1bx3_\r\n"),
    ],
)
def test_commands_are_esc_letters_crlf(command: SbiCommand, wire: bytes) -> None:
    assert sbi.encode(command) == wire


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        (b"N     +  123.56 g  \r\n", SbiWeight(123560.0, True, "g", "N")),  # the reference's example
        (b"N     +   123.56 g  \r\n", SbiWeight(123560.0, True, "g", "N")),  # full 22 characters
        (b"+   123.56 g  \r\n", SbiWeight(123560.0, True, "g", "")),  # 16 characters
        (b"-    0.012 g  \r\n", SbiWeight(-12.0, True, "g", "")),
        (b"+     12.5 mg \r\n", SbiWeight(12.5, True, "mg", "")),
        (b"N     +   1.2345 kg \r\n", SbiWeight(1234500.0, True, "kg", "N")),
        (b"     0.000 g  \r\n", SbiWeight(0.0, True, "g", "")),  # a blank sign is positive
        (b"N     +   123.56    \r\n", SbiWeight(123560.0, False, "", "N")),  # blank unit: unstable
        (b"?+   123.56 g  \r\n", SbiWeight(123560.0, False, "g", "")),  # `?` prefix: unstable
        (b"?     +   123.56 g  \r\n", SbiWeight(123560.0, False, "g", "")),  # `?` in the ID field
        (b"Stat     Cal.Ext.   \r\n", SbiStatus("Cal.Ext.")),
    ],
)
def test_reference_vectors(line: bytes, expected: SbiWeight | SbiStatus) -> None:
    assert sbi.parse_line(line) == expected


def test_blank_unit_is_converted_with_the_display_unit() -> None:
    assert sbi.parse_line(b"+     12.5    \r\n", default_unit="mg") == SbiWeight(12.5, False, "", "")


@pytest.mark.parametrize("line", [b"Stat         High   \r\n", b"High\r\n", b"Stat  H\r\n"])
def test_high_is_an_overload(line: bytes) -> None:
    with pytest.raises(ScaleOverload, match="overload"):
        sbi.parse_line(line)


def test_low_is_an_underload() -> None:
    with pytest.raises(ScaleUnderload, match="underload"):
        sbi.parse_line(b"Stat          Low   \r\n")


@pytest.mark.parametrize(
    ("line", "code"),
    [
        (b"Err 101\r\n", "error 101"),
        (b"Stat     ERR 101\r\n", "error 101"),
        (b"Err 02\r\n", "error 02"),
        (b"  APP.ERR\r\n", "APP.ERR"),
        (b"DIS.ERR\r\n", "DIS.ERR"),
        (b"PRT.ERR\r\n", "PRT.ERR"),
        (b"COMM.ERR\r\n", "COMM.ERR"),
        (b"SYS.ERR\r\n", "SYS.ERR"),
    ],
)
def test_error_lines_are_device_faults_naming_the_code(line: bytes, code: str) -> None:
    with pytest.raises(DeviceFault, match=code) as info:
        sbi.parse_line(line, device="scale-1")
    assert info.value.device == "scale-1"


@pytest.mark.parametrize(
    "line",
    [
        b"23.56 g  \r\n",  # cut inside the digits
        b"   +   123.56 g  \r\n",  # cut inside the ID field
        b"N     +   12x.56 g  \r\n",
        b"N     *   123.56 g  \r\n",
        b"+   123.56 ct \r\n",  # a unit we cannot turn into mg
        b"\xff\xfe+   123.56 g  \r\n",
        b"+   123.56 g\x07 \r\n",
        b"",
    ],
)
def test_malformed_lines_are_protocol_errors(line: bytes) -> None:
    with pytest.raises(ProtocolError):
        sbi.parse_line(line)


def test_format_weight_refuses_values_wider_than_the_field() -> None:
    with pytest.raises(ValueError, match="does not fit"):
        sbi.format_weight(123456789.0, unit="g", decimals=3)


@st.composite
def printed_weights(draw: st.DrawFn) -> tuple[Decimal, str, int, bool, str | None, bool]:
    decimals = draw(st.integers(0, 4))
    digits = draw(st.integers(-(10 ** (7 - decimals) - 1), 10 ** (7 - decimals) - 1))
    unit = draw(st.sampled_from(sorted(MG_PER_UNIT)))
    value = Decimal(digits).scaleb(-decimals)
    ident = draw(st.sampled_from([None, "N", "G", "T"]))
    return value, unit, decimals, draw(st.booleans()), ident, draw(st.booleans())


@given(printed_weights())
def test_round_trip_reads_back_exactly_what_was_printed(
    case: tuple[Decimal, str, int, bool, str | None, bool],
) -> None:
    value, unit, decimals, stable, ident, question_mark = case
    line = sbi.format_weight(
        value * MG_PER_UNIT[unit],
        unit=unit,
        decimals=decimals,
        stable=stable,
        ident=ident,
        question_mark=question_mark,
    )
    parsed = sbi.parse_line(line, default_unit=unit)
    assert isinstance(parsed, SbiWeight)
    assert parsed.mass_mg == float(value * MG_PER_UNIT[unit])
    assert parsed.stable is stable
    assert parsed.unit == (unit if stable else "")
    assert parsed.ident == (ident or "")


@given(st.binary(max_size=40))
def test_arbitrary_bytes_raise_only_protocol_errors_or_faults(data: bytes) -> None:
    try:
        sbi.parse_line(data)
    except (ProtocolError, DeviceFault):
        pass


@given(st.text(alphabet=" +-.0123456789gmk?NSTat", max_size=24))
def test_near_miss_text_is_either_rejected_or_a_weight_it_spells(text: str) -> None:
    try:
        parsed = sbi.parse_line(text.encode())
    except (ProtocolError, DeviceFault):
        return
    if isinstance(parsed, SbiWeight):
        number = re.findall(r"\d+\.?\d*|\.\d+", text)[-1]  # the value is the last number on the line
        assert abs(parsed.mass_mg) == float(Decimal(number) * MG_PER_UNIT[parsed.unit or "g"])


@given(printed_weights(), st.integers(3, 12))
def test_a_line_cut_inside_its_digits_is_never_read_as_a_weight(
    case: tuple[Decimal, str, int, bool, str | None, bool], cut: int
) -> None:
    value, unit, decimals, stable, ident, _ = case
    line = sbi.format_weight(
        value * MG_PER_UNIT[unit], unit=unit, decimals=decimals, stable=stable, ident=ident
    )
    digits_start = len(line) - 2 - 3 - 1 - len(f"{abs(value):.{decimals}f}")
    truncated = line[digits_start + cut - 2 :] if cut - 2 > 0 else line
    try:
        parsed = sbi.parse_line(truncated, default_unit=unit)
    except (ProtocolError, DeviceFault):
        return
    assert isinstance(parsed, SbiWeight)
    assert parsed.mass_mg == float(value * MG_PER_UNIT[unit])
