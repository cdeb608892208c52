"""The Actuated UMI gripper's DYNAMIXEL XL430-W250-T through dynamixel-sdk (protocol 2.0).

On connect the driver pings the motor, checks its model, writes the configuration (return delay time,
operating mode, PWM limit = the squeeze cap, position PID gains, profile velocity) with torque off, sets
the goal to the present position and (by default) enables torque. A polling thread reads the contiguous
block Profile Velocity..Present Position (addresses 112..135) in one READ at ``poll_rate_hz`` (~50 Hz)
and publishes :class:`GripperState`. Every bus transaction is retried; a transaction that still fails
raises :class:`CommunicationError` naming the port, the motor and what to check. A fault seen by the
polling thread is kept in :attr:`DynamixelGripper.fault`: the driver then tries to switch torque off,
stops publishing, and every later command or read raises that fault, so a controller fails safe.
``disconnect()`` switches torque off (the springs open the fingers).
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from farm_core.calibration.width_map import WidthMap
from farm_core.clock import Clock
from farm_core.devices.interfaces import Gripper
from farm_core.devices.samples import GripperState
from farm_core.errors import CalibrationError, CommunicationError, ConfigurationError, DeviceError

log = logging.getLogger(__name__)

T = TypeVar("T")

# XL430-W250-T control table addresses (protocol 2.0) and sizes
ADDR_MODEL_NUMBER = 0
ADDR_RETURN_DELAY_TIME = 9
ADDR_OPERATING_MODE = 11
ADDR_PWM_LIMIT = 36
ADDR_MAX_POSITION_LIMIT = 48
ADDR_MIN_POSITION_LIMIT = 52
ADDR_TORQUE_ENABLE = 64
ADDR_HARDWARE_ERROR_STATUS = 70
ADDR_POSITION_D_GAIN = 80
ADDR_POSITION_I_GAIN = 82
ADDR_POSITION_P_GAIN = 84
ADDR_PROFILE_VELOCITY = 112
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_LOAD = 126
ADDR_PRESENT_VELOCITY = 128
ADDR_PRESENT_POSITION = 132
#: the block read by the polling thread: Profile Velocity (112) .. Present Position (132..135)
POLL_BLOCK_START = ADDR_PROFILE_VELOCITY
POLL_BLOCK_LENGTH = ADDR_PRESENT_POSITION + 4 - ADDR_PROFILE_VELOCITY
#: the block Torque Enable (64) .. Hardware Error Status (70), read every ``status_every`` polls
STATUS_BLOCK_START = ADDR_TORQUE_ENABLE
STATUS_BLOCK_LENGTH = ADDR_HARDWARE_ERROR_STATUS + 1 - ADDR_TORQUE_ENABLE

XL430_W250_MODEL_NUMBER = 1060
OPERATING_MODE_VALUES = {"position": 3, "extended_position": 4}
PWM_LIMIT_MAX = 885
PROFILE_VELOCITY_RPM_PER_UNIT = 0.229
RETURN_DELAY_US_PER_UNIT = 2
HARDWARE_ERROR_BITS = {
    0x01: "input voltage out of range",
    0x04: "overheating",
    0x08: "motor encoder",
    0x10: "electrical shock",
    0x20: "overload",
}

#: nominal map of the Actuated UMI belt drive before calibration: 0.09 m open, ticks grow when closing
NOMINAL_WIDTH_MAP = WidthMap(ticks_at_zero=3400.0, ticks_per_m=-30000.0, min_width_m=0.0, max_width_m=0.09)


class WidthMapSettings(BaseModel):
    """An inline width<->ticks map (instead of a calibration file)."""

    model_config = ConfigDict(extra="forbid")

    ticks_at_zero: float
    ticks_per_m: float
    min_width_m: float = 0.0
    max_width_m: float = 0.09


class DynamixelSettings(BaseModel):
    """``[devices.gripper]`` settings of the ``dynamixel`` driver.

        ``pwm_limit`` (0..885, units of 0.113 %) caps the motor's output and so the squeeze force;
        ``profile_velocity_rpm`` 0 means the motor's velocity limit; ``latency_timer_ms`` is the USB adapter's
    latency timer (FTDI default 16 ms), from which a status packet's timeout follows as in the SDK
    (``2 * latency + 2 ms`` plus the bytes' transfer time); ``width_calibration`` is the JSON written
        by ``farm calibrate width`` (a missing file is an error; omit it to use ``width_map`` or the nominal map).
    """

    model_config = ConfigDict(extra="forbid")

    port: str = "/dev/ttyUSB0"
    baudrate: int = 57600
    motor_id: int = Field(default=1, ge=0, le=252)
    operating_mode: Literal["position", "extended_position"] = "extended_position"
    profile_velocity_rpm: float = Field(default=0.0, ge=0.0, le=7000.0)
    position_p_gain: int = Field(default=800, ge=0, le=16383)
    position_i_gain: int = Field(default=0, ge=0, le=16383)
    position_d_gain: int = Field(default=0, ge=0, le=16383)
    pwm_limit: int = Field(default=PWM_LIMIT_MAX, ge=0, le=PWM_LIMIT_MAX)
    return_delay_time_us: int = Field(default=0, ge=0, le=508)
    latency_timer_ms: float = Field(default=16.0, ge=1.0, le=1000.0)
    poll_rate_hz: float = Field(default=50.0, gt=0.0, le=500.0)
    retries: int = Field(default=3, ge=1, le=20)
    status_every: int = Field(default=10, ge=1)
    torque_on_connect: bool = True
    width_calibration: str | None = None
    width_map: WidthMapSettings | None = None


@dataclass(frozen=True)
class PollBlock:
    """One decoded read of the poll block (raw motor units)."""

    profile_velocity: int
    goal_position_ticks: int
    present_load: int
    present_velocity: int
    present_position_ticks: int


def _signed(value: int, size: int) -> int:
    bits = 8 * size
    return value - (1 << bits) if value & (1 << (bits - 1)) else value


def _le(data: list[int] | bytes, offset: int, size: int, signed: bool = False) -> int:
    value = int.from_bytes(bytes(data[offset : offset + size]), "little")
    return _signed(value, size) if signed else value


def decode_poll_block(data: list[int] | bytes) -> PollBlock:
    """Decode the ``POLL_BLOCK_LENGTH`` bytes read from ``POLL_BLOCK_START``."""
    if len(data) != POLL_BLOCK_LENGTH:
        raise CommunicationError(f"DYNAMIXEL poll block has {len(data)} bytes, expected {POLL_BLOCK_LENGTH}")
    base = POLL_BLOCK_START
    return PollBlock(
        profile_velocity=_le(data, ADDR_PROFILE_VELOCITY - base, 4),
        goal_position_ticks=_le(data, ADDR_GOAL_POSITION - base, 4, signed=True),
        present_load=_le(data, ADDR_PRESENT_LOAD - base, 2, signed=True),
        present_velocity=_le(data, ADDR_PRESENT_VELOCITY - base, 4, signed=True),
        present_position_ticks=_le(data, ADDR_PRESENT_POSITION - base, 4, signed=True),
    )


def load_width_map(path: str | Path) -> WidthMap:
    """Load a width calibration JSON (``farm calibrate width``); raises CalibrationError if unusable."""
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"width calibration '{p}' does not exist: run 'farm calibrate width' for this gripper")
    try:
        data = json.loads(p.read_text())
        src = data.get("result", data)  # a flow record ({"result": {...}}) or a bare fit result
        wm = src.get("width_map", src)
        return WidthMap(
            ticks_at_zero=float(wm["ticks_at_zero"]),
            ticks_per_m=float(wm["ticks_per_m"]),
            min_width_m=float(wm.get("min_width_m", 0.0)),
            max_width_m=float(wm.get("max_width_m", 0.09)),
        )
    except (ValueError, KeyError, TypeError) as err:
        raise CalibrationError(
            f"width calibration '{p}' is unreadable ({err}): run 'farm calibrate width' again"
        ) from err


class _LatencyPort(PortHandler):
    """dynamixel-sdk's port with the adapter's latency timer configurable (the SDK hard-codes 16 ms)."""

    def __init__(self, port_name: str, latency_timer_ms: float) -> None:
        super().__init__(port_name)
        self.latency_timer_ms = latency_timer_ms

    def setPacketTimeout(self, packet_length: int) -> None:
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + 2.0 * self.latency_timer_ms + 2.0


class DynamixelGripper(Gripper):
    """The gripper motor on a U2D2 (or any TTL adapter) at ``settings.port``."""

    def __init__(
        self,
        name: str,
        settings: DynamixelSettings | None = None,
        width_map: WidthMap | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.settings = settings or DynamixelSettings()
        super().__init__(name, width_map or NOMINAL_WIDTH_MAP, clock)
        self._bus_lock = threading.RLock()
        self._port: Any = None
        self._ph: Any = None
        self._poll_thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._paused = threading.Event()
        self._poll_lock = threading.RLock()
        self._fault: DeviceError | None = None
        self._port_error: CommunicationError | None = None
        self._torque_enabled = False
        self._goal_ticks = 0
        self._seq = 0
        self.retry_count = 0  #: tries that failed and were repeated (all transactions, all threads)
        self.poll_count = 0

    # -- construction -----------------------------------------------------------------------------------
    @classmethod
    def from_settings(cls, name: str, settings: dict[str, Any]) -> DynamixelGripper:
        """Build from a rig file's ``[devices.gripper]`` table (validated; unknown fields are errors)."""
        try:
            cfg = DynamixelSettings.model_validate(settings)
        except ValidationError as err:
            from farm_core.rig.config import format_validation_error

            raise ConfigurationError(format_validation_error(f"devices.gripper ({name}): ", err)) from err
        if cfg.width_calibration is not None:
            wmap = load_width_map(cfg.width_calibration)
        elif cfg.width_map is not None:
            wmap = WidthMap(**cfg.width_map.model_dump())
        else:
            wmap = NOMINAL_WIDTH_MAP
        return cls(name, cfg, wmap)

    # -- properties ---------------------------------------------------------------------------------------
    @property
    def fault(self) -> DeviceError | None:
        """The fault that stopped the polling thread, or None."""
        return self._fault

    @property
    def load_sign(self) -> float:
        """+1 when ticks grow while closing (the map's ticks_per_m < 0), so that the load is positive closing."""
        return 1.0 if self.width_map.ticks_per_m < 0 else -1.0

    def _where(self) -> str:
        s = self.settings
        return f"gripper '{self.name}' (DYNAMIXEL id {s.motor_id} on {s.port} at {s.baudrate} baud)"

    # -- bus access ---------------------------------------------------------------------------------------
    def _transact(self, what: str, fn: Callable[[], tuple[T, int, int]]) -> T:
        """Run one SDK transaction with retries; returns its value or raises CommunicationError/DeviceError."""
        last = ""
        for attempt in range(self.settings.retries):
            with self._bus_lock:
                if self._port is None:
                    raise CommunicationError(f"{self._where()}: port is closed: connect() first")
                if self._port_error is not None:
                    raise self._port_error
                try:
                    value, result, error = fn()
                except Exception as err:  # pyserial/termios errors when the adapter is unplugged
                    self._port.is_using = False  # the SDK leaves its busy flag set when the port raises
                    self._port_error = CommunicationError(
                        f"{self._where()}: serial port failed during {what} ({type(err).__name__}: {err}): "
                        "the USB/TTL adapter was unplugged or lost power; reconnect it and reconnect the gripper"
                    )
                    raise self._port_error from err
            if result == COMM_SUCCESS:
                with self._bus_lock:
                    self.retry_count += attempt
                if error:
                    self._raise_packet_error(what, error)
                return value
            last = self._ph.getTxRxResult(result)
        raise CommunicationError(
            f"{self._where()}: {what} failed after {self.settings.retries} tries ({last}): check the 12 V supply, "
            "the TTL cable and U2D2, the baud rate and motor ID (scan with DYNAMIXEL Wizard), "
            "and that no other program holds the port"
        )

    def _raise_packet_error(self, what: str, error: int) -> None:
        if error & 0x80:
            bits = self._read_hardware_error()
            names = ", ".join(v for k, v in HARDWARE_ERROR_BITS.items() if bits & k) or f"status 0x{bits:02x}"
            raise DeviceError(
                f"{self._where()}: hardware error ({names}) during {what}; the motor dropped torque. Remove the "
                "cause (blocked fingers, supply voltage), then reboot the motor (power-cycle or reconnect)"
            )
        raise DeviceError(f"{self._where()}: {what} refused: {self._ph.getRxPacketError(error)}")

    def _read_hardware_error(self) -> int:
        s = self.settings
        with self._bus_lock, contextlib.suppress(Exception):
            value, result, _ = self._ph.read1ByteTxRx(self._port, s.motor_id, ADDR_HARDWARE_ERROR_STATUS)
            if result == 0:
                return int(value)
        return 0

    def _write(self, what: str, address: int, size: int, value: int) -> None:
        s = self.settings
        raw = value & ((1 << (8 * size)) - 1)
        fns = {1: self._ph.write1ByteTxRx, 2: self._ph.write2ByteTxRx, 4: self._ph.write4ByteTxRx}
        fn = fns[size]

        def call() -> tuple[None, int, int]:
            result, error = fn(self._port, s.motor_id, address, raw)
            return None, result, error

        self._transact(what, call)

    def _read(self, what: str, address: int, length: int) -> list[int]:
        s = self.settings

        def call() -> tuple[list[int], int, int]:
            data, result, error = self._ph.readTxRx(self._port, s.motor_id, address, length)
            return list(data), result, error

        data = self._transact(what, call)
        if len(data) != length:
            raise CommunicationError(f"{self._where()}: {what} returned {len(data)} bytes, expected {length}")
        return data

    # -- lifecycle ----------------------------------------------------------------------------------------
    def _connect(self) -> None:
        s = self.settings
        self._fault = None
        self._port_error = None
        self._paused.clear()
        port = _LatencyPort(s.port, s.latency_timer_ms)
        try:
            opened = port.openPort()
        except Exception as err:
            raise CommunicationError(
                f"{self._where()}: cannot open serial port {s.port} ({err}): check that the U2D2 is plugged in, "
                "the path (ls /dev/ttyUSB* /dev/serial/by-id), and that you are in the 'dialout' group"
            ) from err
        if not opened or not port.setBaudRate(s.baudrate):
            with contextlib.suppress(Exception):
                port.closePort()
            raise CommunicationError(f"{self._where()}: cannot open {s.port} at {s.baudrate} baud")
        self._port, self._ph = port, PacketHandler(2.0)
        try:
            self._configure()
        except Exception:
            self._close_port()
            raise
        self._stop.clear()
        self._poll_once()
        self._poll_thread = threading.Thread(target=self._poll_loop, name=f"dxl-poll-{self.name}", daemon=True)
        self._poll_thread.start()

    def _configure(self) -> None:
        s = self.settings

        def ping() -> tuple[int, int, int]:
            model, result, error = self._ph.ping(self._port, s.motor_id)
            return int(model), int(result), int(error)

        model = self._transact("ping", ping)
        if model != XL430_W250_MODEL_NUMBER:
            raise DeviceError(
                f"{self._where()}: found model number {model}, expected XL430-W250 ({XL430_W250_MODEL_NUMBER}): "
                "check motor_id in the rig file"
            )
        self._write("torque off", ADDR_TORQUE_ENABLE, 1, 0)
        self._torque_enabled = False
        # EEPROM (torque must be off)
        self._write("return delay time", ADDR_RETURN_DELAY_TIME, 1, s.return_delay_time_us // RETURN_DELAY_US_PER_UNIT)
        self._write("operating mode", ADDR_OPERATING_MODE, 1, OPERATING_MODE_VALUES[s.operating_mode])
        self._write("PWM limit", ADDR_PWM_LIMIT, 2, s.pwm_limit)
        # RAM
        self._write("position D gain", ADDR_POSITION_D_GAIN, 2, s.position_d_gain)
        self._write("position I gain", ADDR_POSITION_I_GAIN, 2, s.position_i_gain)
        self._write("position P gain", ADDR_POSITION_P_GAIN, 2, s.position_p_gain)
        profile = round(s.profile_velocity_rpm / PROFILE_VELOCITY_RPM_PER_UNIT)
        self._write("profile velocity", ADDR_PROFILE_VELOCITY, 4, profile)
        present = _le(self._read("present position", ADDR_PRESENT_POSITION, 4), 0, 4, signed=True)
        self._write("goal position", ADDR_GOAL_POSITION, 4, present)
        self._goal_ticks = present
        if s.torque_on_connect:
            self._write("torque on", ADDR_TORQUE_ENABLE, 1, 1)
            self._torque_enabled = True

    def _close_port(self) -> None:
        with self._bus_lock:
            if self._port is not None:
                with contextlib.suppress(Exception):
                    self._port.closePort()
            self._port = None

    def _disconnect(self) -> None:
        self._stop.set()
        if self._poll_thread is not None:
            self._poll_thread.join(timeout=2.0)
            self._poll_thread = None
        try:
            if self._port is not None:
                self._write("torque off", ADDR_TORQUE_ENABLE, 1, 0)
                self._torque_enabled = False
        except DeviceError as err:
            log.warning("%s: could not switch torque off on disconnect: %s", self.name, err)
        finally:
            self._close_port()

    # -- polling -----------------------------------------------------------------------------------------
    def _poll_once(self) -> None:
        block = decode_poll_block(self._read("state read", POLL_BLOCK_START, POLL_BLOCK_LENGTH))
        if self.poll_count % self.settings.status_every == 0:
            status = self._read("status read", STATUS_BLOCK_START, STATUS_BLOCK_LENGTH)
            self._torque_enabled = status[0] == 1
            hw = status[ADDR_HARDWARE_ERROR_STATUS - STATUS_BLOCK_START]
            if hw:
                names = ", ".join(v for k, v in HARDWARE_ERROR_BITS.items() if hw & k)
                raise DeviceError(f"{self._where()}: hardware error ({names}); reboot the motor")
        self.poll_count += 1
        self._seq += 1
        self._publish(
            GripperState(
                t_ns=self.clock.now_ns(),
                present_position_ticks=block.present_position_ticks,
                goal_position_ticks=block.goal_position_ticks,
                present_load=self.load_sign * block.present_load,
                width_m=self.width_map.width_m(block.present_position_ticks),
                torque_enabled=self._torque_enabled,
                seq=self._seq,
            )
        )

    def _poll_loop(self) -> None:
        period = 1.0 / self.settings.poll_rate_hz
        next_t = time.monotonic() + period
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            next_t = max(next_t + period, time.monotonic() - period)
            with self._poll_lock:
                if self._paused.is_set():
                    continue
                try:
                    self._poll_once()
                except DeviceError as err:
                    self._enter_fault(err)
                    return

    def pause_polling(self) -> None:
        """Stop publishing states (the bus stays free for other transactions) until :meth:`resume_polling`.

        Returns after any poll in flight has published, so no state arrives after this call.
        """
        self._paused.set()
        with self._poll_lock:
            pass

    def resume_polling(self) -> None:
        self._paused.clear()

    def _enter_fault(self, err: DeviceError) -> None:
        """Keep ``err``, try to leave the motor without torque, and stop publishing."""
        log.error("%s: %s", self.name, err)
        self._fault = err
        try:
            self._write("torque off after fault", ADDR_TORQUE_ENABLE, 1, 0)
            self._torque_enabled = False
        except DeviceError as off_err:
            log.error("%s: torque off after fault failed too: %s", self.name, off_err)

    def _check(self) -> None:
        self.require_connected()
        if self._fault is not None:
            raise type(self._fault)(f"{self._fault} (the gripper is in a fault state: reconnect it)")

    # -- reads overriding the base so that a fault surfaces at once ---------------------------------------
    def read(self, timeout_s: float = 1.0) -> GripperState:
        """Block for the next state; raises the polling fault when there is one."""
        self._check()
        try:
            return super().read(timeout_s)
        except DeviceError:
            self._check()
            raise

    def read_latest(self, max_age_s: float) -> GripperState:
        """The newest state; after a fault no new states arrive, so this goes stale (StaleSampleError)."""
        return super().read_latest(max_age_s)

    # -- Gripper interface ------------------------------------------------------------------------------
    def set_torque(self, enabled: bool) -> None:
        """Enable or disable torque; enabling first sets the goal to the present position (no jump)."""
        self._check()
        with self._poll_lock:  # no poll in between: its status read would overwrite the new torque state
            if enabled and not self._torque_enabled:
                present = self.present_position()
                self._write("goal position", ADDR_GOAL_POSITION, 4, present)
                self._goal_ticks = present
            self._write("torque enable", ADDR_TORQUE_ENABLE, 1, 1 if enabled else 0)
            self._torque_enabled = enabled

    def set_goal_position(self, ticks: int) -> None:
        self._check()
        self._write("goal position", ADDR_GOAL_POSITION, 4, int(ticks))
        self._goal_ticks = int(ticks)

    def present_position(self) -> int:
        self._check()
        return _le(self._read("present position", ADDR_PRESENT_POSITION, 4), 0, 4, signed=True)

    def present_load(self) -> float:
        self._check()
        return self.load_sign * _le(self._read("present load", ADDR_PRESENT_LOAD, 2), 0, 2, signed=True)

    def set_pwm_limit(self, pwm_limit: int) -> None:
        """Change the squeeze cap (0..885); the PWM limit is in EEPROM, so torque is cycled off and on."""
        self._check()
        if not 0 <= pwm_limit <= PWM_LIMIT_MAX:
            raise ConfigurationError(f"pwm_limit must be within 0..{PWM_LIMIT_MAX}, got {pwm_limit}")
        with self._poll_lock:
            was_on = self._torque_enabled
            if was_on:
                self._write("torque off", ADDR_TORQUE_ENABLE, 1, 0)
                self._torque_enabled = False
            self._write("PWM limit", ADDR_PWM_LIMIT, 2, pwm_limit)
            if was_on:
                self.set_torque(True)

    def reboot(self) -> None:
        """Reboot the motor (clears a hardware error); reconfigures it and clears the fault."""
        self.require_connected()
        s = self.settings

        def call() -> tuple[None, int, int]:
            result, error = self._ph.reboot(self._port, s.motor_id)
            return None, result, error & 0x7F

        self._stop.set()
        if self._poll_thread is not None:
            self._poll_thread.join(timeout=2.0)
        self._transact("reboot", call)
        self._fault = None
        self._configure()
        self._stop.clear()
        self._poll_thread = threading.Thread(target=self._poll_loop, name=f"dxl-poll-{self.name}", daemon=True)
        self._poll_thread.start()
