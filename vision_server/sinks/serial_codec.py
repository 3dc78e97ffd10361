"""The serial packet (version 1), byte by byte (all integers little-endian):

    offset  size  field
    0       2     sync: 0xA5 0x5A
    2       1     version: 1
    3       1     L: length of what follows up to the CRC = 18 + 8 * N
    4       4     frame number (uint32, wraps)
    8       8     capture time, microseconds since the UNIX epoch (uint64)
    16      1     flags: bit 0 ball present, bit 1 positions calibrated (else all positions 0)
    17      2     ball x, mm (int16)
    19      2     ball y, mm (int16)
    21      1     N: number of robots
    22+8k   8     robot k: byte 0 = team (bit 7: 0 yellow, 1 blue) | id (bits 0-6);
                  x mm (int16); y mm (int16); heading, 1/10000 rad in (-pi, pi] (int16);
                  confidence 0-255 (uint8)
    4+L     2     CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor)
                  over bytes 2 .. 3+L (version through the last robot byte)

A decoder that loses sync scans for 0xA5 0x5A and accepts a packet only when its length and
CRC check out, so noise between packets costs nothing but itself.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

SYNC = b"\xa5\x5a"
VERSION = 1
HEADER = struct.Struct("<IQBhhB")  # frame, time us, flags, ball x, ball y, N
ROBOT = struct.Struct("<BhhhB")
MAX_ROBOTS = (255 - HEADER.size) // ROBOT.size
FLAG_BALL, FLAG_CALIBRATED = 1, 2
TEAM_CODE = {"yellow": 0, "blue": 1}
TEAM_NAME = {0: "yellow", 1: "blue"}


def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


_TABLE = [crc16_ccitt(bytes([i]), 0) for i in range(256)]


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE, table-driven."""
    crc = 0xFFFF
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ _TABLE[((crc >> 8) ^ b) & 0xFF]
    return crc


@dataclass(frozen=True)
class PacketRobot:
    team: str
    id: int
    x_mm: int
    y_mm: int
    heading_e4rad: int
    confidence: int


@dataclass(frozen=True)
class Packet:
    frame: int
    t_capture_us: int
    calibrated: bool
    ball: tuple[int, int] | None
    robots: tuple[PacketRobot, ...]


def _i16(v: float) -> int:
    return max(-32768, min(32767, int(round(v))))


def packet_size(n_robots: int) -> int:
    return 4 + HEADER.size + ROBOT.size * n_robots + 2


def encode_packet(p: Packet) -> bytes:
    robots = p.robots[:MAX_ROBOTS]
    flags = (FLAG_BALL if p.ball is not None else 0) | (FLAG_CALIBRATED if p.calibrated else 0)
    bx, by = p.ball if p.ball is not None else (0, 0)
    body = HEADER.pack(p.frame & 0xFFFFFFFF, p.t_capture_us & 0xFFFFFFFFFFFFFFFF, flags,
                       _i16(bx), _i16(by), len(robots))
    body += b"".join(ROBOT.pack((TEAM_CODE[r.team] << 7) | (r.id & 0x7F), _i16(r.x_mm),
                                _i16(r.y_mm), _i16(r.heading_e4rad),
                                max(0, min(255, r.confidence))) for r in robots)
    head = bytes([VERSION, len(body)])
    return SYNC + head + body + struct.pack("<H", crc16(head + body))


def packet_from_result(res) -> Packet:
    """A FrameResult as a packet (positions in mm, heading in 1/10000 rad)."""
    calibrated = bool(res.robots and res.robots[0].x_cm is not None) or (
        res.ball is not None and res.ball.x_cm is not None)
    robots = []
    for r in res.robots:
        if r.x_cm is None:
            robots.append(PacketRobot(r.team, r.id, 0, 0, 0, int(r.confidence * 255)))
        else:
            robots.append(PacketRobot(r.team, r.id, _i16(r.x_cm * 10), _i16(r.y_cm * 10),
                                      _i16(r.theta_rad * 1e4), int(round(r.confidence * 255))))
    ball = None
    if res.ball is not None:
        b = res.ball
        ball = (0, 0) if b.x_cm is None else (_i16(b.x_cm * 10), _i16(b.y_cm * 10))
    return Packet(res.frame, int(round(res.t_capture_s * 1e6)), calibrated, ball, tuple(robots))


class Decoder:
    """Feed bytes in any pieces; get whole, checked packets out. Counts what it skipped."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.skipped = 0
        self.bad_crc = 0

    def feed(self, data: bytes) -> list[Packet]:
        self.buf += data
        out = []
        while True:
            i = self.buf.find(SYNC)
            if i < 0:
                keep = 1 if self.buf[-1:] == SYNC[:1] else 0
                self.skipped += len(self.buf) - keep
                del self.buf[: len(self.buf) - keep]
                return out
            if i:
                self.skipped += i
                del self.buf[:i]
            if len(self.buf) < 4:
                return out
            version, length = self.buf[2], self.buf[3]
            n = (length - HEADER.size) // ROBOT.size
            if (version != VERSION or length < HEADER.size
                    or (length - HEADER.size) % ROBOT.size or n > MAX_ROBOTS):
                self._skip_one()
                continue
            total = 4 + length + 2
            if len(self.buf) < total:
                return out
            frame = bytes(self.buf[:total])
            if struct.unpack("<H", frame[-2:])[0] != crc16(frame[2:-2]):
                self.bad_crc += 1
                self._skip_one()
                continue
            body = frame[4:-2]
            fno, t_us, flags, bx, by, count = HEADER.unpack_from(body)
            if count != n:
                self._skip_one()
                continue
            robots = []
            for k in range(n):
                tid, x, y, h, c = ROBOT.unpack_from(body, HEADER.size + k * ROBOT.size)
                robots.append(PacketRobot(TEAM_NAME[tid >> 7], tid & 0x7F, x, y, h, c))
            out.append(Packet(fno, t_us, bool(flags & FLAG_CALIBRATED),
                              (bx, by) if flags & FLAG_BALL else None, tuple(robots)))
            del self.buf[:total]

    def _skip_one(self) -> None:
        self.skipped += 1
        del self.buf[:1]


def max_packet_rate_hz(baud: int, n_robots: int) -> float:
    """Packets per second a line can carry (8N1: 10 bits a byte)."""
    return baud / (10.0 * packet_size(n_robots))


def heading_rad(p: PacketRobot) -> float:
    return p.heading_e4rad / 1e4 if abs(p.heading_e4rad) <= 31416 else math.nan
