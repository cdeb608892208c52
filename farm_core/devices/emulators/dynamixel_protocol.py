"""DYNAMIXEL protocol 2.0 framing: instruction and status packets, their CRC-16 and byte stuffing, and an
incremental parser of a byte stream.

A packet is header ``FF FF FD 00``, ID, 16-bit length, instruction, parameters, CRC-16 (polynomial 0x8005,
the DYNAMIXEL table), with ``FF FF FD`` -> ``FF FF FD FD`` stuffed inside instruction/parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

HEADER = bytes((0xFF, 0xFF, 0xFD, 0x00))
BROADCAST_ID = 0xFE

INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_REBOOT = 0x08
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83

ERR_RESULT_FAIL = 0x01
ERR_INSTRUCTION = 0x02
ERR_CRC = 0x03
ERR_DATA_RANGE = 0x04
ERR_DATA_LENGTH = 0x05
ERR_DATA_LIMIT = 0x06
ERR_ACCESS = 0x07
ERRBIT_ALERT = 0x80


def _make_crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


CRC_TABLE = _make_crc_table()


def crc16(data: bytes | bytearray) -> int:
    """DYNAMIXEL CRC-16 (CRC-16/BUYPASS: polynomial 0x8005, initial value 0, no reflection)."""
    crc = 0
    for byte in data:
        crc = ((crc << 8) ^ CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert a 0xFD after every ``FF FF FD`` in ``body`` (instruction/error + parameters)."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Remove the stuffing byte after every ``FF FF FD`` (inverse of :func:`stuff`)."""
    out = bytearray()
    i = 0
    while i < len(body):
        b = body[i]
        out.append(b)
        stuffed = b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF
        if stuffed and i + 1 < len(body) and body[i + 1] == 0xFD:
            i += 1  # skip the stuffing byte
        i += 1
    return bytes(out)


def encode_packet(dxl_id: int, body: bytes) -> bytes:
    """A whole packet: header, ``dxl_id``, length, stuffed ``body`` (instruction + params), CRC."""
    stuffed = stuff(body)
    length = len(stuffed) + 2
    head = HEADER + bytes((dxl_id & 0xFF, length & 0xFF, (length >> 8) & 0xFF))
    packet = head + stuffed
    crc = crc16(packet)
    return packet + bytes((crc & 0xFF, crc >> 8))


def encode_instruction(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """An instruction packet (as a driver would send it)."""
    return encode_packet(dxl_id, bytes((instruction,)) + params)


def encode_status(dxl_id: int, error: int, params: bytes = b"") -> bytes:
    """A status packet (as a device answers)."""
    return encode_packet(dxl_id, bytes((INST_STATUS, error & 0xFF)) + params)


@dataclass(frozen=True)
class Packet:
    """A decoded packet: ``dxl_id``, ``instruction`` and unstuffed ``params``; ``crc_ok`` False on a CRC error."""

    dxl_id: int
    instruction: int
    params: bytes
    crc_ok: bool


class PacketParser:
    """Incremental parser of a protocol 2.0 byte stream (resynchronises on the header)."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Packet]:
        """Add received bytes; return every complete packet found."""
        self._buf.extend(data)
        packets: list[Packet] = []
        while True:
            idx = self._buf.find(HEADER)
            if idx < 0:
                # keep a possible partial header at the end
                del self._buf[: max(0, len(self._buf) - 3)]
                return packets
            if idx > 0:
                del self._buf[:idx]
            if len(self._buf) < 7:
                return packets
            length = self._buf[5] | (self._buf[6] << 8)
            total = 7 + length
            if length < 3 or length > 1024:
                del self._buf[:1]
                continue
            if len(self._buf) < total:
                return packets
            raw = bytes(self._buf[:total])
            del self._buf[:total]
            crc = raw[-2] | (raw[-1] << 8)
            body = unstuff(raw[7:-2])
            packets.append(Packet(raw[4], body[0], body[1:], crc16(raw[:-2]) == crc))


def decode_packet(raw: bytes) -> Packet:
    """Decode exactly one packet (raises ValueError when ``raw`` holds none)."""
    got = PacketParser().feed(raw)
    if not got:
        raise ValueError("no complete DYNAMIXEL protocol 2.0 packet in the data")
    return got[0]
