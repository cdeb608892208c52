"""The XL430-W250-T control table (from its e-manual): every field's address, size, access, default and
range, the operating modes and the motor's units."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

#: Hardware Error Status (address 70) bits
HW_ERR_INPUT_VOLTAGE = 0x01
HW_ERR_OVERHEATING = 0x04
HW_ERR_ENCODER = 0x08
HW_ERR_ELECTRICAL_SHOCK = 0x10
HW_ERR_OVERLOAD = 0x20


class Access(Enum):
    """Whether a field may be written."""

    R = "R"
    RW = "RW"


@dataclass(frozen=True)
class Field:
    """One field of the control table (``minimum`` / ``maximum``: the range a write must be in)."""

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


def to_unsigned(value: int, size: int) -> int:
    """``value`` as the unsigned ``size``-byte integer the table stores."""
    return value & ((1 << (8 * size)) - 1)


def to_signed(value: int, size: int) -> int:
    """A stored unsigned ``size``-byte integer as the signed value it encodes."""
    bits = 8 * size
    return value - (1 << bits) if value & (1 << (bits - 1)) else value
