"""An XL430-W250-T emulator on a pseudo-terminal that answers real DYNAMIXEL protocol 2.0 packets.

The emulator opens a pty pair (master kept here, slave path handed to the driver as its serial port) and
runs a thread that parses instruction packets from the byte stream and answers with status packets:

- framing: header ``FF FF FD 00``, ID, 16-bit length, instruction, parameters, CRC-16 (polynomial 0x8005,
  the DYNAMIXEL table), byte stuffing ``FF FF FD`` -> ``FF FF FD FD`` inside instruction/parameters;
- instructions: PING, READ, WRITE, SYNC_READ, SYNC_WRITE, REBOOT (others answer "instruction error");
- the XL430-W250-T control table (EEPROM writable only with torque off, read-only fields refused);
- motor dynamics: first-order position tracking with the profile/velocity limit, an optional object that
  blocks closing (ticks increasing) and makes the present load rise, capped by the PWM limit;
- fault injection: no answer (timeouts), corrupted CRC, hardware-error alert, and unplugging the cable.

Example::

    with XL430Emulator(motor_id=1) as emu:
        port = PortHandler(emu.port)        # dynamixel_sdk, protocol 2.0
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import threading
import time
import tty
from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------------------
# protocol 2.0 framing
# ---------------------------------------------------------------------------------------------------------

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

#: Hardware Error Status (address 70) bits
HW_ERR_INPUT_VOLTAGE = 0x01
HW_ERR_OVERHEATING = 0x04
HW_ERR_ENCODER = 0x08
HW_ERR_ELECTRICAL_SHOCK = 0x10
HW_ERR_OVERLOAD = 0x20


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


# ---------------------------------------------------------------------------------------------------------
# XL430-W250-T control table
# ---------------------------------------------------------------------------------------------------------


class Access(Enum):
    R = "R"
    RW = "RW"


@dataclass(frozen=True)
class Field:
    name: str
    address: int
    size: int
    access: Access
    default: int
    eeprom: bool = False
    signed: bool = False
    minimum: int | None = None
    maximum: int | None = None


XL430_MODEL_NUMBER = 1060
TABLE_SIZE = 147

_R, _RW = Access.R, Access.RW

#: (name, address, size, access, default, eeprom, signed, min, max); from the XL430-W250-T e-manual
XL430_FIELDS: tuple[Field, ...] = (
    Field("model_number", 0, 2, _R, XL430_MODEL_NUMBER, True),
    Field("model_information", 2, 4, _R, 0, True),
    Field("firmware_version", 6, 1, _R, 46, True),
    Field("id", 7, 1, _RW, 1, True, False, 0, 252),
    Field("baud_rate", 8, 1, _RW, 1, True, False, 0, 7),
    Field("return_delay_time", 9, 1, _RW, 250, True, False, 0, 254),
    Field("drive_mode", 10, 1, _RW, 0, True, False, 0, 13),
    Field("operating_mode", 11, 1, _RW, 3, True),
    Field("secondary_id", 12, 1, _RW, 255, True, False, 0, 255),
    Field("protocol_type", 13, 1, _RW, 2, True, False, 1, 2),
    Field("homing_offset", 20, 4, _RW, 0, True, True, -1044479, 1044479),
    Field("moving_threshold", 24, 4, _RW, 10, True, False, 0, 1023),
    Field("temperature_limit", 31, 1, _RW, 72, True, False, 0, 100),
    Field("max_voltage_limit", 32, 2, _RW, 140, True, False, 60, 140),
    Field("min_voltage_limit", 34, 2, _RW, 60, True, False, 60, 140),
    Field("pwm_limit", 36, 2, _RW, 885, True, False, 0, 885),
    Field("velocity_limit", 44, 4, _RW, 265, True, False, 0, 1023),
    Field("max_position_limit", 48, 4, _RW, 4095, True, False, 0, 4095),
    Field("min_position_limit", 52, 4, _RW, 0, True, False, 0, 4095),
    Field("startup_configuration", 60, 1, _RW, 0, True, False, 0, 3),
    Field("shutdown", 63, 1, _RW, 52, True, False, 0, 255),
    Field("torque_enable", 64, 1, _RW, 0, False, False, 0, 1),
    Field("led", 65, 1, _RW, 0, False, False, 0, 1),
    Field("status_return_level", 68, 1, _RW, 2, False, False, 0, 2),
    Field("registered_instruction", 69, 1, _R, 0),
    Field("hardware_error_status", 70, 1, _R, 0),
    Field("velocity_i_gain", 76, 2, _RW, 1000, False, False, 0, 16383),
    Field("velocity_p_gain", 78, 2, _RW, 100, False, False, 0, 16383),
    Field("position_d_gain", 80, 2, _RW, 0, False, False, 0, 16383),
    Field("position_i_gain", 82, 2, _RW, 0, False, False, 0, 16383),
    Field("position_p_gain", 84, 2, _RW, 640, False, False, 0, 16383),
    Field("feedforward_2nd_gain", 88, 2, _RW, 0, False, False, 0, 16383),
    Field("feedforward_1st_gain", 90, 2, _RW, 0, False, False, 0, 16383),
    Field("bus_watchdog", 98, 1, _RW, 0, False, False, 0, 127),
    Field("goal_pwm", 100, 2, _RW, 885, False, True),
    Field("goal_velocity", 104, 4, _RW, 0, False, True),
    Field("profile_acceleration", 108, 4, _RW, 0, False, False, 0, 32767),
    Field("profile_velocity", 112, 4, _RW, 0, False, False, 0, 32767),
    Field("goal_position", 116, 4, _RW, 0, False, True),
    Field("realtime_tick", 120, 2, _R, 0),
    Field("moving", 122, 1, _R, 0),
    Field("moving_status", 123, 1, _R, 0),
    Field("present_pwm", 124, 2, _R, 0, False, True),
    Field("present_load", 126, 2, _R, 0, False, True),
    Field("present_velocity", 128, 4, _R, 0, False, True),
    Field("present_position", 132, 4, _R, 0, False, True),
    Field("velocity_trajectory", 136, 4, _R, 0, False, True),
    Field("position_trajectory", 140, 4, _R, 0, False, True),
    Field("present_input_voltage", 144, 2, _R, 120),
    Field("present_temperature", 146, 1, _R, 30),
)
FIELDS_BY_NAME = {f.name: f for f in XL430_FIELDS}
FIELDS_BY_ADDRESS = {f.address: f for f in XL430_FIELDS}

OPERATING_MODES = {1: "velocity", 3: "position", 4: "extended_position", 16: "pwm"}
EXTENDED_POSITION_LIMIT = 1_048_575
#: XL430 units
RPM_PER_VELOCITY_UNIT = 0.229
TICKS_PER_REV = 4096
PWM_MAX = 885


def _to_unsigned(value: int, size: int) -> int:
    return value & ((1 << (8 * size)) - 1)


def _to_signed(value: int, size: int) -> int:
    bits = 8 * size
    return value - (1 << bits) if value & (1 << (bits - 1)) else value


class FaultMode(Enum):
    """What the emulated motor does with instruction packets addressed to it."""

    NONE = "none"
    NO_ANSWER = "no_answer"  #: parse but never answer (the driver times out)
    BAD_CRC = "bad_crc"  #: answer with a corrupted CRC


@dataclass
class MotorPhysics:
    """Simple XL430 + gripper dynamics.

    ``time_constant_s``: first-order tracking of the goal; ``max_velocity`` follows the Velocity Limit and
    Profile Velocity registers. An object between the fingers sits at ``obstacle_ticks`` (closing = ticks
    increasing) with stiffness ``obstacle_stiffness_load_per_tick`` (load units of 0.1 % per tick of
    penetration); the motor's stall load is ``stall_load`` (0.1 % of max torque) scaled by PWM limit/885;
    ``load_per_tick_error`` maps the remaining position error to load.
    """

    time_constant_s: float = 0.03
    obstacle_ticks: float | None = None
    obstacle_stiffness_load_per_tick: float = 4.0
    load_per_tick_error: float = 1.5
    stall_load: float = 1000.0
    step_s: float = 0.001


class _Motor:
    """One emulated XL430: its control table and state."""

    def __init__(self, motor_id: int, physics: MotorPhysics, initial_position: int) -> None:
        self.table = bytearray(TABLE_SIZE)
        self.physics = physics
        self.initial_position = initial_position
        self.fault = FaultMode.NONE
        self.fault_count: int | None = None
        self._reset_table(motor_id)
        self.position = float(initial_position)
        self.velocity_ticks_s = 0.0
        self.last_t = time.monotonic()
        self.t0 = self.last_t

    def _reset_table(self, motor_id: int) -> None:
        for f in XL430_FIELDS:
            self.put(f.name, f.default)
        self.put("id", motor_id)

    # -- raw register access --------------------------------------------------------------------------
    def put(self, name: str, value: int) -> None:
        f = FIELDS_BY_NAME[name]
        self.table[f.address : f.address + f.size] = _to_unsigned(int(value), f.size).to_bytes(f.size, "little")

    def get(self, name: str) -> int:
        f = FIELDS_BY_NAME[name]
        raw = int.from_bytes(self.table[f.address : f.address + f.size], "little")
        return _to_signed(raw, f.size) if f.signed else raw

    @property
    def motor_id(self) -> int:
        return self.table[7]

    # -- dynamics ---------------------------------------------------------------------------------------
    def max_velocity_ticks_s(self) -> float:
        limit = self.get("velocity_limit")
        profile = self.get("profile_velocity")
        units = min(limit, profile) if profile > 0 else limit
        return units * RPM_PER_VELOCITY_UNIT * TICKS_PER_REV / 60.0

    def _target(self, goal: float) -> tuple[float, float]:
        """Equilibrium position and load for ``goal`` (the object, if any, stops closing)."""
        ph = self.physics
        stall = ph.stall_load * self.get("pwm_limit") / PWM_MAX
        if ph.obstacle_ticks is None or goal <= ph.obstacle_ticks:
            return goal, 0.0
        k_m, k_o = ph.load_per_tick_error, ph.obstacle_stiffness_load_per_tick
        p = (k_m * goal + k_o * ph.obstacle_ticks) / (k_m + k_o)
        load = k_o * (p - ph.obstacle_ticks)
        if load > stall:
            load = stall
            p = ph.obstacle_ticks + stall / k_o
        return p, load

    def advance(self, now: float) -> None:
        dt_total = now - self.last_t
        if dt_total <= 0:
            return
        self.last_t = now
        torque_on = self.get("torque_enable") == 1
        if torque_on:
            goal = float(self.get("goal_position"))
            target, load = self._target(goal)
            vmax = self.max_velocity_ticks_s()
            ph = self.physics
            n = max(1, min(2000, int(dt_total / ph.step_s)))
            dt = dt_total / n
            start = self.position
            for _ in range(n):
                v = (target - self.position) / ph.time_constant_s
                v = max(-vmax, min(vmax, v))
                self.position += v * dt
            self.velocity_ticks_s = (self.position - start) / dt_total
            err = target - self.position
            present_load = load + ph.load_per_tick_error * err
            stall = ph.stall_load * self.get("pwm_limit") / PWM_MAX
            present_load = max(-stall, min(stall, present_load))
            self.put("goal_pwm", self.get("pwm_limit"))
            self.put("present_pwm", round(PWM_MAX * present_load / max(ph.stall_load, 1e-9)))
        else:
            # back-drivable: the return springs hold the fingers where they are in this model
            self.velocity_ticks_s = 0.0
            present_load = 0.0
            self.put("present_pwm", 0)
        moving = abs(self.velocity_ticks_s) > self.get("moving_threshold") * RPM_PER_VELOCITY_UNIT * 4096 / 60
        self.put("moving", 1 if moving else 0)
        self.put("present_load", round(present_load))
        self.put("present_velocity", round(self.velocity_ticks_s * 60 / (RPM_PER_VELOCITY_UNIT * TICKS_PER_REV)))
        self.put("present_position", round(self.position))
        self.put("position_trajectory", round(self.position))
        self.put("realtime_tick", int((now - self.t0) * 1000) % 32768)

    def reboot(self) -> None:
        motor_id = self.motor_id
        eeprom = bytes(self.table[:64])
        self._reset_table(motor_id)
        self.table[:64] = eeprom  # EEPROM survives a reboot
        self.put("present_position", round(self.position))


class XL430Emulator:
    """One or more XL430-W250-T motors on one emulated TTL bus, reachable at :attr:`port`.

    ``motor_ids``: the IDs on the bus; ``initial_position``: present position at power-up in ticks.
    The serial speed is irrelevant on a pty; the emulator answers at any baud rate.
    """

    def __init__(
        self,
        motor_ids: Iterable[int] = (1,),
        *,
        initial_position: int = 2048,
        physics: MotorPhysics | None = None,
    ) -> None:
        self._motors: dict[int, _Motor] = {}
        for mid in motor_ids:
            self._motors[mid] = _Motor(mid, physics or MotorPhysics(), initial_position)
        self._lock = threading.RLock()
        self._master: int | None = None
        self._slave: int | None = None
        self._port = ""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._parser = PacketParser()
        self.instructions_received = 0
        self.crc_errors_received = 0
        self.log: list[tuple[int, int]] = []  #: (id, instruction) of every packet received, newest last
        self.unplugged = False
        self.handler_errors = 0

    # -- lifecycle --------------------------------------------------------------------------------------
    def start(self) -> XL430Emulator:
        """Create the pty and start answering; returns self."""
        master, slave = os.openpty()
        tty.setraw(slave)
        self._master, self._slave = master, slave
        self._port = os.ttyname(slave)
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="xl430-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop answering and close the pty."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_fds()

    def _close_fds(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None

    def __enter__(self) -> XL430Emulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def port(self) -> str:
        """Path of the slave side of the pty: open it as the serial port (e.g. ``/dev/pts/5``)."""
        if not self._port:
            raise RuntimeError("emulator not started: call start() first")
        return self._port

    # -- fault injection and inspection -----------------------------------------------------------------
    def set_fault(self, mode: FaultMode | str, count: int | None = None, motor_id: int | None = None) -> None:
        """Inject ``mode`` for the next ``count`` packets addressed to the motor (None: until cleared)."""
        mode = FaultMode(mode)
        with self._lock:
            for m in self._select(motor_id):
                m.fault = mode
                m.fault_count = count

    def clear_fault(self) -> None:
        self.set_fault(FaultMode.NONE)

    def set_hardware_error(self, bits: int, motor_id: int | None = None) -> None:
        """Raise hardware-error bits (e.g. :data:`HW_ERR_OVERLOAD`): the motor drops torque like a real one."""
        with self._lock:
            for m in self._select(motor_id):
                m.put("hardware_error_status", bits)
                if bits:
                    m.advance(time.monotonic())
                    m.put("torque_enable", 0)

    def unplug(self) -> None:
        """Pull the cable: the pty goes away and the driver's serial port reports I/O errors."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.unplugged = True
        self._close_fds()

    def set_obstacle(self, ticks: float | None, stiffness_load_per_tick: float | None = None) -> None:
        """Place an object that stops closing at ``ticks`` (None removes it)."""
        with self._lock:
            for m in self._motors.values():
                m.advance(time.monotonic())
                m.physics.obstacle_ticks = ticks
                if stiffness_load_per_tick is not None:
                    m.physics.obstacle_stiffness_load_per_tick = stiffness_load_per_tick

    def register(self, name: str, motor_id: int | None = None) -> int:
        """Current value of control-table field ``name`` (e.g. ``"torque_enable"``), after advancing time."""
        with self._lock:
            m = self._select(motor_id)[0]
            m.advance(time.monotonic())
            return m.get(name)

    def position(self, motor_id: int | None = None) -> float:
        """Exact (unrounded) motor position in ticks."""
        with self._lock:
            m = self._select(motor_id)[0]
            m.advance(time.monotonic())
            return m.position

    def _select(self, motor_id: int | None) -> list[_Motor]:
        if motor_id is None:
            return list(self._motors.values())
        return [m for m in self._motors.values() if m.motor_id == motor_id]

    # -- serving ----------------------------------------------------------------------------------------
    def _serve(self) -> None:
        master = self._master
        assert master is not None
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([master], [], [], 0.05)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            try:
                data = os.read(master, 4096)
            except OSError:
                # the slave side was closed and reopened: keep serving
                time.sleep(0.005)
                continue
            if not data:
                continue
            for packet in self._parser.feed(data):
                try:
                    replies = self._handle(packet)
                except Exception:  # keep serving: a real motor does not die on one bad packet
                    log.exception("XL430 emulator: failed to handle %s", packet)
                    self.handler_errors += 1
                    continue
                for reply, delay_s in replies:
                    if delay_s > 0:
                        time.sleep(delay_s)
                    try:
                        os.write(master, reply)
                    except OSError:
                        return

    def _handle(self, packet: Packet) -> list[tuple[bytes, float]]:
        with self._lock:
            self.instructions_received += 1
            self.log.append((packet.dxl_id, packet.instruction))
            del self.log[:-1000]
            now = time.monotonic()
            for m in self._motors.values():
                m.advance(now)
            if packet.instruction == INST_SYNC_READ or packet.instruction == INST_SYNC_WRITE:
                return self._handle_sync(packet)
            targets = [m for m in self._motors.values() if packet.dxl_id in (m.motor_id, BROADCAST_ID)]
            out: list[tuple[bytes, float]] = []
            for m in targets:
                if not packet.crc_ok:
                    self.crc_errors_received += 1
                    if packet.dxl_id != BROADCAST_ID:
                        out.extend(self._reply(m, ERR_CRC, b""))
                    continue
                error, params = self._execute(m, packet)
                answers_broadcast = packet.instruction == INST_PING
                if packet.dxl_id == BROADCAST_ID and not answers_broadcast:
                    continue
                if m.get("status_return_level") == 0 and packet.instruction != INST_PING:
                    continue
                if m.get("status_return_level") == 1 and packet.instruction not in (INST_PING, INST_READ):
                    continue
                out.extend(self._reply(m, error, params))
            return out

    def _reply(self, m: _Motor, error: int, params: bytes) -> list[tuple[bytes, float]]:
        if m.fault != FaultMode.NONE:
            mode = m.fault
            if m.fault_count is not None:
                m.fault_count -= 1
                if m.fault_count <= 0:
                    m.fault, m.fault_count = FaultMode.NONE, None
            if mode == FaultMode.NO_ANSWER:
                return []
            if mode == FaultMode.BAD_CRC:
                good = encode_status(m.motor_id, error, params)
                return [(good[:-2] + bytes((good[-2] ^ 0x5A, good[-1])), 0.0)]
        if m.get("hardware_error_status"):
            error |= ERRBIT_ALERT
        delay_s = m.get("return_delay_time") * 2e-6
        return [(encode_status(m.motor_id, error, params), delay_s)]

    def _execute(self, m: _Motor, packet: Packet) -> tuple[int, bytes]:
        p = packet.params
        if packet.instruction == INST_PING:
            return 0, XL430_MODEL_NUMBER.to_bytes(2, "little") + bytes((m.get("firmware_version"),))
        if packet.instruction == INST_READ:
            if len(p) != 4:
                return ERR_DATA_LENGTH, b""
            addr, length = int.from_bytes(p[0:2], "little"), int.from_bytes(p[2:4], "little")
            if addr + length > TABLE_SIZE or length == 0:
                return ERR_ACCESS, b""
            return 0, bytes(m.table[addr : addr + length])
        if packet.instruction == INST_WRITE:
            if len(p) < 3:
                return ERR_DATA_LENGTH, b""
            addr = int.from_bytes(p[0:2], "little")
            return self._write(m, addr, p[2:]), b""
        if packet.instruction == INST_REBOOT:
            m.reboot()
            return 0, b""
        return ERR_INSTRUCTION, b""

    def _write(self, m: _Motor, addr: int, data: bytes) -> int:
        """Apply a write of ``data`` at ``addr``; returns the protocol error number (0 on success)."""
        end = addr + len(data)
        if end > TABLE_SIZE:
            return ERR_ACCESS
        touched = [f for f in XL430_FIELDS if f.address < end and f.address + f.size > addr]
        if not touched:
            return ERR_ACCESS
        for f in touched:
            if f.address < addr or f.address + f.size > end:
                return ERR_DATA_LENGTH  # a partial field
            if f.access is Access.R:
                return ERR_ACCESS
            if f.eeprom and m.get("torque_enable") == 1:
                return ERR_ACCESS  # EEPROM is locked while torque is on
        new_values: dict[str, int] = {}
        for f in touched:
            raw = int.from_bytes(data[f.address - addr : f.address - addr + f.size], "little")
            value = _to_signed(raw, f.size) if f.signed else raw
            if f.minimum is not None and f.maximum is not None and not f.minimum <= value <= f.maximum:
                return ERR_DATA_RANGE
            if f.name == "operating_mode" and value not in OPERATING_MODES:
                return ERR_DATA_RANGE
            if f.name == "goal_position":
                mode = m.get("operating_mode")
                if mode == 3 and not m.get("min_position_limit") <= value <= m.get("max_position_limit"):
                    return ERR_DATA_LIMIT
                if mode == 4 and abs(value) > EXTENDED_POSITION_LIMIT:
                    return ERR_DATA_LIMIT
            if f.name == "torque_enable" and value == 1 and m.get("hardware_error_status"):
                return ERR_RESULT_FAIL  # a real XL430 refuses torque until rebooted
            new_values[f.name] = value
        for name, value in new_values.items():
            if name == "operating_mode" and value == 3 and m.get("operating_mode") != 3:
                # position mode reports one turn: the multi-turn count is dropped as on a real XL430
                m.position %= TICKS_PER_REV
                m.put("present_position", round(m.position))
            m.put(name, value)
        return 0

    def _handle_sync(self, packet: Packet) -> list[tuple[bytes, float]]:
        p = packet.params
        if not packet.crc_ok or len(p) < 4 or packet.dxl_id != BROADCAST_ID:
            if not packet.crc_ok:
                self.crc_errors_received += 1
            return []
        addr, length = int.from_bytes(p[0:2], "little"), int.from_bytes(p[2:4], "little")
        rest = p[4:]
        out: list[tuple[bytes, float]] = []
        if packet.instruction == INST_SYNC_READ:
            for dxl_id in rest:
                for m in self._motors.values():
                    if m.motor_id != dxl_id:
                        continue
                    if addr + length > TABLE_SIZE:
                        out.extend(self._reply(m, ERR_ACCESS, b""))
                    else:
                        out.extend(self._reply(m, 0, bytes(m.table[addr : addr + length])))
            return out
        # SYNC_WRITE: [id, data(length)] * n, no status packets
        step = 1 + length
        for i in range(0, len(rest) - step + 1, step):
            dxl_id, data = rest[i], rest[i + 1 : i + step]
            for m in self._motors.values():
                if m.motor_id == dxl_id:
                    self._write(m, addr, data)
        return out


def _main() -> None:  # pragma: no cover - manual use
    import argparse

    parser = argparse.ArgumentParser(description="Emulate an XL430-W250-T on a pseudo-terminal")
    parser.add_argument("--id", type=int, default=1)
    parser.add_argument("--obstacle-ticks", type=float, default=None)
    args = parser.parse_args()
    with XL430Emulator((args.id,), physics=MotorPhysics(obstacle_ticks=args.obstacle_ticks)) as emu:
        print(emu.port, flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            while True:
                time.sleep(1.0)


if __name__ == "__main__":  # pragma: no cover
    _main()
