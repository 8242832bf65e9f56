"""MT-SICS codec: replies from the reference, round trips and fuzzing."""

from __future__ import annotations

from decimal import Decimal

import pytest
from hypothesis import given
from hypothesis import strategies as st

from powderbot.drivers.balances import mtsics_codec as mtsics
from powderbot.drivers.balances.mass_units import MG_PER_UNIT
from powderbot.drivers.balances.mtsics_codec import SicsAck, SicsBusy, SicsCommand, SicsWeight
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
        (SicsCommand.STABLE_WEIGHT, b"S\r\n"),
        (SicsCommand.WEIGHT_NOW, b"SI\r\n"),
        (SicsCommand.WEIGHT_REPEAT, b"SIR\r\n"),
        (SicsCommand.TARE, b"T\r\n"),
        (SicsCommand.ZERO, b"Z\r\n"),
        (SicsCommand.MODEL, b"I2\r\n"),
        (SicsCommand.SERIAL, b"I4\r\n"),
    ],
)
def test_commands_are_ascii_crlf(command: SicsCommand, wire: bytes) -> None:
    assert mtsics.encode(command) == wire


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        (b"S S      12.345 g\r\n", SicsWeight(12345.0, True, "g", "S")),  # the reference's example
        (b"S S  12.345 g\r\n", SicsWeight(12345.0, True, "g", "S")),
        (b"S D      12.340 g\r\n", SicsWeight(12340.0, False, "g", "S")),
        (b"S S     -0.0012 g\r\n", SicsWeight(-1.2, True, "g", "S")),
        (b"S S    150.3 mg\r\n", SicsWeight(150.3, True, "mg", "S")),
        (b"T S    100.0000 g\r\n", SicsWeight(100000.0, True, "g", "T")),
        (b"Z A\r\n", SicsAck("Z", "")),
        (b'I2 A "XPR205 220.0000 g"\r\n', SicsAck("I2", "XPR205 220.0000 g")),
        (b'I4 A "B123456789"\r\n', SicsAck("I4", "B123456789")),
        (b"S I\r\n", SicsBusy("S")),
        (b"T I\r\n", SicsBusy("T")),
    ],
)
def test_reply_vectors(line: bytes, expected: object) -> None:
    assert mtsics.parse_reply(line) == expected


def test_s_plus_is_overload_and_s_minus_underload() -> None:
    with pytest.raises(ScaleOverload, match="overload"):
        mtsics.parse_reply(b"S +\r\n")
    with pytest.raises(ScaleUnderload, match="underload"):
        mtsics.parse_reply(b"S -\r\n")


def test_tare_out_of_range_is_a_fault() -> None:
    with pytest.raises(DeviceFault, match="T failed: upper limit"):
        mtsics.parse_reply(b"T +\r\n")


@pytest.mark.parametrize(
    ("line", "error", "word"),
    [
        (b"ES\r\n", CommandRejected, "syntax"),
        (b"ET\r\n", ProtocolError, "transmission"),
        (b"EL\r\n", CommandRejected, "logical"),
    ],
)
def test_error_replies(line: bytes, error: type[Exception], word: str) -> None:
    with pytest.raises(error, match=word):
        mtsics.parse_reply(line, device="mettler-1")


@pytest.mark.parametrize(
    "line",
    [
        b"S X 12.3 g\r\n",
        b"S S 12.3\r\n",
        b"S S 12.3 ct\r\n",
        b"hello\r\n",
        b"S + extra\r\n",
        b"\xff\r\n",
        b"",
    ],
)
def test_malformed_replies_are_protocol_errors(line: bytes) -> None:
    with pytest.raises(ProtocolError):
        mtsics.parse_reply(line)


@given(
    st.integers(0, 5).flatmap(
        lambda d: st.tuples(st.just(d), st.integers(-(10 ** (9 - d)) + 1, 10 ** (9 - d) - 1))
    ),
    st.sampled_from(sorted(MG_PER_UNIT)),
    st.booleans(),
    st.sampled_from(["S", "T"]),
)
def test_round_trip_reads_back_exactly_what_was_sent(
    scaled: tuple[int, int], unit: str, stable: bool, command: str
) -> None:
    decimals, digits = scaled
    value = Decimal(digits).scaleb(-decimals)
    line = mtsics.format_weight(
        value * MG_PER_UNIT[unit], unit=unit, decimals=decimals, stable=stable, command=command
    )
    assert mtsics.parse_reply(line) == SicsWeight(float(value * MG_PER_UNIT[unit]), stable, unit, command)


@given(st.sampled_from(["I2", "I3", "I4"]), st.text(alphabet="ABCXYZ0123456789 ./-", max_size=20))
def test_info_round_trip(command: str, text: str) -> None:
    assert mtsics.parse_reply(mtsics.format_reply(command, "A", text)) == SicsAck(command, text.strip())


@given(st.binary(max_size=40))
def test_arbitrary_bytes_raise_only_protocol_errors_or_faults(data: bytes) -> None:
    try:
        mtsics.parse_reply(data)
    except (ProtocolError, DeviceFault):
        pass


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("WXS205SDU 220.0000 g", ("WXS205SDU", 220_000.0)),
        ("XPR205 DR 81 g", ("XPR205 DR", 81_000.0)),
        ("B246813579", ("B246813579", None)),  # mt-sics-emulator's I2 (its serial number)
    ],
)
def test_i2_type_splits_model_and_capacity(text: str, expected: tuple[str, float | None]) -> None:
    assert mtsics.split_balance_type(text) == expected


def test_an_echoed_si_id_is_read_as_a_weight() -> None:
    assert mtsics.parse_reply(b"SI S     12.3400 g\r\n") == SicsWeight(12340.0, True, "g", "SI")
