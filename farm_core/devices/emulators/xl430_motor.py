"""One emulated XL430-W250-T: its control table, the rules a write must pass, the injected faults, and the
motor dynamics (first-order position tracking under the profile/velocity limit, an optional object that
blocks closing and makes the present load rise, capped by the PWM limit)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import Enum

from farm_core.devices.emulators.dynamixel_protocol import (
    ERR_ACCESS,
    ERR_DATA_LENGTH,
    ERR_DATA_LIMIT,
    ERR_DATA_RANGE,
    ERR_RESULT_FAIL,
)
from farm_core.devices.emulators.xl430_control_table import (
    EXTENDED_POSITION_LIMIT,
    FIELDS_BY_NAME,
    OPERATING_MODES,
    PWM_MAX,
    RPM_PER_VELOCITY_UNIT,
    TABLE_SIZE,
    TICKS_PER_REV,
    XL430_FIELDS,
    Access,
    to_signed,
    to_unsigned,
)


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


class Motor:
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
        """Store ``value`` in field ``name``."""
        f = FIELDS_BY_NAME[name]
        self.table[f.address : f.address + f.size] = to_unsigned(int(value), f.size).to_bytes(f.size, "little")

    def get(self, name: str) -> int:
        """The value of field ``name`` (signed where the field is)."""
        f = FIELDS_BY_NAME[name]
        raw = int.from_bytes(self.table[f.address : f.address + f.size], "little")
        return to_signed(raw, f.size) if f.signed else raw

    @property
    def motor_id(self) -> int:
        """The ID register."""
        return self.table[7]

    # -- dynamics ---------------------------------------------------------------------------------------
    def max_velocity_ticks_s(self) -> float:
        """The speed limit in ticks/s: the Velocity Limit, or the Profile Velocity when lower and set."""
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
        """Run the dynamics up to ``now`` (``time.monotonic``) and update the present-value registers."""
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
        """The REBOOT instruction: RAM back to its defaults, EEPROM and position kept."""
        motor_id = self.motor_id
        eeprom = bytes(self.table[:64])
        self._reset_table(motor_id)
        self.table[:64] = eeprom  # EEPROM survives a reboot
        self.put("present_position", round(self.position))

    def write(self, addr: int, data: bytes) -> int:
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
            if f.eeprom and self.get("torque_enable") == 1:
                return ERR_ACCESS  # EEPROM is locked while torque is on
        new_values: dict[str, int] = {}
        for f in touched:
            raw = int.from_bytes(data[f.address - addr : f.address - addr + f.size], "little")
            value = to_signed(raw, f.size) if f.signed else raw
            if f.minimum is not None and f.maximum is not None and not f.minimum <= value <= f.maximum:
                return ERR_DATA_RANGE
            if f.name == "operating_mode" and value not in OPERATING_MODES:
                return ERR_DATA_RANGE
            if f.name == "goal_position":
                mode = self.get("operating_mode")
                if mode == 3 and not self.get("min_position_limit") <= value <= self.get("max_position_limit"):
                    return ERR_DATA_LIMIT
                if mode == 4 and abs(value) > EXTENDED_POSITION_LIMIT:
                    return ERR_DATA_LIMIT
            if f.name == "torque_enable" and value == 1 and self.get("hardware_error_status"):
                return ERR_RESULT_FAIL  # a real XL430 refuses torque until rebooted
            new_values[f.name] = value
        for name, value in new_values.items():
            if name == "operating_mode" and value == 3 and self.get("operating_mode") != 3:
                # position mode reports one turn: the multi-turn count is dropped as on a real XL430
                self.position %= TICKS_PER_REV
                self.put("present_position", round(self.position))
            self.put(name, value)
        return 0
