"""OptiTrack rigid-body poses through the ``natnet`` package (NatNet protocol from Motive).

The driver connects to Motive's command port, reads the server info (NatNet version), requests the model
definitions to resolve the rigid body by name (or uses its streaming id), and publishes a
:class:`PoseSample` for every frame in the tracker frame: ``position_m`` in metres (Motive streams
metres), ``rotation`` the 3x3 rotation tracker <- body from the streamed quaternion (x, y, z, w). When
Motive loses the body, samples repeat the last good pose with ``tracked=False``. ``t_ns`` is the host
receive time minus the latency Motive reports (camera mid-exposure to transmit).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from farm_core.clock import Clock
from farm_core.devices.interfaces import PoseTracker
from farm_core.devices.samples import FloatArray, PoseSample
from farm_core.errors import CommunicationError, ConfigurationError, DeviceError

log = logging.getLogger(__name__)

#: Motive's high-resolution timestamp rate (ticks per second)
HIGH_RES_CLOCK_HZ = 10_000_000


class OptiTrackSettings(BaseModel):
    """``[devices.pose]`` settings of the ``optitrack`` driver.

    ``rigid_body``: the Motive asset name (resolved through the model definitions) or its streaming id.
    ``multicast``: Motive's "Transmission Type" (multicast needs ``local_ip`` of the interface facing
    Motive); unicast is what the loopback emulator speaks.
    """

    model_config = ConfigDict(extra="forbid")

    server_ip: str = "127.0.0.1"
    local_ip: str = "127.0.0.1"
    multicast: bool = False
    multicast_address: str = "239.255.42.99"
    command_port: int = Field(default=1510, ge=1, le=65535)
    data_port: int = Field(default=1511, ge=1, le=65535)
    rigid_body: str | int = "gripper"
    rate_hz: float = Field(default=120.0, gt=0.0)
    connect_timeout_s: float = Field(default=3.0, gt=0.0)
    model_timeout_s: float = Field(default=2.0, gt=0.0)


def quat_xyzw_to_matrix(q: tuple[float, float, float, float] | FloatArray) -> FloatArray:
    """3x3 rotation matrix of a quaternion (x, y, z, w); normalises the input."""
    x, y, z, w = (float(v) for v in q)
    n = np.sqrt(x * x + y * y + z * z + w * w)
    if n < 1e-12:
        return np.eye(3)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class OptiTrackPose(PoseTracker):
    """One Motive rigid body as a :class:`PoseTracker`."""

    def __init__(self, name: str, settings: OptiTrackSettings | None = None, clock: Clock | None = None) -> None:
        super().__init__(name, clock)
        self.settings = settings or OptiTrackSettings()
        self._client: Any = None
        self._body_id: int | None = None
        self._names: dict[str, int] = {}
        self._desc_event = threading.Event()
        self._last_pos: FloatArray = np.zeros(3)
        self._last_rot: FloatArray = np.eye(3)
        self._seq = 0
        self.frames_received = 0
        self.server_version: str | None = None
        self.protocol_version: str | None = None

    @classmethod
    def from_settings(cls, name: str, settings: dict[str, Any]) -> OptiTrackPose:
        """Build from a rig file's ``[devices.pose]`` table (validated; unknown fields are errors)."""
        try:
            cfg = OptiTrackSettings.model_validate(settings)
        except ValidationError as err:
            from farm_core.rig.config import format_validation_error

            raise ConfigurationError(format_validation_error(f"devices.pose ({name}): ", err)) from err
        return cls(name, cfg)

    @property
    def rate_hz(self) -> float:
        return self.settings.rate_hz

    @property
    def body_id(self) -> int | None:
        """The streaming id of the tracked rigid body (after connect)."""
        return self._body_id

    @property
    def available_bodies(self) -> dict[str, int]:
        """Rigid-body names -> ids from Motive's model definitions."""
        return dict(self._names)

    def _where(self) -> str:
        s = self.settings
        return f"pose tracker '{self.name}' (NatNet server {s.server_ip}:{s.command_port})"

    def _connect(self) -> None:
        import natnet

        s = self.settings
        self._body_id = None
        self._desc_event.clear()
        client = natnet.NatNetClient(
            server_ip_address=s.server_ip,
            local_ip_address=s.local_ip,
            multicast_address=s.multicast_address,
            command_port=s.command_port,
            data_port=s.data_port,
            use_multicast=s.multicast,
        )
        client.on_data_description_received_event.handlers.append(self._on_descriptions)
        client.on_data_frame_received_event.handlers.append(self._on_frame)
        try:
            client.connect(timeout=s.connect_timeout_s)
        except TimeoutError as err:
            raise CommunicationError(
                f"{self._where()}: no answer within {s.connect_timeout_s:.1f} s: check that Motive runs on "
                f"{s.server_ip}, streaming is on (Settings > Streaming > Broadcast Frame Data), the transmission "
                f"type matches multicast={s.multicast}, local_ip {s.local_ip} is this machine's interface toward "
                "Motive, and the firewall lets UDP 1510/1511 through"
            ) from err
        except (OSError, natnet.NatNetError) as err:
            raise CommunicationError(f"{self._where()}: cannot open the NatNet sockets: {err}") from err
        self._client = client
        info = client.server_info
        self.server_version = str(info.server_version) if info else None
        self.protocol_version = str(client.protocol_version)
        try:
            self._resolve_body(client)
        except Exception:
            client.shutdown()
            self._client = None
            raise
        client.run_async()

    def _resolve_body(self, client: Any) -> None:
        s = self.settings
        client.request_modeldef()
        deadline = time.monotonic() + s.model_timeout_s
        while not self._desc_event.is_set() and time.monotonic() < deadline:
            client.update_sync()
            if not self._desc_event.is_set():
                time.sleep(0.01)
        if isinstance(s.rigid_body, int):
            self._body_id = s.rigid_body
            return
        if not self._desc_event.is_set():
            raise CommunicationError(
                f"{self._where()}: Motive sent no model definitions within {s.model_timeout_s:.1f} s, so the rigid "
                f"body '{s.rigid_body}' cannot be resolved: give its streaming id as rigid_body = <int>"
            )
        if s.rigid_body not in self._names:
            known = ", ".join(f"{n} (id {i})" for n, i in sorted(self._names.items())) or "none"
            raise ConfigurationError(
                f"{self._where()}: no rigid body named '{s.rigid_body}' in Motive (streamed: {known}): create the "
                "asset in Motive or fix devices.pose.rigid_body"
            )
        self._body_id = self._names[s.rigid_body]

    def _disconnect(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            client.shutdown()

    # -- callbacks (natnet's receive threads) ----------------------------------------------------------
    def _on_descriptions(self, descs: Any) -> None:
        for rb in descs.rigid_bodies:
            if rb.name is not None:
                self._names[rb.name] = int(rb.id_num)
        self._desc_event.set()

    def _on_frame(self, frame: Any) -> None:
        self.frames_received += 1
        body_id = self._body_id
        if body_id is None:
            return
        now = self.clock.now_ns()
        for rb in frame.rigid_bodies or ():
            if rb.id_num != body_id:
                continue
            tracked = bool(rb.tracking_valid) if rb.tracking_valid is not None else True
            if tracked:
                self._last_pos = np.asarray(rb.pos, dtype=np.float64)
                self._last_rot = quat_xyzw_to_matrix(rb.rot)
            suffix = frame.suffix
            latency_ns = 0
            if suffix is not None and suffix.stamp_transmit and suffix.stamp_camera_mid_exposure:
                ticks = suffix.stamp_transmit - suffix.stamp_camera_mid_exposure
                if 0 <= ticks < HIGH_RES_CLOCK_HZ:  # ignore nonsense (more than 1 s)
                    latency_ns = int(ticks * 1_000_000_000 // HIGH_RES_CLOCK_HZ)
            self._seq += 1
            self._publish(
                PoseSample(
                    t_ns=now - latency_ns,
                    position_m=self._last_pos.copy(),
                    rotation=self._last_rot.copy(),
                    tracked=tracked,
                    seq=self._seq,
                )
            )
            return

    def read(self, timeout_s: float = 1.0) -> PoseSample:
        """Block for the next pose; the error says what to check when Motive stops streaming."""
        self.require_connected()
        try:
            return super().read(timeout_s)
        except DeviceError as err:
            if self.frames_received == 0:
                raise CommunicationError(
                    f"{self._where()}: connected but no frame arrived within {timeout_s:.2f} s: check that Motive "
                    "is live (not paused) and streams rigid bodies"
                ) from err
            raise
