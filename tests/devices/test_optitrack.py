"""The OptiTrack driver (natnet package) against the NatNet emulator on 127.0.0.1."""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest

from farm_core.devices.emulators.natnet_server import (
    NatNetServer,
    NatNetServerConfig,
    RigidBodyState,
    rotation_to_quat_xyzw,
)
from farm_core.devices.optitrack import OptiTrackPose, quat_xyzw_to_matrix
from farm_core.errors import CommunicationError, ConfigurationError, DeviceError


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture
def server() -> Iterator[NatNetServer]:
    cfg = NatNetServerConfig(bodies=[RigidBodyState(3, "gripper"), RigidBodyState(7, "table")])
    with NatNetServer(cfg) as srv:
        yield srv


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port


def test_quaternion_conversions_round_trip() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quat_xyzw_to_matrix(q)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.allclose(quat_xyzw_to_matrix(rotation_to_quat_xyzw(R)), R, atol=1e-9)


def test_named_body_is_resolved_and_poses_arrive_at_the_stream_rate(server: NatNetServer) -> None:
    R = _rot_z(0.7)
    server.set_pose(3, (0.1, -0.2, 1.3), rotation_to_quat_xyzw(R))
    server.set_pose(7, (5.0, 5.0, 5.0))
    with OptiTrackPose.from_settings("lab.pose", {"command_port": server.command_port}) as pose:
        assert pose.body_id == 3
        assert pose.available_bodies == {"gripper": 3, "table": 7}
        assert pose.protocol_version == "4.1.0.0"
        sample = pose.read(timeout_s=1.0)
        assert np.allclose(sample.position_m, [0.1, -0.2, 1.3], atol=1e-6)  # float32 on the wire
        assert np.allclose(sample.rotation, R, atol=1e-6)
        assert sample.tracked
        n0 = pose.sample_count
        time.sleep(0.5)
        assert 40 <= pose.sample_count - n0 <= 70  # 120 Hz
        latest = pose.read_latest(max_age_s=0.1)
        assert latest.seq > sample.seq
    assert "Ping" not in server.commands  # connect is a NAT_CONNECT, not a command string


def test_moving_body_and_lost_tracking(server: NatNetServer) -> None:
    def moving(t: float) -> tuple[tuple[float, float, float], tuple[float, float, float, float], bool]:
        return (0.5 * t, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), True

    server.set_pose_fn(3, moving)
    with OptiTrackPose.from_settings("p", {"command_port": server.command_port, "rigid_body": 3}) as pose:
        a = pose.read()
        time.sleep(0.2)
        b = pose.read()
        dt = (b.t_ns - a.t_ns) / 1e9
        assert b.position_m[0] - a.position_m[0] == pytest.approx(0.5 * dt, abs=0.02)
        server.set_pose(3, (9.0, 9.0, 9.0), tracked=False)
        time.sleep(0.05)
        lost = pose.read()
        assert not lost.tracked
        assert lost.position_m[0] < 5.0  # the last good pose repeats, not the untracked values


def test_protocol_3_1_is_understood() -> None:
    cfg = NatNetServerConfig(version=(3, 1, 0, 0), bodies=[RigidBodyState(1, "gripper", position_m=(1.0, 2.0, 3.0))])
    with NatNetServer(cfg) as srv, OptiTrackPose.from_settings("p", {"command_port": srv.command_port}) as pose:
        assert pose.protocol_version == "3.1.0.0"
        assert np.allclose(pose.read().position_m, [1.0, 2.0, 3.0])


def test_unknown_body_name_lists_what_motive_streams(server: NatNetServer) -> None:
    pose = OptiTrackPose.from_settings("p", {"command_port": server.command_port, "rigid_body": "wand"})
    with pytest.raises(ConfigurationError, match=r"'wand'.*gripper \(id 3\), table \(id 7\)"):
        pose.connect()
    assert not pose.connected


def test_no_server_fails_with_advice() -> None:
    pose = OptiTrackPose.from_settings("p", {"command_port": _free_udp_port(), "connect_timeout_s": 0.3})
    with pytest.raises(CommunicationError, match=r"no answer within 0\.3 s.*Broadcast Frame Data"):
        pose.connect()


def test_stream_pause_is_reported(server: NatNetServer) -> None:
    with OptiTrackPose.from_settings("p", {"command_port": server.command_port}) as pose:
        pose.read()
        server.streaming = False
        time.sleep(0.05)
        with pytest.raises(DeviceError, match="no new sample"):
            for _ in range(3):
                pose.read(timeout_s=0.1)


def test_settings_are_validated() -> None:
    with pytest.raises(ConfigurationError, match="server_address"):
        OptiTrackPose.from_settings("p", {"server_address": "1.2.3.4"})
