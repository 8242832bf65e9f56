"""Ohaus-style codec (assumed for the Fisherbrand FPRS22): vectors, round trips, fuzzing."""

from __future__ import annotations

import re
from decimal import Decimal

import pytest
from hypothesis import given
from hypothesis import strategies as st

from powderbot.drivers.balances import ohaus_codec as ohaus
from powderbot.drivers.balances.mass_units import MG_PER_UNIT
from powderbot.drivers.balances.ohaus_codec import OhausCommand, OhausWeight
from powderbot.drivers.errors import (
    CommandRejected,
    DeviceFault,
    ProtocolError,
    ScaleOverload,
    ScaleUnderload,
)


@pytest.mark.parametrize(
    ("command", "wire"),
    [
        (OhausCommand.IMMEDIATE_PRINT, b"IP\r\n"),
        (OhausCommand.PRINT, b"P\r\n"),
        (OhausCommand.CONTINUOUS, b"CP\r\n"),
        (OhausCommand.PRINT_STABLE, b"SP\r\n"),
        (OhausCommand.PRINT_OFF, b"0P\r\n"),
        (OhausCommand.ZERO, b"Z\r\n"),
        (OhausCommand.TARE, b"T\r\n"),
        (OhausCommand.SERIAL, b"PSN\r\n"),
        (OhausCommand.VERSION, b"PV\r\n"),
    ],
)
def test_commands_are_ascii_crlf(command: OhausCommand, wire: bytes) -> None:
    assert ohaus.encode(command) == wire


def test_interval_print_is_bounded() -> None:
    assert ohaus.encode_interval_print(5) == b"5P\r\n"
    with pytest.raises(ValueError):
        ohaus.encode_interval_print(0)


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        (b"    12.345 g   \r\n", OhausWeight(12345.0, True, "g", "")),
        (b"    12.345 g  ?\r\n", OhausWeight(12345.0, False, "g", "")),
        (b"    -0.004 g   \r\n", OhausWeight(-4.0, True, "g", "")),
        (b"-     0.004 g\r\n", OhausWeight(-4.0, True, "g", "")),  # sign set apart
        (b"     125.3 mg  N\r\n", OhausWeight(125.3, True, "mg", "N")),
        (b"    12.345 g ? G\r\n", OhausWeight(12345.0, False, "g", "G")),
        (b"    12.345 g? NET\r\n", OhausWeight(12345.0, False, "g", "N")),
        (b"  0.012345 kg\r\n", OhausWeight(12345.0, True, "kg", "")),
    ],
)
def test_weight_vectors(line: bytes, expected: OhausWeight) -> None:
    assert ohaus.parse_line(line) == expected


def test_es_means_the_command_was_rejected() -> None:
    with pytest.raises(CommandRejected, match="ES"):
        ohaus.parse_line(b"ES\r\n")
    with pytest.raises(CommandRejected):
        ohaus.parse_text(b"ES\r\n")


def test_overload_and_underload_words() -> None:
    with pytest.raises(ScaleOverload):
        ohaus.parse_line(b"  -OL-\r\n")
    with pytest.raises(ScaleUnderload):
        ohaus.parse_line(b"  -UL-\r\n")


def test_text_replies_are_stripped() -> None:
    assert ohaus.parse_text(b"  B123456789 \r\n") == "B123456789"


@pytest.mark.parametrize(
    "line",
    [
        b"12.345\r\n",
        b"g\r\n",
        b"12.3.4 g\r\n",
        b"12.3 ct\r\n",
        b"12.3 g x y\r\n",
        b"\x00 12.3 g\r\n",
        b"\xb512 g\r\n",
    ],
)
def test_malformed_lines_are_protocol_errors(line: bytes) -> None:
    with pytest.raises(ProtocolError):
        ohaus.parse_line(line)


@given(
    st.integers(0, 4).flatmap(
        lambda d: st.tuples(st.just(d), st.integers(-(10 ** (8 - d)) + 1, 10 ** (8 - d) - 1))
    ),
    st.sampled_from(sorted(MG_PER_UNIT)),
    st.booleans(),
    st.sampled_from(["", "G", "N"]),
)
def test_round_trip_reads_back_exactly_what_was_printed(
    scaled: tuple[int, int], unit: str, stable: bool, mode: str
) -> None:
    decimals, digits = scaled
    value = Decimal(digits).scaleb(-decimals)
    line = ohaus.format_weight(
        value * MG_PER_UNIT[unit], unit=unit, decimals=decimals, stable=stable, mode=mode
    )
    assert ohaus.parse_line(line) == OhausWeight(float(value * MG_PER_UNIT[unit]), stable, unit, mode)


@given(st.binary(max_size=40))
def test_arbitrary_bytes_raise_only_protocol_errors_or_faults(data: bytes) -> None:
    try:
        ohaus.parse_line(data)
    except (ProtocolError, DeviceFault):
        pass


@given(st.text(alphabet=" +-.0123456789gmk?NGTE", max_size=24))
def test_near_miss_text_is_either_rejected_or_the_number_it_spells(text: str) -> None:
    try:
        parsed = ohaus.parse_line(text.encode())
    except (ProtocolError, DeviceFault):
        return
    numbers = re.findall(r"\d+\.?\d*|\.\d+", text)
    assert len(numbers) == 1
    assert abs(parsed.mass_mg) == float(Decimal(numbers[0]) * MG_PER_UNIT[parsed.unit])
