"""The serial output: the codec as the README describes it, on a real pseudo-terminal pair,
with noise, a vanishing port and a blocked one."""

import os
import struct
import time

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from vision_server.config import SerialConfig
from vision_server.frame import Ball, FrameResult, Robot
from vision_server.sinks.serial import SerialSink
from vision_server.sinks.serial_codec import (
    Decoder,
    Packet,
    PacketRobot,
    crc16,
    encode_packet,
    packet_from_result,
)


def readme_client(stream: bytes) -> list[dict]:
    """A decoder written from the README's table alone (not the package's)."""
    out, i = [], 0

    def crc(b):
        c = 0xFFFF
        for x in b:
            c ^= x << 8
            for _ in range(8):
                c = ((c << 1) ^ 0x1021) & 0xFFFF if c & 0x8000 else (c << 1) & 0xFFFF
        return c

    while i + 4 <= len(stream):
        if stream[i:i + 2] != b"\xa5\x5a" or stream[i + 2] != 1:
            i += 1
            continue
        n_len = stream[i + 3]
        end = i + 4 + n_len + 2
        if end > len(stream) or (n_len - 18) % 8:
            i += 1
            continue
        if struct.unpack("<H", stream[end - 2:end])[0] != crc(stream[i + 2:end - 2]):
            i += 1
            continue
        fno, t_us, flags, bx, by, n = struct.unpack_from("<IQBhhB", stream, i + 4)
        robots = [struct.unpack_from("<BhhhB", stream, i + 22 + 8 * k) for k in range(n)]
        out.append({"frame": fno, "t_us": t_us, "ball": (bx, by) if flags & 1 else None,
                    "robots": [("blue" if t >> 7 else "yellow", t & 0x7F, x, y, h / 1e4, c / 255)
                               for t, x, y, h, c in robots]})
        i = end
    return out


def _result(i, n=11):
    robots = [Robot("yellow" if k % 2 else "blue", k % 9, -100 + 20 * k + 0.04 * i, 50.0 - k,
                    ((k * 0.6 + 0.01 * i) % 6.28) - 3.14, 300.0, 200.0, 0.9) for k in range(n)]
    return FrameResult(i, 1.8e9 + i / 60, 0.0, robots, Ball(12.34, -5.6, 1.0, 2.0, 0.8))


def test_crc_is_ccitt_false():
    assert crc16(b"123456789") == 0x29B1


robot_st = st.builds(PacketRobot, st.sampled_from(["yellow", "blue"]), st.integers(0, 15),
                     st.integers(-32768, 32767), st.integers(-32768, 32767),
                     st.integers(-31416, 31416), st.integers(0, 255))
packet_st = st.builds(Packet, st.integers(0, 2 ** 32 - 1), st.integers(0, 2 ** 63),
                      st.booleans(), st.one_of(st.none(), st.tuples(
                          st.integers(-32768, 32767), st.integers(-32768, 32767))),
                      st.lists(robot_st, max_size=20).map(tuple))


@settings(max_examples=300, deadline=None)
@given(packet_st)
def test_round_trip(p):
    assert Decoder().feed(encode_packet(p)) == [p]


@settings(max_examples=200, deadline=None)
@given(st.lists(packet_st, min_size=1, max_size=5),
       st.lists(st.binary(max_size=40), min_size=6, max_size=6), st.integers(1, 17))
def test_noise_between_packets_is_skipped(packets, noise, chunk):
    stream = b"".join(n + encode_packet(p) for n, p in zip(noise, packets, strict=False))
    stream += noise[-1]
    d = Decoder()
    got = []
    for k in range(0, len(stream), chunk):
        got += d.feed(stream[k:k + chunk])
    # noise can only ever add packets if it forges a CRC; every real packet survives
    for p in packets:
        assert p in got


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600))
def test_decoder_never_fails_on_garbage(data):
    Decoder().feed(data)


def test_result_to_packet_units():
    p = packet_from_result(_result(3))
    r = p.robots[1]
    assert p.calibrated and p.ball == (123, -56)
    assert r.team == "yellow" and r.x_mm == round((-80 + 0.12) * 10)


def _pty(tmp_path, name="radio"):
    master, slave = os.openpty()
    link = tmp_path / name
    if link.is_symlink():
        link.unlink()
    link.symlink_to(os.ttyname(slave))
    os.set_blocking(master, False)
    return master, slave, str(link)


def _drain(master, seconds):
    data = b""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        try:
            chunk = os.read(master, 65536)
            data += chunk
        except BlockingIOError:
            time.sleep(0.005)
        except OSError:
            break
    return data


def test_packets_on_a_real_pty_decode_with_the_readme_client(tmp_path):
    master, slave, port = _pty(tmp_path)
    sink = SerialSink(SerialConfig(port=port, baud=921600, queue=64), frame_rate_hz=60.0)
    sink.start()
    time.sleep(0.2)
    data = b""
    for i in range(60):
        sink.publish(_result(i))
        if i == 30:
            # noise from another writer on the line, between two packets
            with open(port, "wb", buffering=0) as f:
                f.write(b"\xa5\x5a\x01\x30garbage\xa5")
        time.sleep(1 / 60)
        data += _drain(master, 0.001)
    data += _drain(master, 0.5)
    sink.stop()
    got = readme_client(data)
    assert [g["frame"] for g in got] == list(range(60))
    assert got[5]["robots"][1][:4] == ("yellow", 1, round((-80 + 0.2) * 10), 490)
    assert got[5]["ball"] == (123, -56)
    assert Decoder().feed(data) and sink.sent == 60
    os.close(master)
    os.close(slave)


def test_port_vanishing_and_coming_back_costs_only_the_frames_between(tmp_path):
    master, slave, port = _pty(tmp_path)
    sink = SerialSink(SerialConfig(port=port, baud=921600, queue=4), 60.0,
                      reconnect_min_s=0.05, reconnect_max_s=0.1)
    sink.start()
    time.sleep(0.2)
    first = b""
    for i in range(20):
        sink.publish(_result(i))
        time.sleep(0.01)
        first += _drain(master, 0.001)
    first += _drain(master, 0.2)
    os.close(master)  # the adapter is pulled
    os.close(slave)
    os.unlink(port)
    for i in range(20, 40):
        sink.publish(_result(i))
        time.sleep(0.01)
    assert sink.state == "lost"
    master2, slave2, _ = _pty(tmp_path)  # ... and plugged in again under the same name
    t_end = time.monotonic() + 5
    while sink.state != "open" and time.monotonic() < t_end:
        time.sleep(0.02)
    assert sink.state == "open"
    second = b""
    for i in range(40, 60):
        sink.publish(_result(i))
        time.sleep(0.01)
        second += _drain(master2, 0.001)
    second += _drain(master2, 0.3)
    sink.stop()
    a = [g["frame"] for g in readme_client(first)]
    b = [g["frame"] for g in readme_client(second)]
    assert a == list(range(20))
    assert b == list(range(40, 60))  # only the frames while it was away are lost
    assert sink.reconnects == 1
    os.close(master2)
    os.close(slave2)


def test_blocked_port_does_not_slow_the_publisher(tmp_path):
    master, slave, port = _pty(tmp_path)  # nobody reads the master: the line blocks
    sink = SerialSink(SerialConfig(port=port, baud=115200, queue=2), 60.0)
    sink.start()
    t0 = time.perf_counter()
    n = 0
    while time.perf_counter() - t0 < 1.5:
        sink.publish(_result(n))
        n += 1
    per_call_ms = 1e3 * (time.perf_counter() - t0) / n
    state = sink.state
    sink.stop()
    assert per_call_ms < 1.0  # publish never waits for the port
    assert sink.dropped > 0 and state == "blocked" and sink.failures > 0
    os.close(master)
    os.close(slave)


def test_rate_check_decimates_a_slow_line(caplog):
    sink = SerialSink(SerialConfig(port="/dev/null-nope", baud=9600), frame_rate_hz=120.0)
    assert sink.every > 1 and "sending every" in caplog.text
    for i in range(10):
        sink.publish(_result(i))
    assert sink.decimated == 10 - int(np.ceil(10 / sink.every))
