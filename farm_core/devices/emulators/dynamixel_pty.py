"""An XL430-W250-T emulator on a pseudo-terminal that answers real DYNAMIXEL protocol 2.0 packets.

The emulator opens a pty pair (master kept here, slave path handed to the driver as its serial port) and
runs a thread that parses instruction packets from the byte stream and answers with status packets:

- framing (:mod:`.dynamixel_protocol`): header ``FF FF FD 00``, ID, 16-bit length, instruction,
  parameters, CRC-16, byte stuffing inside instruction/parameters;
- instructions (here): PING, READ, WRITE, SYNC_READ, SYNC_WRITE, REBOOT (others answer "instruction error");
- the XL430-W250-T control table (:mod:`.xl430_control_table`; EEPROM writable only with torque off,
  read-only fields refused, see :class:`~.xl430_motor.Motor`);
- motor dynamics (:mod:`.xl430_motor`): first-order position tracking with the profile/velocity limit, an
  optional object that blocks closing (ticks increasing) and makes the present load rise, capped by the
  PWM limit;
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

from farm_core.devices.emulators.dynamixel_protocol import (
    BROADCAST_ID,
    ERR_ACCESS,
    ERR_CRC,
    ERR_DATA_LENGTH,
    ERR_INSTRUCTION,
    ERRBIT_ALERT,
    INST_PING,
    INST_READ,
    INST_REBOOT,
    INST_SYNC_READ,
    INST_SYNC_WRITE,
    INST_WRITE,
    Packet,
    PacketParser,
    encode_status,
)
from farm_core.devices.emulators.xl430_control_table import TABLE_SIZE, XL430_MODEL_NUMBER
from farm_core.devices.emulators.xl430_motor import FaultMode, Motor, MotorPhysics

log = logging.getLogger(__name__)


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
        self._motors: dict[int, Motor] = {}
        for mid in motor_ids:
            self._motors[mid] = Motor(mid, physics or MotorPhysics(), initial_position)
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
        """Raise hardware-error bits (e.g. :data:`~.xl430_control_table.HW_ERR_OVERLOAD`): the motor drops
        torque like a real one."""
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

    def _select(self, motor_id: int | None) -> list[Motor]:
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

    def _reply(self, m: Motor, error: int, params: bytes) -> list[tuple[bytes, float]]:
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

    def _execute(self, m: Motor, packet: Packet) -> tuple[int, bytes]:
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
            return m.write(addr, p[2:]), b""
        if packet.instruction == INST_REBOOT:
            m.reboot()
            return 0, b""
        return ERR_INSTRUCTION, b""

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
                    m.write(addr, data)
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
