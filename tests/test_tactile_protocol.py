"""OptoForce framing and packets: the sheet's captured vectors, resync, counters, status word."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.tactile import protocol as p

ACK = bytes.fromhex("AA 00 50 01 00 00 FB")
FRAME = bytes.fromhex("AA 07 08 0A 2D 6A 00 00 FF F7 FF FB 00 07 05 51")


def data(records: list[p.Record]) -> list[p.DataFrame]:
    return [r for r in records if isinstance(r, p.DataFrame)]


def skipped(records: list[p.Record]) -> list[p.Skipped]:
    return [r for r in records if isinstance(r, p.Skipped)]


# ---------------------------------------------------------------- captured vectors


def test_captured_ack_then_frame_decode_to_documented_values() -> None:
    records = p.FrameParser().feed(ACK + FRAME)
    assert records == [p.Ack(0), p.DataFrame(11626, 0, (-9, -5, 7), 1, 3)]
    frame = records[1]
    assert isinstance(frame, p.DataFrame)
    assert frame.valid and frame.channel(0) == (-9, -5, 7)


def test_encoding_the_captured_frame_gives_the_same_bytes() -> None:
    assert p.encode_data(11626, 0, (-9, -5, 7)) == FRAME
    assert p.encode_ack(0) == ACK
    assert p.checksum(FRAME[:-2]) == 0x0551


@pytest.mark.parametrize(
    ("config", "packet"),
    [
        (p.Config(100, 15, False), "AA 00 32 03 0A 04 00 00 ED"),
        (p.Config(100, 15, True), "AA 00 32 03 0A 04 FF 01 EC"),
        (p.Config(0, 15, False), "AA 00 32 03 00 04 00 00 E3"),
    ],
)
def test_config_packets_match_the_sheet(config: p.Config, packet: str) -> None:
    assert p.encode_config(config) == bytes.fromhex(packet)
    assert p.decode_config(bytes.fromhex(packet)) == config


def test_serial_query_bytes() -> None:
    assert bytes.fromhex("AB 00 12 08 00 C5") == p.SERIAL_QUERY


@pytest.mark.parametrize(("speed", "code"), [(1000, 1), (333, 3), (100, 10), (30, 33), (10, 100)])
def test_speed_codes_are_periods_in_ms(speed: int, code: int) -> None:
    assert p.encode_config(p.Config(speed, 0))[4] == code


@pytest.mark.parametrize("bad", [p.Config(500, 15), p.Config(1000, 7), p.Config(1000, 16)])
def test_unknown_speed_or_filter_is_a_value_error(bad: p.Config) -> None:
    with pytest.raises(ValueError, match=r"speed|filter"):
        p.encode_config(bad)


def test_four_channel_frame_puts_channel_k_at_bytes_8_plus_6k() -> None:
    counts = tuple(range(-6, 6))
    frame = p.encode_data(7, 0, counts)
    assert len(frame) == 34 and frame[3] == 0x1C
    for k in range(4):
        word = int.from_bytes(frame[8 + 6 * k : 10 + 6 * k], "big", signed=True)
        assert word == counts[3 * k]
    (decoded,) = p.FrameParser().feed(frame)
    assert isinstance(decoded, p.DataFrame)
    assert decoded.channels == 4 and decoded.channel(3) == (3, 4, 5)


def test_six_axis_frame_is_22_bytes_and_decodes() -> None:
    frame = p.encode_data(1, 0, (1, 2, 3, 4, 5, 6))
    assert len(frame) == 22 and frame[3] == 0x10
    (decoded,) = p.FrameParser().feed(frame)
    assert isinstance(decoded, p.DataFrame) and decoded.axes == 6


def test_counts_are_clipped_to_int16() -> None:
    (decoded,) = p.FrameParser().feed(p.encode_data(0, 0, (40000, -40000, 0)))
    assert isinstance(decoded, p.DataFrame) and decoded.counts == (32767, -32768, 0)


# ---------------------------------------------------------------- framing


def test_bad_checksum_is_skipped_once_and_the_next_frame_survives() -> None:
    bad = FRAME[:-1] + bytes([FRAME[-1] ^ 1])
    good = p.encode_data(11627, 0, (1, 2, 3))
    records = p.FrameParser().feed(bad + good)
    assert skipped(records) == [p.Skipped("checksum", len(bad))]
    assert data(records) == [p.DataFrame(11627, 0, (1, 2, 3))]


def test_garbage_burst_gives_one_skipped_record() -> None:
    # False 4-channel headers: each is checked once it is complete, then skipped byte-wise.
    garbage = bytes([0xAA, 0x07, 0x08, 0x1C, 0x55] * 20)
    later = p.encode_data(11627, 0, (0, 0, 1))
    records = p.FrameParser().feed(garbage + FRAME + later)
    assert [type(r) for r in records] == [p.Skipped, p.DataFrame, p.DataFrame]
    assert records[0] == p.Skipped("checksum", len(garbage))


def test_unknown_aa01_frame_and_serial_reply_are_not_forces() -> None:
    unknown = bytes.fromhex("AA 01 10 00 00 21 7F 01 02")
    serial = p.encode_serial("ISE174")
    assert len(serial) == p.SERIAL_LENGTH
    records = p.FrameParser().feed(unknown + FRAME + serial + FRAME)
    assert records[0] == p.Skipped("unknown_frame", len(unknown))
    assert p.SerialNumber("ISE174") in records
    assert len(data(records)) == 2


def test_byte_by_byte_feeding_equals_one_feed() -> None:
    stream = b"\x00\x13" + ACK + FRAME + b"\xaa\xaa" + p.encode_data(5, 0, tuple(range(12)))
    parser = p.FrameParser()
    one_by_one = [r for b in stream for r in parser.feed(bytes([b]))]
    assert one_by_one == p.FrameParser().feed(stream)


def test_partial_frame_waits_for_more_bytes() -> None:
    parser = p.FrameParser()
    assert parser.feed(FRAME[:10]) == []
    assert parser.pending() == 10
    assert data(parser.feed(FRAME[10:])) == [p.DataFrame(11626, 0, (-9, -5, 7))]


frames_st = st.lists(
    st.tuples(
        st.integers(0, 0xFFFF),
        st.integers(0, 0xFFFF),
        st.sampled_from([3, 12]).flatmap(lambda n: st.lists(st.integers(-32768, 32767), min_size=n, max_size=n)),
    ),
    min_size=1,
    max_size=12,
)


@settings(max_examples=150, deadline=None)
@given(
    frames=frames_st,
    garbage=st.lists(st.binary(max_size=60), min_size=12, max_size=12),
    chunk=st.integers(1, 64),
)
def test_random_garbage_between_frames_loses_no_valid_frame(
    frames: list[tuple[int, int, list[int]]], garbage: list[bytes], chunk: int
) -> None:
    sent = [p.DataFrame(c, s, tuple(v), len(v) // 3, 3) for c, s, v in frames]
    stream = b"".join(g + p.encode_data(f.counter, f.status, f.counts) for g, f in zip(garbage, sent, strict=False))
    parser = p.FrameParser()
    records = [r for i in range(0, len(stream), chunk) for r in parser.feed(stream[i : i + chunk])]
    got = iter(data(records))
    # Every sent frame comes out, in order (garbage may by chance hold extra valid frames).
    assert all(any(g == f for g in got) for f in sent)
    # One Skipped record per garbage run at most (no error bursts).
    extra = len(data(records)) - len(sent)
    assert len(skipped(records)) <= sum(1 for g in garbage[: len(sent)] if g) + extra


# ---------------------------------------------------------------- host -> DAQ


def test_command_parser_finds_config_and_serial_query_in_noise() -> None:
    config = p.Config(1000, 0, True)
    stream = b"\x00\xaa\xab" + p.encode_config(config) + b"\x01" + p.SERIAL_QUERY + b"\xaa\x00"
    parser = p.CommandParser()
    assert parser.feed(stream) == [config, "serial"]
    assert parser.feed(p.encode_config(p.Config())[2:]) == [p.Config()]


def test_command_parser_rejects_bad_checksum() -> None:
    packet = bytearray(p.encode_config(p.Config()))
    packet[-1] ^= 0xFF
    parser = p.CommandParser()
    assert parser.feed(bytes(packet)) == []
    assert parser.rejected > 0


# ---------------------------------------------------------------- counter


def test_counter_wraps_without_loss() -> None:
    tracker = p.CounterTracker()
    assert [tracker.update(c) for c in (65534, 65535, 0, 1)] == [0, 0, 0, 0]


def test_counter_gap_counts_lost_frames_across_the_wrap() -> None:
    tracker = p.CounterTracker()
    assert [tracker.update(c) for c in (65533, 65534, 1)] == [0, 0, 2]


def test_counter_step_is_learnt() -> None:
    tracker = p.CounterTracker()
    # 6-axis capture in shadow issue #31 steps by 10
    assert [tracker.update(c) for c in (0x2361, 0x236B, 0x2375, 0x2389)] == [0, 0, 0, 1]
    assert tracker.step == 10


def test_counter_reset_forgets_the_last_value() -> None:
    tracker = p.CounterTracker(step=1)
    tracker.update(10)
    tracker.reset()
    assert tracker.update(500) == 0


# ---------------------------------------------------------------- status word


def test_status_overload_and_sensor_error_decode() -> None:
    status = p.encode_status({2: ["fz"]}, {2: 2})
    flags = p.status_flags(status)
    assert flags["overload"] == ["fz"] and flags["sensor_error"] == "sensor_failure"
    assert flags["sensor"] == 3 and not flags["multiple"]
    assert p.status_channels(status, 4) == {2}
    assert not p.DataFrame(0, status, (0,) * 12, 4).valid


def test_status_multiple_sensors_flags_every_channel() -> None:
    status = p.encode_status({0: ["fx"], 3: ["fy"]})
    assert status & p.STATUS_MULTIPLE
    assert p.status_channels(status, 4) == {0, 1, 2, 3}
    assert p.DataFrame(0, status, (0,) * 12, 4).valid  # overload alone is not invalid


def test_single_channel_status_refers_to_its_sensor() -> None:
    assert p.status_channels(p.encode_status({0: ["fz"]}), 1) == {0}
    assert p.status_flags(1 << 13)["daq_error"] == "daq_error"
