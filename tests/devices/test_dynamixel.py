"""The DYNAMIXEL driver through dynamixel-sdk against the XL430 emulator on a pty (real protocol 2.0 bytes)."""

from __future__ import annotations

import os
import random
import time
from collections.abc import Iterator

import pytest
from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, GroupSyncWrite, PacketHandler, PortHandler

from farm_core.devices.dynamixel import (
    ADDR_GOAL_POSITION,
    ADDR_PRESENT_POSITION,
    DynamixelGripper,
    DynamixelSettings,
)
from farm_core.devices.emulators.dynamixel_protocol import (
    INST_PING,
    INST_READ,
    PacketParser,
    crc16,
    decode_packet,
    encode_instruction,
    encode_status,
    stuff,
    unstuff,
)
from farm_core.devices.emulators.dynamixel_pty import XL430Emulator
from farm_core.devices.emulators.xl430_control_table import HW_ERR_OVERLOAD
from farm_core.devices.emulators.xl430_motor import FaultMode, MotorPhysics
from farm_core.errors import CommunicationError, ConfigurationError, DeviceError, StaleSampleError


@pytest.fixture
def emulator() -> Iterator[XL430Emulator]:
    with XL430Emulator(initial_position=700) as emu:
        yield emu


@pytest.fixture
def gripper(emulator: XL430Emulator) -> Iterator[DynamixelGripper]:
    g = DynamixelGripper.from_settings("test.gripper", {"port": emulator.port, "latency_timer_ms": 100, "retries": 2})
    with g:
        yield g


def wait_until(pred: object, timeout_s: float = 3.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():  # type: ignore[operator]
            return True
        time.sleep(0.01)
    return False


# -- framing ----------------------------------------------------------------------------------------------


def test_ping_packet_matches_the_e_manual_example() -> None:
    # e-manual, protocol 2.0 "Ping" example: ID 1 -> FF FF FD 00 01 03 00 01 19 4E
    assert encode_instruction(1, INST_PING) == bytes.fromhex("FFFFFD0001030001194E")
    assert crc16(bytes.fromhex("FFFFFD00010300 01".replace(" ", ""))) == 0x4E19


def test_crc_and_stuffing_agree_with_the_sdk() -> None:
    ph = PacketHandler(2.0)
    rng = random.Random(3)
    for _ in range(300):
        body = bytes(rng.choice([0xFF, 0xFD, 0x00, rng.randrange(256)]) for _ in range(rng.randrange(1, 24)))
        assert unstuff(stuff(body)) == body
        assert crc16(body) == ph.updateCRC(0, list(body), len(body))
        tx = [0xFF, 0xFF, 0xFD, 0x00, 1, (len(body) + 3) & 0xFF, 0, 0x03, *body, 0, 0] + [0] * 64
        out = ph.addStuffing(tx)
        length = out[5] | (out[6] << 8)
        assert bytes(out[7 : 7 + length - 2]) == stuff(bytes([0x03]) + body)


def test_stuffed_status_packet_round_trips_through_the_parser() -> None:
    params = bytes([0xFF, 0xFF, 0xFD, 0x10])
    raw = encode_status(1, 0, params)
    assert bytes([0xFF, 0xFF, 0xFD, 0xFD]) in raw[7:]
    packet = decode_packet(raw)
    assert packet.crc_ok and packet.params == bytes([0]) + params
    parser = PacketParser()
    got = parser.feed(b"\x00\x13" + raw[:5]) + parser.feed(raw[5:])  # garbage and a split packet
    assert len(got) == 1 and got[0].params == bytes([0]) + params


# -- the SDK talking to the emulator ----------------------------------------------------------------------


def test_sdk_ping_read_write_sync_read_and_sync_write(emulator: XL430Emulator) -> None:
    port = PortHandler(emulator.port)
    assert port.openPort() and port.setBaudRate(57600)
    ph = PacketHandler(2.0)
    try:
        model, result, error = ph.ping(port, 1)
        assert (model, result, error) == (1060, COMM_SUCCESS, 0)
        _, result, _ = ph.ping(port, 7)
        assert result != COMM_SUCCESS  # nobody at id 7
        value, result, error = ph.read1ByteTxRx(port, 1, 11)
        assert (value, result, error) == (3, COMM_SUCCESS, 0)  # position mode by default
        # EEPROM is writable with torque off, locked with torque on (access error 7)
        assert ph.write1ByteTxRx(port, 1, 11, 4) == (COMM_SUCCESS, 0)
        assert ph.write1ByteTxRx(port, 1, 64, 1) == (COMM_SUCCESS, 0)
        assert ph.write1ByteTxRx(port, 1, 11, 3) == (COMM_SUCCESS, 7)
        # present position is read-only
        assert ph.write4ByteTxRx(port, 1, ADDR_PRESENT_POSITION, 5)[1] == 7
        # sync write of goal position, sync read of present position
        sw = GroupSyncWrite(port, ph, ADDR_GOAL_POSITION, 4)
        assert sw.addParam(1, list((1500).to_bytes(4, "little")))
        assert sw.txPacket() == COMM_SUCCESS
        assert wait_until(lambda: abs(emulator.position() - 1500) < 2)
        sr = GroupSyncRead(port, ph, ADDR_PRESENT_POSITION, 4)
        assert sr.addParam(1)
        assert sr.txRxPacket() == COMM_SUCCESS
        assert abs(sr.getData(1, ADDR_PRESENT_POSITION, 4) - 1500) <= 2
        # reboot: torque back off, EEPROM kept
        assert ph.reboot(port, 1) == (COMM_SUCCESS, 0)
        assert emulator.register("torque_enable") == 0
        assert emulator.register("operating_mode") == 4
    finally:
        port.closePort()
    assert INST_READ in {inst for _, inst in emulator.log}


# -- the driver --------------------------------------------------------------------------------------------


def test_connect_writes_the_configuration(emulator: XL430Emulator) -> None:
    settings = {
        "port": emulator.port,
        "operating_mode": "position",
        "pwm_limit": 500,
        "position_p_gain": 900,
        "position_i_gain": 10,
        "position_d_gain": 20,
        "profile_velocity_rpm": 22.9,
        "return_delay_time_us": 20,
    }
    with DynamixelGripper.from_settings("g", settings):
        assert emulator.register("operating_mode") == 3
        assert emulator.register("pwm_limit") == 500
        assert emulator.register("position_p_gain") == 900
        assert emulator.register("position_i_gain") == 10
        assert emulator.register("position_d_gain") == 20
        assert emulator.register("profile_velocity") == 100
        assert emulator.register("return_delay_time") == 10
        assert emulator.register("torque_enable") == 1
        assert emulator.register("goal_position") == 700  # the goal starts at the present position
    assert emulator.register("torque_enable") == 0  # torque off on disconnect


def test_polling_publishes_states_at_about_50_hz(gripper: DynamixelGripper) -> None:
    first = gripper.read(timeout_s=1.0)
    n0 = gripper.sample_count
    time.sleep(1.0)
    rate = gripper.sample_count - n0
    assert 38 <= rate <= 60, rate
    last = gripper.read(timeout_s=1.0)
    assert last.seq > first.seq and last.t_ns > first.t_ns
    assert last.torque_enabled and last.present_position_ticks == 700
    assert last.width_m == pytest.approx(gripper.width_map.width_m(700))


def test_width_command_moves_the_motor_and_the_state_follows(
    gripper: DynamixelGripper, emulator: XL430Emulator
) -> None:
    goal = gripper.set_width(0.03)
    assert emulator.register("goal_position") == goal
    assert wait_until(lambda: abs(gripper.read().present_position_ticks - goal) <= 2)
    assert gripper.width() == pytest.approx(0.03, abs=1e-4)
    state = gripper.read()
    assert state.goal_position_ticks == goal
    assert abs(state.present_load) < 50


def test_blocked_fingers_raise_the_load_capped_by_the_pwm_limit(
    gripper: DynamixelGripper, emulator: XL430Emulator
) -> None:
    obstacle = gripper.width_map.ticks(0.04)
    emulator.set_obstacle(obstacle)
    gripper.set_width(0.0)
    assert wait_until(lambda: gripper.read().present_load > 500)
    squeezed = gripper.read()
    assert squeezed.present_position_ticks < gripper.width_map.ticks(0.0)  # the object stopped the fingers
    assert squeezed.width_m > 0.035
    gripper.set_pwm_limit(300)  # the squeeze cap: 300/885 of the stall load
    assert emulator.register("pwm_limit") == 300
    gripper.set_goal_position(gripper.width_map.ticks(0.0))
    assert wait_until(lambda: 250 < gripper.read().present_load < 350)


def test_torque_off_and_on(gripper: DynamixelGripper, emulator: XL430Emulator) -> None:
    gripper.set_torque(False)
    assert emulator.register("torque_enable") == 0
    assert wait_until(lambda: not gripper.read().torque_enabled)
    gripper.set_torque(True)
    assert emulator.register("torque_enable") == 1


def test_transient_timeouts_and_crc_errors_are_retried(gripper: DynamixelGripper, emulator: XL430Emulator) -> None:
    emulator.set_fault(FaultMode.NO_ANSWER, count=1)
    assert gripper.present_position() == 700
    emulator.set_fault(FaultMode.BAD_CRC, count=1)
    assert gripper.present_position() == 700
    # each injected fault costs one repeated try, in this call or in the polling thread's
    assert wait_until(lambda: gripper.retry_count >= 2)
    assert gripper.fault is None


def test_a_silent_motor_is_a_communication_fault_with_advice(
    gripper: DynamixelGripper, emulator: XL430Emulator
) -> None:
    emulator.set_fault(FaultMode.NO_ANSWER)
    with pytest.raises(CommunicationError, match=r"id 1 .*failed after 2 tries.*12 V supply"):
        gripper.present_position()
    assert wait_until(lambda: gripper.fault is not None)
    with pytest.raises(CommunicationError, match="fault state"):
        gripper.read()
    with pytest.raises(CommunicationError):
        gripper.set_width(0.01)  # a controller's command fails instead of silently doing nothing


def test_persistent_crc_errors_become_a_fault(gripper: DynamixelGripper, emulator: XL430Emulator) -> None:
    emulator.set_fault(FaultMode.BAD_CRC)
    assert wait_until(lambda: gripper.fault is not None)
    assert isinstance(gripper.fault, CommunicationError)
    assert "Incorrect status packet" in str(gripper.fault)
    time.sleep(0.1)
    with pytest.raises(StaleSampleError):
        gripper.read_latest(max_age_s=0.05)  # no new states after the fault


def test_unplugged_cable_is_reported_and_disconnect_does_not_hang(
    gripper: DynamixelGripper, emulator: XL430Emulator
) -> None:
    emulator.unplug()
    with pytest.raises(CommunicationError, match="unplugged"):
        for _ in range(5):
            gripper.present_position()
    assert wait_until(lambda: gripper.fault is not None)
    t0 = time.monotonic()
    gripper.disconnect()
    assert time.monotonic() - t0 < 2.0
    assert not gripper.connected


def test_overload_alert_drops_torque_and_a_reboot_recovers(gripper: DynamixelGripper, emulator: XL430Emulator) -> None:
    emulator.set_hardware_error(HW_ERR_OVERLOAD)
    with pytest.raises(DeviceError, match="overload"):
        gripper.present_position()
    assert wait_until(lambda: gripper.fault is not None)
    assert emulator.register("torque_enable") == 0
    gripper.reboot()
    assert gripper.fault is None
    assert emulator.register("hardware_error_status") == 0
    assert emulator.register("torque_enable") == 1
    assert gripper.read().torque_enabled


def test_missing_port_and_wrong_id_fail_with_advice(emulator: XL430Emulator) -> None:
    missing = DynamixelGripper("g", DynamixelSettings(port="/dev/does-not-exist-farm"))
    with pytest.raises(CommunicationError, match="dialout"):
        missing.connect()
    wrong_id = DynamixelGripper("g", DynamixelSettings(port=emulator.port, motor_id=9, retries=1))
    with pytest.raises(CommunicationError, match="motor ID"):
        wrong_id.connect()
    assert not wrong_id.connected


def test_settings_are_validated() -> None:
    with pytest.raises(ConfigurationError, match="baud"):
        DynamixelGripper.from_settings("g", {"port": "/dev/ttyUSB0", "baud": 57600})
    with pytest.raises(ConfigurationError, match="pwm_limit"):
        DynamixelGripper.from_settings("g", {"pwm_limit": 2000})


def test_extended_position_mode_reaches_multi_turn_goals(emulator: XL430Emulator) -> None:
    with DynamixelGripper.from_settings(
        "g", {"port": emulator.port, "latency_timer_ms": 100, "operating_mode": "extended_position"}
    ) as g:
        g.set_goal_position(5000)  # beyond one turn: only valid in extended position mode
        assert wait_until(lambda: abs(g.read().present_position_ticks - 5000) <= 2)
    settings = {"port": emulator.port, "latency_timer_ms": 100, "operating_mode": "position"}
    with DynamixelGripper.from_settings("g", settings) as g, pytest.raises(DeviceError, match="exceeds the limit"):
        g.set_goal_position(5000)


def test_emulator_pty_is_raw() -> None:
    with XL430Emulator() as emu:
        fd = os.open(emu.port, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(fd, encode_instruction(1, INST_PING))
            time.sleep(0.05)
            reply = os.read(fd, 64)
        finally:
            os.close(fd)
    packet = decode_packet(reply)
    assert packet.crc_ok and packet.params[1:3] == (1060).to_bytes(2, "little")


def test_physics_velocity_limit_slows_the_motor() -> None:
    with XL430Emulator(initial_position=0, physics=MotorPhysics()) as emu:
        settings = {"port": emu.port, "latency_timer_ms": 100, "profile_velocity_rpm": 10.0}
        with DynamixelGripper.from_settings("g", settings) as g:
            t0 = time.monotonic()
            g.set_goal_position(4000)
            time.sleep(0.5)
            moved, dt = emu.position(), time.monotonic() - t0
            # 10 rpm = 683 ticks/s, far slower than the free first-order response
            assert moved == pytest.approx(683 * dt, rel=0.15)
            assert moved < 4000 * 0.5


def test_the_dual_mode_controller_fails_safe_on_a_bus_fault(emulator: XL430Emulator) -> None:
    from farm_core.control.dual_mode import DualModeController

    settings = {"port": emulator.port, "latency_timer_ms": 100, "retries": 2}
    with DynamixelGripper.from_settings("g", settings) as g:
        ctrl = DualModeController(g)
        ctrl.set_target(0.05)
        for _ in range(10):  # 25 Hz, width mode (no force target)
            ctrl.step(0.0, dt_s=0.04)
            time.sleep(0.04)
        assert emulator.register("goal_position") == g.width_map.ticks(0.05)
        emulator.set_fault(FaultMode.BAD_CRC)  # every status packet corrupted from now on
        with pytest.raises(CommunicationError):
            for _ in range(100):
                ctrl.step(0.0, dt_s=0.04)
                time.sleep(0.04)
        # the driver's fault handler switched torque off: the write reached the motor even though its
        # answer was corrupt, so the springs open the fingers
        assert wait_until(lambda: emulator.register("torque_enable") == 0)
        assert wait_until(lambda: g.fault is not None)
