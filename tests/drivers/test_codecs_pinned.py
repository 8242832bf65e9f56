"""The balance and gripper codecs, pinned as behaviour (issue 22): every refused line is refused with the error
type the driver acts on, the device's name (so a lab with two balances says which) and the bytes
that were wrong; status and fault lines are told apart from weights at their exact spellings."""

from __future__ import annotations

from typing import Any

import pytest

from powderbot.drivers.balances import mtsics_codec, ohaus_codec, sbi_codec
from powderbot.drivers.errors import (
    CommandRejected,
    DeviceFault,
    ProtocolError,
    ScaleOverload,
    ScaleUnderload,
)
from powderbot.drivers.robotiq.modbus_codec import (
    FaultSeverity,
    RobotiqStatus,
    classify_fault,
    decode_status,
    describe_fault,
    encode_status,
    pack_command,
)

DEVICE = "balance-7"


def _refused(parse: object, line: bytes, error: type[Exception], *quoted: str) -> str:
    with pytest.raises(error) as info:
        parse(line, device=DEVICE)  # type: ignore[operator]
    assert type(info.value) is error  # the exact class: the driver treats overload and a fault apart
    message = str(info.value)
    assert message.startswith(f"{DEVICE}: "), message
    assert getattr(info.value, "device", None) == DEVICE
    for text in quoted:
        assert text in message, message
    return message


# --- Sartorius SBI ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("line", "error", "quoted"),
    [
        (b"N     +    1.234 g  \xff\r\n", ProtocolError, ("non-ASCII", r"\xff")),
        (b"N     +    1.2\x0734 g  \r\n", ProtocolError, ("control characters", r"\x07")),
        (b"N     +    1.2\x7f34 g  \r\n", ProtocolError, ("control characters", r"\x7f")),  # DEL is not text
        (b"+ 1.234 g\r\n", ProtocolError, ("11-byte line", "neither a 16- nor a 22-character line")),
        (b"N#    +    1.234 g  \r\n", ProtocolError, ("bad ID field 'N#    '",)),
        (b"N     +    1.2x4 g  \r\n", ProtocolError, ("malformed weight field", "1.2x4")),
        (b"N     +    1.234 ct \r\n", ProtocolError, ("unit 'ct'",)),
        (b"Stat       app.err   \r\n", DeviceFault, ("balance reports APP.ERR", "app.err")),
        (b"Err 12\r\n", DeviceFault, ("balance reports error 12", "Err 12")),
        (b"Stat         High   \r\n", ScaleOverload, ("overload", "High")),
        (b"High\r\n", ScaleOverload, ("overload",)),
        (b"Stat          Low   \r\n", ScaleUnderload, ("underload", "Low")),
        (b"low\r\n", ScaleUnderload, ("underload",)),
        (b"Stat L\r\n", ScaleUnderload, ("underload",)),
        (b"Stat H\r\n", ScaleOverload, ("overload",)),
    ],
)
def test_sbi_refuses_each_bad_or_fault_line_naming_the_device_and_the_line(
    line: bytes, error: type[Exception], quoted: tuple[str, ...]
) -> None:
    _refused(sbi_codec.parse_line, line, error, *quoted)


def test_sbi_status_lines_are_returned_and_the_tilde_and_spacing_of_a_weight_kept() -> None:
    assert sbi_codec.parse_line(b"Stat    Cal.Ext.   \r\n") == sbi_codec.SbiStatus("Cal.Ext.")
    # the words of a status are rejoined by one space
    assert sbi_codec.parse_line(b"Stat   Cal.   Ext.\r\n") == sbi_codec.SbiStatus("Cal. Ext.")
    weight = sbi_codec.parse_line(b"?N     +    1.234    \r\n", default_unit="g")
    assert isinstance(weight, sbi_codec.SbiWeight) and not weight.stable and weight.mass_mg == pytest.approx(1234.0)
    stable = sbi_codec.parse_line(b"N     -    0.012 g  \r\n")
    assert stable == sbi_codec.SbiWeight(-12.0, stable=True, unit="g", ident="N")
    assert sbi_codec.parse_line(b"G     +    1.000 g  ") == sbi_codec.SbiWeight(1000.0, True, "g", "G")  # no CR LF
    assert sbi_codec.encode(sbi_codec.SbiCommand.PRINT) == b"\x1bP\r\n"


def test_sbi_a_questioned_line_that_is_not_a_weight_after_the_mark_is_still_named() -> None:
    _refused(sbi_codec.parse_line, b"?garbage\r\n", ProtocolError, "neither a 16- nor a 22-character line")


def test_sbi_free_text_replies_are_stripped_and_fault_lines_in_them_raise() -> None:
    assert sbi_codec.parse_text(b"  ENTRIS224I-1S  \r\n") == "ENTRIS224I-1S"
    _refused(sbi_codec.parse_text, b"SYS.ERR\r\n", DeviceFault, "SYS.ERR")
    _refused(sbi_codec.parse_text, b"\xfe\r\n", ProtocolError, "non-ASCII")



def test_sbi_lines_as_the_emulator_prints_them() -> None:
    assert sbi_codec.format_weight(1234.0) == b"N     +    1.234 g  \r\n"  # defaults: g, 3 decimals, stable, ID N
    assert sbi_codec.format_weight(12.0, stable=False, question_mark=True) == b"?N     +    0.012    \r\n"
    assert sbi_codec.format_weight(12.0, stable=False) == b"N     +    0.012    \r\n"
    assert sbi_codec.format_weight(12.0, question_mark=True) == b"N     +    0.012 g  \r\n"  # only unstable lines
    assert sbi_codec.format_weight(0.0)[6:7] == b"+" and sbi_codec.format_weight(-12.0)[6:7] == b"-"
    assert sbi_codec.format_weight(9999999.0) == b"N     + 9999.999 g  \r\n"  # exactly the 8-character field
    with pytest.raises(ValueError, match="does not fit the 8-character SBI value field"):
        sbi_codec.format_weight(10000000.0)
    assert sbi_codec.format_status("High") == b"Stat         High   \r\n"
    with pytest.raises(ScaleOverload):
        sbi_codec.parse_line(sbi_codec.format_status("High"))


def test_sbi_an_unstable_line_needs_a_mass_unit_to_fall_back_on() -> None:
    with pytest.raises(ValueError, match="default_unit must be mg, g or kg, got 'lb'"):
        sbi_codec.parse_line(b"N     +    0.012    \r\n", default_unit="lb")
    assert sbi_codec.parse_line(b"N     +    12.00    \r\n", default_unit="mg").mass_mg == pytest.approx(12.0)  # type: ignore[union-attr]

# --- Mettler Toledo MT-SICS ------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("line", "error", "quoted"),
    [
        (b"S S      1.2345 g\xb5\r\n", ProtocolError, ("non-ASCII",)),
        (b"S S   1.23\x0045 g\r\n", ProtocolError, ("control characters",)),
        (b"S S   1.23\x7f45 g\r\n", ProtocolError, ("control characters",)),
        (b"ES\r\n", CommandRejected, ("ES (syntax error",)),
        (b"ET\r\n", ProtocolError, ("ET (transmission error",)),
        (b"EL\r\n", CommandRejected, ("EL (logical error",)),
        (b"S S      1.2345 ct\r\n", ProtocolError, ("unit 'ct'",)),
        (b"hello there\r\n", ProtocolError, ("not an MT-SICS reply", "hello there")),
        (b"T L\r\n", CommandRejected, ("T rejected (L:",)),
        (b"S + extra\r\n", ProtocolError, ("unexpected text after S +", "extra")),
        (b"S +\r\n", ScaleOverload, ("overload: load above capacity (S +)",)),
        (b"SI -\r\n", ScaleUnderload, ("underload: load below zero range (SI -)",)),
        (b"T +\r\n", DeviceFault, ("T failed: upper limit",)),
        (b"Z -\r\n", DeviceFault, ("Z failed: lower limit",)),
    ],
)
def test_mtsics_refuses_each_bad_or_fault_reply_naming_the_device(
    line: bytes, error: type[Exception], quoted: tuple[str, ...]
) -> None:
    _refused(mtsics_codec.parse_reply, line, error, *quoted)


def test_mtsics_weights_acks_and_busy_replies() -> None:
    assert mtsics_codec.parse_reply(b"S S      1.2345 g\r\n") == mtsics_codec.SicsWeight(1234.5, True, "g", "S")
    assert mtsics_codec.parse_reply(b"SI D     -0.0012 g\r\n") == mtsics_codec.SicsWeight(-1.2, False, "g", "SI")
    assert mtsics_codec.parse_reply(b'I4 A "B123456789"\r\n') == mtsics_codec.SicsAck("I4", "B123456789")
    assert mtsics_codec.parse_reply(b"Z A\r\n") == mtsics_codec.SicsAck("Z", "")
    assert mtsics_codec.parse_reply(b"S I\r\n") == mtsics_codec.SicsBusy("S")
    assert mtsics_codec.split_balance_type("XPR226CDU 220.0 g") == ("XPR226CDU", 220000.0)
    assert mtsics_codec.split_balance_type(" WXS ") == ("WXS", None)


# --- Ohaus-style (Fisherbrand) ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("line", "error", "quoted"),
    [
        (b"   1.234 g \xe9\r\n", ProtocolError, ("non-ASCII",)),
        (b"   1.2\x0834 g  \r\n", ProtocolError, ("control characters",)),
        (b"   1.2\x7f34 g  \r\n", ProtocolError, ("control characters",)),
        (b"ES\r\n", CommandRejected, ("ES (invalid command)",)),
        (b" -OL-\r\n", ScaleOverload, ("overload", "-OL-")),
        (b"overload\r\n", ScaleOverload, ("overload",)),
        (b"UL\r\n", ScaleUnderload, ("underload", "UL")),
        (b"   1.2.34 g  \r\n", ProtocolError, ("not a weight line", "1.2.34")),
        (b"   1.234 g extra words\r\n", ProtocolError, ("not a weight line",)),
        (b"   1.234 ct  \r\n", ProtocolError, ("unit 'ct'",)),
    ],
)
def test_ohaus_refuses_each_bad_or_fault_line_naming_the_device(
    line: bytes, error: type[Exception], quoted: tuple[str, ...]
) -> None:
    _refused(ohaus_codec.parse_line, line, error, *quoted)


def test_ohaus_weights_with_a_detached_sign_a_mode_and_the_unstable_mark() -> None:
    assert ohaus_codec.parse_line(b"   1.234 g   N\r\n") == ohaus_codec.OhausWeight(1234.0, True, "g", "N")
    assert ohaus_codec.parse_line(b"-  1.234 g ?\r\n") == ohaus_codec.OhausWeight(-1234.0, False, "g", "")
    assert ohaus_codec.parse_line(b"  12.5 mg? GROSS\r\n") == ohaus_codec.OhausWeight(12.5, False, "mg", "G")
    assert ohaus_codec.parse_text(b" PV 1.20 \r\n") == "PV 1.20"
    _refused(ohaus_codec.parse_text, b"ES\r\n", CommandRejected, "ES")
    assert ohaus_codec.encode_interval_print(1).startswith(b"1P") and ohaus_codec.encode_interval_print(3600)
    for bad in (0, 3601):
        with pytest.raises(ValueError, match=f"1…3600 s, got {bad}"):
            ohaus_codec.encode_interval_print(bad)


# --- Robotiq 2F-85 registers -----------------------------------------------------------------------
def test_robotiq_each_action_bit_alone_and_the_defaults() -> None:
    assert pack_command(activate=False) == [0x0000, 0, 0xFFFF]  # defaults: position 0, full speed and force
    assert pack_command(activate=True) == [0x0100, 0, 0xFFFF]
    assert pack_command(activate=False, go_to=True)[0] == 0x0800
    assert pack_command(activate=False, auto_release=True)[0] == 0x1000
    assert pack_command(activate=False, release_open=True)[0] == 0x2000
    assert pack_command(activate=True, go_to=True, auto_release=True, release_open=True)[0] == 0x3900
    assert pack_command(activate=True, go_to=True, position=200, speed=0x12, force=0x34) == [0x0900, 200, 0x1234]


@pytest.mark.parametrize("field", ["position", "speed", "force"])
def test_robotiq_a_byte_outside_0_to_255_is_refused_by_name(field: str) -> None:
    def pack(value: int) -> list[int]:
        byte: dict[str, Any] = {field: value}
        return pack_command(activate=True, **byte)

    pack(255)
    pack(0)
    with pytest.raises(ValueError, match=f"^{field} must be 0..255, got 256$"):
        pack(256)
    with pytest.raises(ValueError, match=f"^{field} must be 0..255, got -1$"):
        pack(-1)


def test_robotiq_status_bits_decode_one_by_one_and_round_trip() -> None:
    assert decode_status([0x0100, 0, 0]).g_act and not decode_status([0x0800, 0, 0]).g_act
    assert decode_status([0x0800, 0, 0]).g_gto and not decode_status([0x0100, 0, 0]).g_gto
    full = decode_status([0xFFFF, 0xFFFF, 0xFFFF])  # 0xFFFF is a valid register value
    fields = (full.g_sta, full.g_obj, full.g_flt, full.k_flt, full.g_pr, full.g_po, full.g_cu)
    assert fields == (3, 3, 15, 15, 255, 255, 255)
    for status in (
        RobotiqStatus(True, False, 3, 2, 0, 0, 10, 20, 30),
        RobotiqStatus(False, True, 1, 0, 0x0A, 3, 0, 255, 1),
        RobotiqStatus(False, False, 0, 0, 0, 0, 0, 0, 0),
    ):
        assert decode_status(encode_status(status)) == status
    assert encode_status(RobotiqStatus(False, True, 0, 0, 0, 0, 0, 0, 0))[0] == 0x0800
    assert encode_status(RobotiqStatus(True, False, 0, 0, 0, 0, 0, 0, 0))[0] == 0x0100


@pytest.mark.parametrize("registers", [[0, 0], [0, 0, 0, 0], [0x10000, 0, 0], [0, -1, 0]])
def test_robotiq_a_wrong_register_count_or_value_is_refused_with_the_registers(registers: list[int]) -> None:
    with pytest.raises(ValueError, match=rf"expected 3 16-bit registers, got \[{', '.join(map(str, registers))}\]"):
        decode_status(registers)


def test_robotiq_faults_by_severity_and_description() -> None:
    assert (classify_fault(0), describe_fault(0)) == (FaultSeverity.NONE, "no fault")
    assert classify_fault(0x07) is FaultSeverity.PRIORITY and classify_fault(0x09) is FaultSeverity.MINOR
    assert classify_fault(0x0E) is FaultSeverity.MAJOR and describe_fault(0x0E) == "overcurrent triggered"
    assert (classify_fault(0x03), describe_fault(0x03)) == (FaultSeverity.UNKNOWN, "unknown fault 0x03")


def test_ohaus_lines_as_the_emulator_prints_them_and_a_detached_plus_sign() -> None:
    assert ohaus_codec.format_weight(1234.0) == b"     1.234 g   \r\n"  # defaults: g, 3 decimals, stable
    assert ohaus_codec.format_weight(1234.0, stable=False, mode="N") == b"     1.234 g  ? N\r\n"
    assert ohaus_codec.format_weight(999999999.0) == b"999999.999 g   \r\n"  # exactly the 10-character field
    with pytest.raises(ValueError, match="9999999.999 g does not fit the 10-character value field"):
        ohaus_codec.format_weight(9999999999.0)
    assert ohaus_codec.parse_line(b"+ 1.234 g\r\n") == ohaus_codec.OhausWeight(1234.0, True, "g", "")
    message = _refused(ohaus_codec.parse_line, b"ES\r\n", CommandRejected)
    assert message == f"{DEVICE}: balance answered ES (invalid command); is it set to the Ohaus-style protocol?"


def test_ohaus_free_text_errors_name_the_device_and_the_line() -> None:
    _refused(ohaus_codec.parse_text, b"PV \xff\r\n", ProtocolError, "non-ASCII")
    _refused(ohaus_codec.parse_text, b"-OL-\r\n", ScaleOverload, "-OL-")
