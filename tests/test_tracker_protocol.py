"""Fastrak protocol: commands, record layouts, the byte-fed parser and the Euler convention (no port)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from services.tracker import protocol as proto

# The sheet's constructed test vectors (section 5).
ASCII_241 = b"01   10.00  -5.00  20.00  90.00   0.00   0.00\r\n"
BINARY_241 = bytes.fromhex(
    "30 31 20  00 00 20 41  00 00 A0 C0  00 00 A0 41  00 00 B4 42  00 00 00 00  00 00 00 00  0D 0A"
)
BINARY_526150 = bytes.fromhex(
    "30 31 20  00 00 20 41  00 00 A0 C0  00 00 A0 41  00 00 80 3F  00 00 00 00  00 00 00 00  00 00 00 00  20"
)


def test_sheet_vectors_encode_byte_exact() -> None:
    vals = {proto.POSITION: (10, -5, 20), proto.EULER: (90, 0, 0), proto.QUATERNION: (1, 0, 0, 0)}
    assert proto.encode_record(1, (2, 4, 1), vals, binary=False) == ASCII_241
    assert proto.encode_record(1, (2, 4, 1), vals, binary=True) == BINARY_241
    assert proto.encode_record(1, (52, 61, 50), vals, binary=True) == BINARY_526150


@pytest.mark.parametrize(
    ("raw", "items", "binary"),
    [(ASCII_241, (2, 4, 1), False), (BINARY_241, (2, 4, 1), True), (BINARY_526150, (52, 61, 50), True)],
)
def test_sheet_vectors_decode(raw: bytes, items: tuple[int, ...], binary: bool) -> None:
    (rec,) = proto.RecordParser(items, binary=binary).feed(raw)
    assert isinstance(rec, proto.DataRecord)
    assert rec.station == 1 and rec.bit_error is None
    assert rec.position == (10.0, -5.0, 20.0)


@pytest.mark.parametrize(
    ("items", "binary", "length"),
    [((2, 4, 1), False, 47), ((2, 4, 1), True, 29), ((52, 61, 50), True, 32), ((52, 61, 50), False, 95)],
)
def test_record_lengths_match_the_sheet(items: tuple[int, ...], binary: bool, length: int) -> None:
    assert proto.record_length(items, binary=binary) == length
    assert proto.record_length((52, 54, 51), binary=False) == 83


def test_commands_are_the_documented_bytes() -> None:
    assert proto.stop_continuous() == b"c"
    assert proto.start_continuous() == b"C"
    assert proto.single_record() == b"P"
    assert (proto.ascii_format(), proto.binary_format()) == (b"F", b"f")
    assert (proto.metric_units(), proto.english_units()) == (b"u", b"U")
    assert proto.output_list(1, (52, 61, 50)) == b"O1,52,61,50\r"
    assert proto.station_state(2, True) == b"l2,1\r"
    assert proto.station_state(3, False) == b"l3,0\r"
    assert proto.hemisphere(1, (0, 0, -1)) == b"H1,0,0,-1\r"
    assert proto.hemisphere(1, (0.5, 0, 0)) == b"H1,0.5,0,0\r"
    assert proto.boresight(1) == b"B1\r"
    assert proto.unboresight(4) == b"b4\r"


@pytest.mark.parametrize("bad", [(), (3,), (99,), tuple([2] * 33)])
def test_bad_output_lists_are_refused(bad: tuple[int, ...]) -> None:
    with pytest.raises(proto.ProtocolError):
        proto.output_list(1, bad)


def test_bad_station_is_refused() -> None:
    with pytest.raises(proto.ProtocolError, match="station 5"):
        proto.boresight(5)


def test_parser_frames_byte_by_byte() -> None:
    parser = proto.RecordParser((2, 4, 1), binary=False)
    out = []
    for b in ASCII_241 * 3:
        out += parser.feed(bytes([b]))
    assert len(out) == 3 and parser.pending == 0 and not parser.dropped


def test_binary_floats_with_cr_lf_do_not_split_records() -> None:
    x = struct.unpack("<f", b"\r\n\x20\x41")[0]  # a float whose bytes are CR LF ...
    vals = {proto.POSITION: (x, x, x), proto.QUATERNION: (1, 0, 0, 0)}
    rec = proto.encode_record(2, (52, 61, 50), vals, binary=True)
    assert b"\r\n" in rec
    got = proto.RecordParser((52, 61, 50), binary=True).feed(rec * 2)
    assert [r.station for r in got if isinstance(r, proto.DataRecord)] == [2, 2]
    assert got[0].position == pytest.approx((x, x, x))  # type: ignore[union-attr]


@pytest.mark.parametrize("binary", [False, True])
def test_partial_record_then_resync(binary: bool) -> None:
    items = (52, 61, 50) if binary else (2, 11, 1)
    vals = {proto.POSITION: (12.5, -3.25, 40.0), proto.QUATERNION: (0.5, 0.5, 0.5, 0.5)}
    rec = proto.encode_record(1, items, vals, binary=binary)
    parser = proto.RecordParser(items, binary=binary)
    got = parser.feed(rec[: len(rec) // 2] + rec + b"\x00\r\nxx" + rec)
    data = [r for r in got if isinstance(r, proto.DataRecord)]
    assert len(data) == 2
    assert all(r.position == pytest.approx(vals[proto.POSITION]) for r in data)
    assert parser.dropped["bad_record"] >= 1 and parser.dropped["garbage"] >= 1
    assert parser.dropped["bytes"] == len(rec) // 2 + 5


def test_bit_error_in_the_header_is_reported() -> None:
    rec = proto.encode_record(1, (2, 4, 1), {2: (1, 2, 3), 4: (0, 0, 0)}, binary=False, bit_error="C")
    (got,) = proto.RecordParser((2, 4, 1), binary=False).feed(rec)
    assert isinstance(got, proto.DataRecord) and got.bit_error == "C"


def test_error_record_is_decoded_between_data() -> None:
    err = proto.encode_error(-3, b"O1,3\r", position=0, field_number=2, station=2)
    got = proto.RecordParser((2, 4, 1), binary=False).feed(ASCII_241 + err + ASCII_241)
    assert [type(r).__name__ for r in got] == ["DataRecord", "ErrorRecord", "DataRecord"]
    e = got[1]
    assert isinstance(e, proto.ErrorRecord)
    assert (e.code, e.echo, e.field_number, e.station) == (-3, "O1,3", 2, 2)
    assert e.reason == "value out of range"


def test_error_record_with_other_spacing_still_decodes() -> None:
    raw = b"2 E *ERROR* Zq *ERROR* EC-99 *PS1 *FL0 *ST0\r\n"
    (e,) = proto.RecordParser((52, 61, 50), binary=True).feed(raw)
    assert isinstance(e, proto.ErrorRecord) and e.code == -99 and e.station == 1


def test_status_and_reply_records() -> None:
    status = proto.encode_status(1, 0x3F0 | 0b1011)
    assert len(status) == 55
    g = b"21G" + b"%7.2f%7.2f%7.2f" % (1.0, 2.0, -3.0) + b"\r\n"
    got = proto.RecordParser((52, 61, 50), binary=True).feed(status + g + BINARY_526150)
    s, reply, data = got
    assert isinstance(s, proto.StatusRecord) and s.binary and s.metric and s.continuous
    assert s.id_tag == "F3" and s.station == 1
    assert isinstance(reply, proto.Reply) and reply.kind == "G" and len(reply.raw) == 26
    assert isinstance(data, proto.DataRecord)


def test_garbage_only_is_dropped_without_records() -> None:
    parser = proto.RecordParser((52, 61, 50), binary=True)
    assert parser.feed(bytes(range(256)) * 2) == []
    assert parser.dropped["bytes"] > 0


def test_euler_convention_matches_the_manual() -> None:
    q = proto.euler_to_quat(90.0, 0.0, 0.0)
    assert q == pytest.approx([math.sqrt(0.5), 0, 0, math.sqrt(0.5)])
    assert proto.quat_to_cosines(q)[:, 0] == pytest.approx([0, 1, 0], abs=1e-12)  # receiver x


@given(
    az=st.floats(-180, 180),
    el=st.floats(-89, 89),
    roll=st.floats(-180, 180),
)
@settings(max_examples=50, deadline=None)
def test_attitude_matrix_and_half_angle_quaternion_of_the_sheet(az: float, el: float, roll: float) -> None:
    ca, sa = math.cos(math.radians(az)), math.sin(math.radians(az))
    ce, se = math.cos(math.radians(el)), math.sin(math.radians(el))
    cr, sr = math.cos(math.radians(roll)), math.sin(math.radians(roll))
    manual = np.array(
        [
            [ca * ce, ca * se * sr - sa * cr, ca * se * cr + sa * sr],
            [sa * ce, ca * cr + sa * se * sr, sa * se * cr - ca * sr],
            [-se, ce * sr, ce * cr],
        ]
    )
    q = proto.euler_to_quat(az, el, roll)
    assert proto.quat_to_cosines(q) == pytest.approx(manual, abs=1e-9)
    a, e, r = (math.radians(v) / 2 for v in (az, el, roll))
    half = np.array(
        [
            math.cos(a) * math.cos(e) * math.cos(r) + math.sin(a) * math.sin(e) * math.sin(r),
            math.cos(a) * math.cos(e) * math.sin(r) - math.sin(a) * math.sin(e) * math.cos(r),
            math.cos(a) * math.sin(e) * math.cos(r) + math.sin(a) * math.cos(e) * math.sin(r),
            math.sin(a) * math.cos(e) * math.cos(r) - math.cos(a) * math.sin(e) * math.sin(r),
        ]
    )
    assert min(np.abs(q - half).max(), np.abs(q + half).max()) < 1e-9
    got = proto.quat_to_euler(q)
    # azimuth and roll are angles: +180 and -180 are the same attitude
    wrapped = [(g - want + 180.0) % 360.0 - 180.0 for g, want in zip(got, (az, el, roll), strict=True)]
    assert wrapped == pytest.approx([0.0, 0.0, 0.0], abs=1e-6)


coord = st.floats(-300, 300, allow_nan=False)


@given(
    station=st.sampled_from(proto.STATIONS),
    pos=st.tuples(coord, coord, coord),
    quat=st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: sum(v * v for v in q) > 0.01),
    items=st.sampled_from([(2, 11, 1), (52, 61, 50), (52, 54, 51), (2, 4, 5, 6, 7, 0), (61, 52, 1)]),
    binary=st.booleans(),
)
@settings(max_examples=80, deadline=None)
@pytest.mark.filterwarnings("ignore:Gimbal lock")
def test_records_round_trip_to_the_format_precision(
    station: int, pos: tuple[float, ...], quat: tuple[float, ...], items: tuple[int, ...], binary: bool
) -> None:
    q = proto.canonical(quat)
    rot = Rotation.from_quat(q, scalar_first=True)
    m = rot.as_matrix()
    vals = {2: pos, 4: tuple(rot.as_euler("ZYX", degrees=True)), 5: m[0], 6: m[1], 7: m[2], 11: tuple(q)}
    raw = proto.encode_record(station, items, vals, binary=binary)
    assert len(raw) == proto.record_length(items, binary=binary)
    (rec,) = proto.RecordParser(items, binary=binary).feed(raw)
    assert isinstance(rec, proto.DataRecord) and rec.station == station
    for item in items:
        base = proto.base_item(item)
        if base in (0, 1):
            continue
        if binary:
            tol = 1e-4 * max(1.0, *map(abs, vals[base]))  # float32
        elif item >= 50:
            tol = 1e-5 * max(1.0, *map(abs, vals[base]))  # 6 significant digits
        else:
            tol = 0.0051 if base in (2, 4) else 0.000051  # 2 or 4 decimals
        assert rec.values[base] == pytest.approx(tuple(vals[base]), abs=tol)


def test_units() -> None:
    assert proto.to_metres((100.0, 0, -50), metric=True) == pytest.approx([1.0, 0, -0.5])
    assert proto.to_metres((1.0, 0, 0), metric=False) == pytest.approx([0.0254, 0, 0])
    assert proto.from_metres((0.0254, 1, 0), metric=False) == pytest.approx([1.0, 100 / 2.54, 0])


def test_canonical_quaternion() -> None:
    assert proto.canonical((-2, 0, 0, 0)) == pytest.approx([1, 0, 0, 0])
    with pytest.raises(ValueError):
        proto.canonical((0, 0, 0, 0))
