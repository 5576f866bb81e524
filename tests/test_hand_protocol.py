"""Allegro v4 frame encode/decode against the real capture in shared/hardware/allegro.md section 5."""

from __future__ import annotations

import contextlib

import can
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.hand import protocol as p

# (id, data) from the sheet's candump of a real v4 hand
CAPTURE = {
    0x080: "CA FD BD FE 90 FF CE FF",
    0x084: "F9 FF CF FE 9A FF BE FF",
    0x088: "18 00 D3 FE A7 FF D6 FF",
    0x08C: "34 0A EF FF AF 00 FC FF",
    0x200: "02 04 06 04 00 3C 05",
    0x0E0: "2B 2A 29 25",
    0x0E4: "29 2B 29 27",
    0x0E8: "27 27 27 24",
    0x0EC: "30 26 24 F6",
    0x180: "02 00 CB 00 42 00 25 00",
    0x184: "01 00 B9 00 4A 00 33 00",
    0x188: "F1 FF C9 00 38 00 1F 00",
    0x18C: "58 02 05 00 8D FF FA FF",
}


def frame(arb: int) -> bytes:
    return bytes.fromhex(CAPTURE[arb])


def test_captured_positions_decode_to_the_sheet_values() -> None:
    expected_raw = {
        0x080: (-566, -323, -112, -50),
        0x084: (-7, -305, -102, -66),
        0x088: (24, -301, -89, -42),
        0x08C: (2612, -17, 175, -4),
    }
    expected_deg = {
        0x080: (-2.88, -1.64, -0.57, -0.25),
        0x084: (-0.04, -1.55, -0.52, -0.34),
        0x088: (0.12, -1.53, -0.45, -0.21),
        0x08C: (13.28, -0.09, 0.89, -0.02),
    }
    for finger, arb in enumerate((0x080, 0x084, 0x088, 0x08C)):
        rec = p.decode(arb, frame(arb))
        assert isinstance(rec, p.Position)
        assert rec.finger == finger
        assert rec.raw == expected_raw[arb]
        np.testing.assert_allclose(rec.degrees, expected_deg[arb], atol=0.006)
    # thumb joint 12 reads 0.232 rad, below the URDF limit: readings are never clamped
    thumb = p.decode(0x08C, frame(0x08C))
    assert isinstance(thumb, p.Position)
    assert thumb.radians[0] == pytest.approx(0.232, abs=5e-4)


def test_captured_info_decodes_and_reencodes() -> None:
    rec = p.decode(0x200, frame(0x200))
    assert isinstance(rec, p.Info)
    assert (rec.hw_version, rec.fw_version, rec.left, rec.palm_temperature) == (0x0402, 0x0406, False, 60)
    assert rec.generation == 4
    assert rec.status.raw == 0x05 and rec.status.servo_on and rec.status.throttling
    assert not (rec.status.temperature_fault or rec.status.comm_timeout or rec.status.palm_fault)
    assert bytes(p.info_frame(rec).data) == frame(0x200)


def test_captured_temperatures_are_signed() -> None:
    expected = {
        0x0E0: (43, 42, 41, 37),
        0x0E4: (41, 43, 41, 39),
        0x0E8: (39, 39, 39, 36),
        0x0EC: (48, 38, 36, -10),
    }
    for finger, (arb, temps) in enumerate(expected.items()):
        rec = p.decode(arb, frame(arb))
        assert isinstance(rec, p.Temperature)
        assert (rec.finger, rec.celsius) == (finger, temps)
        assert bytes(p.temperature_frame(finger, temps).data) == frame(arb)


def test_captured_torques_roundtrip_and_clamp() -> None:
    counts = []
    for finger, arb in enumerate((0x180, 0x184, 0x188, 0x18C)):
        rec = p.decode(arb, frame(arb))
        assert isinstance(rec, p.Torque) and rec.finger == finger
        counts.extend(rec.counts)
    assert counts[12] == 600 and counts[8] == -15
    msgs = p.torque_frames(np.array(counts))
    assert [m.arbitration_id for m in msgs] == [0x180, 0x184, 0x188, 0x18C]
    assert [bytes(m.data) for m in msgs] == [frame(a) for a in (0x180, 0x184, 0x188, 0x18C)]
    clamped = p.clamp_torques(np.array(counts))
    assert clamped[12] == 525  # the capture's thumb 600 exceeds Wonik's clamp
    assert list(clamped[:12]) == counts[:12]


def test_clamps_are_the_sheet_values_and_nan_is_zero() -> None:
    big = p.clamp_torques(np.full(16, 5000.0))
    assert list(big) == [375, 675, 450, 285] * 3 + [525, 405, 270, 270]
    assert list(p.clamp_torques(-np.full(16, 5000.0))) == [-c for c in big]
    assert list(p.clamp_torques(np.full(16, np.nan))) == [0] * 16


def test_ids_and_device_field() -> None:
    assert p.arbitration_id(p.INFO, 0) == 0x200
    assert p.arbitration_id(p.TORQUE + 3, 2) == 0x18E
    assert p.split_id(0x18E) == (0x63, 2)
    with pytest.raises(ValueError, match="device id"):
        p.arbitration_id(p.INFO, 4)
    rec = p.decode(0x081, frame(0x080))  # same payload from device 1
    assert isinstance(rec, p.Position) and rec.finger == 0


def test_host_commands_encode_as_documented() -> None:
    on, off = p.servo(True), p.servo(False)
    assert (on.arbitration_id, on.dlc, off.arbitration_id) == (0x100, 0, 0x104)
    per = p.set_period(3)
    assert per.arbitration_id == 0x204 and bytes(per.data) == bytes([3, 0, 0, 0, 0, 0, 0, 0])
    assert p.decode(0x204, per.data) == p.Period(3, 0, 0, 0)
    wonik = p.set_period(3, status_ms=None)
    assert bytes(wonik.data) == bytes([3, 0, 0, 0, 0, 0])
    assert p.decode(0x204, wonik.data) == p.Period(3, 0, 0, None)
    rtr = p.request(p.INFO)
    assert rtr.is_remote_frame and rtr.arbitration_id == 0x200
    assert p.decode(0x200, b"", remote=True) == p.Request(p.INFO)
    assert p.decode(0x100, b"") == p.Servo(True)


def test_serial_strips_nuls() -> None:
    msg = p.serial_frame("A080R")
    assert msg.arbitration_id == 0x220 and len(msg.data) == 8
    assert p.decode_message(msg) == p.Serial("A080R")
    with pytest.raises(p.Garbled):
        p.decode(0x220, b"\xff\xfe")


@pytest.mark.parametrize(
    ("arb", "data", "error"),
    [
        (0x080, b"\x00\x01\x02", p.Garbled),  # position with 3 bytes
        (0x200, b"\x00" * 8, p.Garbled),  # info with 8 bytes
        (0x0E0, b"\x00" * 5, p.Garbled),
        (0x204, b"\x00" * 7, p.Garbled),
        (0x7F0, b"\x00", p.UnknownId),
        (0x3FC, b"", p.UnknownId),
    ],
)
def test_bad_frames_raise_typed_errors(arb: int, data: bytes, error: type[p.ProtocolError]) -> None:
    with pytest.raises(error) as info:
        p.decode(arb, data)
    assert isinstance(info.value, ValueError)
    assert info.value.reason in ("garbled", "unknown_id")


def test_extended_id_is_unknown() -> None:
    msg = can.Message(arbitration_id=0x80, is_extended_id=True, data=frame(0x080))
    with pytest.raises(p.UnknownId):
        p.decode_message(msg)


def test_v3_ids_are_recognised_and_v4_ids_are_not() -> None:
    assert p.looks_like_v3(0x04A)  # v3 system on from the host (cmd 1, dest 1, src 2)
    assert p.looks_like_v3((0x0F << 6) | (2 << 3) | 3)  # v3 position reply from finger board 3
    # v3 torque finger 1 (0x18A) is also v4 torque ring at device 2: ambiguous ids count as v4
    assert not p.looks_like_v3(0x18A)
    for msg_id in (0x10, 0x20, 0x23, 0x30, 0x38, 0x3B, 0x40, 0x41, 0x60, 0x63, 0x68, 0x80, 0x81, 0x88):
        for dev in range(4):
            assert not p.looks_like_v3(p.arbitration_id(msg_id, dev))


@given(st.lists(st.integers(-32768, 32767), min_size=4, max_size=4), st.integers(0, 3), st.integers(0, 3))
def test_position_roundtrip(raw: list[int], finger: int, dev: int) -> None:
    rec = p.decode_message(p.position_frame(finger, raw, dev))
    assert rec == p.Position(finger, tuple(raw))


@given(st.lists(st.floats(-2.8, 2.8), min_size=16, max_size=16))
def test_radians_to_raw_within_one_count(q: list[float]) -> None:
    raw = p.radians_to_raw(np.array(q))
    np.testing.assert_allclose(raw * p.RAD_PER_COUNT, q, atol=p.RAD_PER_COUNT / 2 + 1e-12)


@given(
    st.integers(0, 0x1FFFFFFF),
    st.binary(max_size=64),
    st.booleans(),
    st.booleans(),
    st.integers(0, 15),
)
def test_any_frame_decodes_or_raises_a_protocol_error(arb: int, data: bytes, ext: bool, rtr: bool, dlc: int) -> None:
    """Whatever a device or a garbled adapter line delivers, decoding raises nothing else (the driver
    drops a ProtocolError and would otherwise end the service)."""
    msg = can.Message(arbitration_id=arb, data=data, is_extended_id=ext, is_remote_frame=rtr, dlc=dlc, check=False)
    with contextlib.suppress(p.ProtocolError):
        p.decode_message(msg)
