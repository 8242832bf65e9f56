"""The three balance drivers against the emulator, over a real pty (and TCP for reconnects)."""

from __future__ import annotations

import argparse
import asyncio
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import aclosing
from typing import Any

import pytest
import structlog

from powderbot.controller.cli import emulate as cli_emulate
from powderbot.drivers.balances import BalanceProtocol
from powderbot.drivers.balances.emulator import BalanceEmulator
from powderbot.drivers.balances.fisherbrand import FisherbrandScale
from powderbot.drivers.balances.mettler import MettlerScale
from powderbot.drivers.balances.sartorius import SartoriusScale
from powderbot.drivers.balances.serial_balance import ScaleInfo, SerialBalance
from powderbot.drivers.balances.serial_lines import LinkLost
from powderbot.drivers.clock import ScaledClock
from powderbot.drivers.errors import (
    CommandRejected,
    DeviceFault,
    DeviceNotConnected,
    DeviceTimeout,
    ProtocolError,
    ScaleOverload,
)
from powderbot.drivers.protocols import Scale
from powderbot.drivers.settings import FisherbrandSettings, MtSicsSettings, SartoriusSbiSettings

SPEEDUP = 20.0  # robot seconds per wall second: a 2 s reply timeout is 100 ms
DRIVERS: dict[BalanceProtocol, tuple[type[SerialBalance], Any, str]] = {
    "sbi": (SartoriusScale, SartoriusSbiSettings, "sartorius-sbi"),
    "ohaus": (FisherbrandScale, FisherbrandSettings, "fisherbrand"),
    "mtsics": (MettlerScale, MtSicsSettings, "mt-sics"),
}
POLL = {"sbi": "P", "ohaus": "IP", "mtsics": "SI"}
TARE = {"sbi": "U", "ohaus": "T", "mtsics": "T"}
ZERO = {"sbi": "V", "ohaus": "Z", "mtsics": "Z"}
ALL = pytest.mark.parametrize("protocol", list(DRIVERS))

Rig = Callable[..., Awaitable[tuple[BalanceEmulator, SerialBalance]]]


async def until(condition: Callable[[], bool], wall_s: float = 2.0) -> None:
    """Wait (in 1 ms steps) for something the emulator or driver does in the background."""
    async with asyncio.timeout(wall_s):
        while not condition():  # noqa: ASYNC110 - the condition lives in another object's state
            await asyncio.sleep(0.001)


@pytest.fixture
def clock() -> ScaledClock:
    return ScaledClock(SPEEDUP)


@pytest.fixture
async def rig(clock: ScaledClock) -> AsyncIterator[Rig]:
    """Factory: an emulator on a pty (or TCP) and a connected driver pointed at it."""
    made: list[tuple[BalanceEmulator, SerialBalance]] = []

    async def make(
        protocol: BalanceProtocol,
        *,
        tcp: bool = False,
        settings: dict[str, Any] | None = None,
        **emulator: Any,
    ) -> tuple[BalanceEmulator, SerialBalance]:
        emu = BalanceEmulator(protocol, clock=clock, print_interval_s=0.05, settle_s=0.3, **emulator)
        port = await (emu.start_tcp() if tcp else emu.start_pty())
        driver_cls, settings_cls, driver = DRIVERS[protocol]
        options = {"parity": "N", "poll_interval_s": 0.05, "reconnect_delay_s": 0.05, **(settings or {})}
        scale = driver_cls(settings_cls(driver=driver, port=port, **options), clock)
        made.append((emu, scale))
        await scale.connect()
        return emu, scale

    yield make
    for emu, scale in made:
        await scale.close()
        await emu.close()


@ALL
async def test_drivers_satisfy_the_scale_protocol(rig: Rig, protocol: BalanceProtocol) -> None:
    _, scale = await rig(protocol)
    assert isinstance(scale, Scale)


@ALL
async def test_read_returns_the_displayed_mass_and_stability(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=12_345.0)
    reading = await scale.read()
    assert (reading.mass_mg, reading.stable) == (12_345.0, True)
    emu.stable = False
    assert (await scale.read()).stable is False


async def test_sbi_question_mark_lines_read_as_unstable(rig: Rig) -> None:
    emu, scale = await rig("sbi", mass_mg=500.0, question_mark=True, sbi_ident=False)
    emu.stable = False
    reading = await scale.read()
    assert (reading.mass_mg, reading.stable) == (500.0, False)


@ALL
async def test_read_stable_polls_until_the_balance_settles(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=250.0)
    emu.stable = False
    waiting = asyncio.create_task(scale.read_stable(timeout_s=10.0))
    await until(lambda: emu.received.count(POLL[protocol]) >= 3)
    assert not waiting.done()
    emu.stable = True
    reading = await waiting
    assert (reading.mass_mg, reading.stable) == (250.0, True)


@ALL
async def test_read_stable_times_out_naming_device_port_and_last_reading(
    rig: Rig, protocol: BalanceProtocol
) -> None:
    emu, scale = await rig(protocol, mass_mg=250.0)
    emu.stable = False
    with pytest.raises(
        DeviceTimeout, match=r"no stable reading within 0.5 s \(last: 250 mg, unstable\)"
    ) as info:
        await scale.read_stable(timeout_s=0.5)
    assert info.value.device == scale.name
    assert scale.port in str(info.value)


@ALL
async def test_tare_waits_for_the_next_stable_reading_near_zero(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=20_000.0)
    reading = await scale.tare(timeout_s=5.0)
    assert (reading.mass_mg, reading.stable) == (0.0, True)
    assert TARE[protocol] in emu.received
    if protocol != "mtsics":  # no reply to the tare: the driver kept polling through the settling
        polls_after = emu.received[emu.received.index(TARE[protocol]) :].count(POLL[protocol])
        assert polls_after >= 2


@ALL
async def test_zero_waits_for_a_stable_zero(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=3.0)
    reading = await scale.zero(timeout_s=5.0)
    assert reading.stable and reading.mass_mg == 0.0
    assert ZERO[protocol] in emu.received


async def test_tare_times_out_when_the_reading_never_reaches_zero(rig: Rig) -> None:
    emu, scale = await rig("sbi", mass_mg=20_000.0)
    emu.received.clear()

    async def drift() -> None:  # powder keeps landing on the pan: the net never settles at zero
        await until(lambda: "U" in emu.received)
        emu.mass_mg += 100.0

    drifting = asyncio.create_task(drift())
    with pytest.raises(
        DeviceTimeout, match=r"near zero \(±2 mg\) within 1 s after ESC U \(last: 100 mg, stable\)"
    ):
        await scale.tare(timeout_s=1.0)
    await drifting


async def test_mtsics_tare_retries_while_the_balance_answers_busy(rig: Rig, clock: ScaledClock) -> None:
    emu, scale = await rig("mtsics", mass_mg=5_000.0, stable_wait_s=0.2)
    emu.stable = False
    taring = asyncio.create_task(scale.tare(timeout_s=10.0))
    await until(lambda: emu.received.count("T") >= 2)  # the first T came back `T I`
    emu.stable = True
    reading = await taring
    assert (reading.mass_mg, reading.stable) == (0.0, True)


@ALL
async def test_stream_yields_auto_print_lines_and_stops_cleanly(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=42.0)
    if protocol == "sbi":
        emu.auto_print = True  # a balance menu setting for SBI; the others are told to print
    readings = []
    async with aclosing(scale.stream()) as stream:
        async for reading in stream:
            readings.append(reading)
            if len(readings) == 3:
                break
    assert [r.mass_mg for r in readings] == [42.0] * 3
    assert all(a.timestamp_s <= b.timestamp_s for a, b in zip(readings, readings[1:], strict=False))
    if protocol == "ohaus":
        await until(lambda: "0P" in emu.received)  # sent without a reply: the emulator may lag
        assert emu.received[-2:] == ["CP", "0P"]
    if protocol == "mtsics":
        assert emu.received[-2:] == ["SIR", "SI"]
    if protocol != "sbi":
        assert not emu.auto_print
    assert (await scale.read()).mass_mg == 42.0  # the line is free again


async def test_stream_times_out_when_auto_print_is_off(rig: Rig) -> None:
    _, scale = await rig("sbi", settings={"stream_timeout_s": 0.5})
    with pytest.raises(DeviceTimeout, match="no reply to auto-print"):
        async with aclosing(scale.stream()) as stream:
            async for _ in stream:
                pass


@ALL
async def test_overload_raises_scale_overload_naming_the_port(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol)
    emu.overload = True
    with pytest.raises(ScaleOverload, match="overload") as info:
        await scale.read()
    assert info.value.device == scale.name and scale.port in info.value.detail
    with pytest.raises(ScaleOverload):
        await scale.read_stable(timeout_s=1.0)


@pytest.mark.parametrize(
    ("protocol", "line", "error", "words"),
    [
        ("sbi", "Err 101", DeviceFault, "error 101"),
        ("sbi", "Stat     ERR 101", DeviceFault, "error 101"),
        ("sbi", "APP.ERR", DeviceFault, "APP.ERR"),
        ("ohaus", "ES", CommandRejected, "ES"),
        ("mtsics", "EL", CommandRejected, "logical error"),
        ("mtsics", "ES", CommandRejected, "syntax error"),
    ],
)
async def test_error_codes_raise_device_faults(
    rig: Rig, protocol: BalanceProtocol, line: str, error: type[DeviceFault], words: str
) -> None:
    emu, scale = await rig(protocol)
    emu.fault_line = line
    with pytest.raises(error, match=words) as info:
        await scale.read()
    assert scale.port in info.value.detail


@ALL
async def test_noise_bytes_before_a_line_are_dropped(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=77.0)
    emu.inject(b"\x00\xff\x13\x80")
    assert (await scale.read()).mass_mg == 77.0
    assert emu.received.count(POLL[protocol]) == 1


@ALL
async def test_a_garbled_reply_is_asked_again(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=77.0)
    emu.inject(b"#@!x")
    assert (await scale.read()).mass_mg == 77.0
    assert emu.received.count(POLL[protocol]) == 2


@ALL
async def test_stale_lines_are_not_taken_for_the_reply(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=77.0)
    emu.send_raw(b"garbage line\r\n" + b"S S     999.0000 g\r\n" + b"  999.000 g\r\n")
    await asyncio.sleep(0.005)
    assert (await scale.read()).mass_mg == 77.0


@ALL
async def test_a_silent_balance_times_out_naming_device_port_and_command(
    rig: Rig, protocol: BalanceProtocol
) -> None:
    emu, scale = await rig(protocol, settings={"timeout_s": 0.5})
    emu.silent = True
    command = {"sbi": "ESC P", "ohaus": "IP", "mtsics": "SI"}[protocol]
    with pytest.raises(DeviceTimeout) as info:
        await scale.read()
    assert str(info.value) == f"{scale.name}: {scale.port}: no reply to {command} within 0.5 s"
    emu.silent = False
    assert (await scale.read()).stable  # no reconnect was needed


@ALL
async def test_reconnects_after_the_link_drops(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, tcp=True, mass_mg=10.0)
    assert scale.port.startswith("socket://")
    assert (await scale.read()).mass_mg == 10.0
    await emu.drop_clients()
    await until(lambda: not scale.lines.is_open)
    emu.mass_mg = 11.0
    assert (await scale.read()).mass_mg == 11.0
    assert scale.lines.is_open


async def test_gives_up_after_a_bounded_number_of_reconnects(rig: Rig) -> None:
    emu, scale = await rig("sbi", tcp=True, settings={"reconnect_attempts": 2})
    await emu.stop_tcp()
    await until(lambda: not scale.lines.is_open)
    with pytest.raises(LinkLost, match="gave up on ESC P after 2 reconnect attempts") as info:
        await scale.read()
    assert info.value.device == "sartorius-sbi" and scale.port in str(info.value)


@ALL
async def test_info_reports_model_serial_and_firmware(rig: Rig, protocol: BalanceProtocol) -> None:
    _, scale = await rig(protocol, model="ENTRIS224I-1S", serial_number="0037454321", firmware="00-37-09")
    model = None if protocol == "ohaus" else "ENTRIS224I-1S"  # the Ohaus-style protocol has no model query
    assert await scale.info() == ScaleInfo(model=model, serial="0037454321", firmware="00-37-09")


async def test_connect_warns_that_the_driver_is_unverified(rig: Rig) -> None:
    # The log event itself: where it is printed depends on how an earlier test configured logging.
    with structlog.testing.capture_logs() as logs:
        await rig("ohaus")
    warnings = [e for e in logs if e["event"] == "balance_driver_unverified"]
    assert warnings and warnings[0]["log_level"] == "warning"
    assert "Fisherbrand FPRS22 protocol UNVERIFIED" in warnings[0]["unverified"]


async def test_commands_before_connect_are_refused(clock: ScaledClock) -> None:
    scale = SartoriusScale(SartoriusSbiSettings(driver="sartorius-sbi", port="/dev/null-balance"), clock)
    with pytest.raises(DeviceNotConnected, match="not connected"):
        await scale.read()


async def test_a_missing_port_names_it(clock: ScaledClock) -> None:
    scale = SartoriusScale(SartoriusSbiSettings(driver="sartorius-sbi", port="/dev/no-such-balance"), clock)
    with pytest.raises(DeviceNotConnected, match="/dev/no-such-balance: cannot open"):
        await scale.connect()


async def test_a_pty_refuses_parity_with_a_hint(clock: ScaledClock) -> None:
    emu = BalanceEmulator("sbi", clock=clock)
    port = await emu.start_pty()
    scale = SartoriusScale(SartoriusSbiSettings(driver="sartorius-sbi", port=port, parity="O"), clock)
    try:
        with pytest.raises(DeviceNotConnected, match="accepts only 8N1"):
            await scale.connect()
    finally:
        await emu.close()


def test_emulate_command_parses() -> None:
    parser = argparse.ArgumentParser(prog="powderbot")
    cli_emulate.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["emulate", "balance", "--protocol", "mtsics", "--mass-mg", "12.5"])
    assert (args.device, args.protocol, args.mass_mg, args.auto_print) == ("balance", "mtsics", 12.5, False)
    assert callable(args.func)


async def test_emulate_balance_serves_tcp_with_capacity_unit_and_a_changing_load() -> None:
    """`powderbot emulate balance --tcp 0 …` as a user runs it, read by our MT-SICS driver over TCP."""
    import re
    import sys
    from pathlib import Path

    powderbot = str(Path(sys.executable).with_name("powderbot"))
    proc = await asyncio.create_subprocess_exec(
        powderbot, "emulate", "balance", "--protocol", "mtsics", "--tcp", "0", "--capacity-g", "50",
        "--unit", "mg", "--mass-mg", "100", "--load-rate-mg-s", "20000", "--load-until-mg", "2500",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )
    try:
        assert proc.stdout is not None
        line = (await proc.stdout.readline()).decode()
        match = re.search(r"emulator on (socket://\S+) ", line)
        assert match, line
        scale = MettlerScale(
            MtSicsSettings(driver="mt-sics", port=match.group(1), timeout_s=2.0, poll_interval_s=0.02),
            ScaledClock(1.0),
        )
        await scale.connect()
        try:
            reading = await scale.read_stable(30.0)  # stable once the load stops changing
            assert reading.mass_mg == pytest.approx(2500.0)
            assert await scale.lines.request(b"I2\r\n") == b'I2 A "EMULATED-BALANCE 50.0000 g"'
            assert await scale.lines.request(b"SI\r\n") == b"S S     2500.0 mg"  # the displayed unit
        finally:
            await scale.close()
    finally:
        proc.terminate()
        await proc.wait()


@pytest.mark.parametrize(
    "argv",
    [
        ["--capacity-g", "0"], ["--capacity-g", "nan"], ["--unit", "lb"], ["--settle-s", "-1"],
        ["--mass-mg", "1e12"], ["--tcp", "70000"], ["--load-rate-mg-s", "inf"],
        ["--load-rate-mg-s", "10", "--load-until-mg", "-5"],
    ],
)
def test_emulate_balance_refuses_bad_options_in_one_line(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    from powderbot.controller.cli.main import main

    try:
        code = main(["emulate", "balance", "--protocol", "mtsics", *argv])
    except SystemExit as exc:
        code = int(exc.code or 0)
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err


# -- the emulators as the manuals describe the balances ---------------------------------------------


async def test_a_wrong_reply_is_named_not_reported_as_no_reply(rig: Rig) -> None:
    emu, scale = await rig("mtsics")
    emu.silent = True
    reading = asyncio.create_task(scale.read())
    await until(lambda: "SI" in emu.received)
    emu.send_raw(b"T S     1.0000 g\r\n")
    with pytest.raises(ProtocolError, match=r"unexpected reply 'T S     1.0000 g' to SI"):
        await reading


async def test_mtsics_busy_zero_is_reported_after_a_bounded_time(rig: Rig, clock: ScaledClock) -> None:
    emu, scale = await rig("mtsics", mass_mg=5_000.0, stable_wait_s=0.1)
    emu.stable = False
    with pytest.raises(DeviceTimeout, match=r"Z answered 'Z I' \(busy: not executable now\) \d times"):
        await scale.zero(timeout_s=3.0)
    assert emu.received.count("Z") <= 8


async def _sics(emu: BalanceEmulator, scale: SerialBalance, *commands: str, replies: int) -> list[bytes]:
    """Send raw MT-SICS commands in one write; collect `replies` lines in arrival order."""
    await scale.lines.send("".join(c + "\r\n" for c in commands).encode())
    return [await scale.lines.readline(2.0) for _ in range(replies)]


async def test_mtsics_replies_come_in_command_order(rig: Rig) -> None:
    emu, scale = await rig("mtsics", mass_mg=1_000.0)
    emu.stable = False  # T and Z wait for stability; the SI behind them must still come last
    asyncio.get_running_loop().call_later(0.05, lambda: setattr(emu, "stable", True))
    lines = await _sics(emu, scale, "T", "Z", "SI", replies=3)
    assert lines == [b"T S     1.0000 g", b"Z A", b"S S     0.0000 g"]  # 1 g is within 2 % of 220 g


async def test_mtsics_level_0_and_1_commands(rig: Rig) -> None:
    emu, scale = await rig("mtsics", mass_mg=2_000.0, model="WXS205SDU", capacity_g=220.0)
    lines = await _sics(emu, scale, "I1", "I2", "I4", "ZI", "TI", "TA", "TAC", "D \"hi\"", "DW", "K 3", replies=10)
    assert lines[0].startswith(b'I1 A "012"')
    assert lines[1] == b'I2 A "WXS205SDU 220.0000 g"'
    assert lines[3] == b"ZI S"
    assert lines[4] == b"TI S     0.0000 g"
    assert lines[5] == b"TA A     0.0000 g" and lines[6] == b"TAC A"
    assert lines[7:] == [b"D A", b"DW A", b"K A"]
    i0 = await _sics(emu, scale, "I0", replies=24)
    assert i0[0] == b'I0 B 0 "I0"' and i0[-1] == b'I0 A 2 "ZC"'
    levels = {line.split()[3].strip(b'"'): int(line.split()[2]) for line in i0}
    # the reference's level 0: @, I0–I5, S, SI, SIR, Z, ZI; level 1: D, DW, K, SR, T, TA, TAC, TI
    assert {k for k, v in levels.items() if v == 0} == {b"@", b"I0", b"I1", b"I2", b"I3", b"I4", b"I5", b"S", b"SI",
                                                         b"SIR", b"Z", b"ZI"}
    assert {k for k, v in levels.items() if v == 1} == {b"D", b"DW", b"K", b"SR", b"T", b"TA", b"TAC", b"TI"}
    assert await _sics(emu, scale, "XYZ", "K 9", replies=2) == [b"ES", b"K L"]


async def test_mtsics_i5_and_the_timed_commands(rig: Rig) -> None:
    emu, scale = await rig("mtsics", mass_mg=1_500.0, software_id="11671158C")
    assert await _sics(emu, scale, "I5", "SC 2000", "SC", replies=3) == [
        b'I5 A "11671158C"', b"SC S     1.5000 g", b"SC S     1.5000 g"
    ]
    emu.stable = False  # never settles: after the timeout SC sends the dynamic value, TC tares on it
    assert await _sics(emu, scale, "SC 100", "TC 100", "SI", replies=3) == [
        b"SC D     1.5000 g", b"TC D     1.5000 g", b"S D     0.0000 g"
    ]
    emu.mass_mg = 2_000.0  # ZC zeroes on the dynamic value within the zero range (2 % of 220 g)
    assert await _sics(emu, scale, "ZC 100", "SI", replies=2) == [b"ZC A", b"S D     0.0000 g"]
    emu.mass_mg = 2_250.0  # settles while SC waits: the stable value, before the timeout
    await scale.lines.send(b"SC 65535\r\n")
    await until(lambda: emu.received[-1:] == ["SC 65535"])
    emu.stable = True
    assert await scale.lines.readline(2.0) == b"SC S     0.2500 g"
    assert await _sics(emu, scale, "SC x", "SC 70000", "TC 1 2", "I5 1", replies=4) == [
        b"SC L", b"SC L", b"TC L", b"I5 L"
    ]
    emu.mass_mg = 10_000.0
    assert await _sics(emu, scale, "ZC 100", replies=1) == [b"ZC +"]  # beyond the zero range
    emu.mass_mg = 230_000.0
    assert await _sics(emu, scale, "SC 100", "TC 100", replies=2) == [b"SC +", b"TC +"]


async def test_mtsics_overload_and_zero_range(rig: Rig) -> None:
    emu, scale = await rig("mtsics", mass_mg=10_000.0, capacity_g=220.0)
    assert await _sics(emu, scale, "Z", "ZI", replies=2) == [b"Z +", b"ZI +"]  # 10 g > 2 % of 220 g
    emu.mass_mg = -10_000.0
    assert await _sics(emu, scale, "Z", "T", replies=2) == [b"Z -", b"T -"]
    emu.mass_mg = 230_000.0
    assert await _sics(emu, scale, "T", "SI", "S", replies=3) == [b"T +", b"S +", b"S +"]


async def test_mtsics_at_cancels_a_pending_s(rig: Rig) -> None:
    emu, scale = await rig("mtsics", mass_mg=1_000.0, stable_wait_s=100.0, serial_number="B1")
    emu.stable = False
    await scale.lines.send(b"S\r\nSI\r\n")
    await until(lambda: emu.received[-1:] == ["SI"])
    await scale.lines.send(b"@\r\n")
    assert await scale.lines.readline(2.0) == b'I4 A "B1"'
    emu.stable = True
    await scale.lines.send(b"SI\r\n")
    assert (await scale.lines.readline(2.0)).startswith(b"S S")  # the cancelled S and SI never answered


async def test_mtsics_m21_sets_the_unit_the_driver_reads(rig: Rig) -> None:
    emu, scale = await rig("mtsics", mass_mg=1_234.5)
    assert await _sics(emu, scale, "M21 0 3", "M21", replies=2) == [b"M21 A", b"M21 A 0 3"]
    assert (await scale.read()).mass_mg == pytest.approx(1_234.5)
    assert emu.unit == "mg"
    assert await _sics(emu, scale, "M21 0 7", replies=1) == [b"M21 L"]


async def test_mtsics_sr_sends_a_stable_weight_and_again_after_a_change(rig: Rig) -> None:
    emu, scale = await rig("mtsics", mass_mg=1_000.0)
    await scale.lines.send(b"SR 10 mg\r\n")
    assert await scale.lines.readline(2.0) == b"S S     1.0000 g"
    emu.mass_mg = 1_050.0
    assert await scale.lines.readline(2.0) == b"S S     1.0500 g"


@pytest.mark.parametrize("wire", [b"\x1bP", b"\x1bP\r\n", b"\x1bP\r", b"P\r\n"])
async def test_sbi_commands_with_or_without_cr_lf(rig: Rig, wire: bytes) -> None:
    emu, scale = await rig("sbi", mass_mg=123_560.0)
    await scale.lines.send(wire + b"\x1bx2_")
    assert (await scale.lines.readline(2.0)).rstrip() == b"N     +  123.560 g"
    assert await scale.lines.readline(2.0) == b"0012345678"
    assert emu.received == ["P", "x2_"]
