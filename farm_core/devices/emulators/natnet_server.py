"""A NatNet server on loopback UDP that speaks the protocol OptiTrack Motive streams (as ``natnet`` reads it).

Command socket (default port 1510, here any port): NAT_CONNECT -> NAT_SERVERINFO, NAT_REQUEST_MODELDEF ->
NAT_MODELDEF (rigid-body descriptions with names and ids), NAT_REQUEST (a command string) -> NAT_RESPONSE,
NAT_KEEPALIVE registers the sender. Frames (NAT_FRAMEOFDATA) are sent at ``rate_hz`` to every unicast
client that connected (the address its command socket sent from), encoded for the server's NatNet
version (4.1 by default: per-section byte sizes, rigid bodies with mean marker error and a tracking-valid
flag, suffix with high-resolution timestamps). Positions are metres, rotations quaternions (qx, qy, qz, qw).

Test use only, and on 127.0.0.1: the server binds to loopback.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

DESC_RIGID_BODY = 1
#: the high-resolution clock rate Motive reports (ticks per second)
HIGH_RES_CLOCK_HZ = 10_000_000


@dataclass
class RigidBodyState:
    """One streamed rigid body: id, name, pose (metres, quaternion x, y, z, w) and tracking flag."""

    id_num: int
    name: str
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    tracked: bool = True
    mean_error_m: float = 0.0002
    marker_offsets_m: tuple[tuple[float, float, float], ...] = (
        (0.03, 0.0, 0.0),
        (-0.02, 0.025, 0.0),
        (0.0, -0.03, 0.01),
    )


#: a pose generator: time since start (s) -> (position m, quaternion xyzw, tracked)
PoseFn = Callable[[float], tuple[tuple[float, float, float], tuple[float, float, float, float], bool]]


def rotation_to_quat_xyzw(R: npt.NDArray[np.float64]) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a 3x3 rotation matrix."""
    m = np.asarray(R, dtype=np.float64)
    tr = float(np.trace(m))
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return (float(x), float(y), float(z), float(w))


def _cstr(text: str) -> bytes:
    return text.encode("utf-8") + b"\0"


def _message(message_id: int, payload: bytes) -> bytes:
    return struct.pack("<HH", message_id, len(payload)) + payload


@dataclass
class NatNetServerConfig:
    """``version``: the NatNet protocol version streamed (3.0 .. 4.2; 4.1 is Motive 3.0's)."""

    rate_hz: float = 120.0
    version: tuple[int, int, int, int] = (4, 1, 0, 0)
    server_version: tuple[int, int, int, int] = (3, 0, 1, 0)
    application_name: str = "Motive"
    host: str = "127.0.0.1"
    command_port: int = 0
    client_timeout_s: float = 5.0
    bodies: list[RigidBodyState] = field(default_factory=list)


class NatNetServer:
    """An emulated Motive streaming rigid bodies; ``command_port`` is the bound port after :meth:`start`."""

    def __init__(self, config: NatNetServerConfig | None = None) -> None:
        self.config = config or NatNetServerConfig()
        if not self.config.bodies:
            self.config.bodies = [RigidBodyState(1, "gripper")]
        self._lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._clients: dict[tuple[str, int], float] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._frame = 0
        self._t0 = time.monotonic()
        self._pose_fns: dict[int, PoseFn] = {}
        self.streaming = True
        self.commands: list[str] = []
        self.frames_sent = 0

    # -- lifecycle --------------------------------------------------------------------------------------
    def start(self) -> NatNetServer:
        if not (3, 0, 0, 0) <= self.config.version < (5, 0, 0, 0):
            raise ValueError("the NatNet emulator speaks protocol versions 3.0 to 4.x")
        if not self.config.host.startswith("127."):
            raise ValueError("the NatNet emulator serves loopback only (127.0.0.0/8)")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        sock.bind((self.config.host, self.config.command_port))
        sock.settimeout(0.05)
        self._sock = sock
        self._stop.clear()
        self._t0 = time.monotonic()
        for target, name in ((self._serve_commands, "natnet-cmd"), (self._stream, "natnet-data")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> NatNetServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def command_port(self) -> int:
        if self._sock is None:
            raise RuntimeError("server not started")
        return int(self._sock.getsockname()[1])

    @property
    def client_count(self) -> int:
        with self._lock:
            return len(self._clients)

    # -- scene control ------------------------------------------------------------------------------------
    def body(self, id_num: int) -> RigidBodyState:
        for b in self.config.bodies:
            if b.id_num == id_num:
                return b
        raise KeyError(id_num)

    def set_pose(
        self,
        id_num: int,
        position_m: tuple[float, float, float],
        quat_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
        tracked: bool = True,
    ) -> None:
        """Set the pose streamed for body ``id_num`` from the next frame on."""
        with self._lock:
            b = self.body(id_num)
            b.position_m, b.quat_xyzw, b.tracked = position_m, quat_xyzw, tracked
            self._pose_fns.pop(id_num, None)

    def set_pose_fn(self, id_num: int, fn: PoseFn) -> None:
        """Drive body ``id_num`` by ``fn(t_s)`` (t from server start)."""
        with self._lock:
            self._pose_fns[id_num] = fn

    # -- encoding -----------------------------------------------------------------------------------------
    def _v(self, *components: int) -> bool:
        return self.config.version >= tuple(components) + (0,) * (4 - len(components))

    def server_info_packet(self) -> bytes:
        c = self.config
        name = c.application_name.encode("utf-8")[:255]
        payload = name + b"\0" * (256 - len(name))
        payload += bytes(c.server_version) + bytes(c.version)
        # high-resolution clock frequency, data port, multicast flag, multicast group (as Motive sends them)
        payload += struct.pack("<QH?4B", HIGH_RES_CLOCK_HZ, 1511, False, 239, 255, 42, 99)
        return _message(NAT_SERVERINFO, payload)

    def _rigid_body_description(self, b: RigidBodyState) -> bytes:
        out = _cstr(b.name) + struct.pack("<II3f", b.id_num, 0xFFFFFFFF, 0.0, 0.0, 0.0)  # no parent
        if self._v(4, 2):
            out += struct.pack("<4f", 0.0, 0.0, 0.0, 1.0)
        out += struct.pack("<I", len(b.marker_offsets_m))
        for off in b.marker_offsets_m:
            out += struct.pack("<3f", *off)
        for i in range(len(b.marker_offsets_m)):
            out += struct.pack("<I", i + 1)
        if self._v(4):
            for i in range(len(b.marker_offsets_m)):
                out += _cstr(f"{b.name}_{i + 1}")
        return out

    def model_def_packet(self) -> bytes:
        payload = struct.pack("<I", len(self.config.bodies))
        for b in self.config.bodies:
            desc = self._rigid_body_description(b)
            payload += struct.pack("<I", DESC_RIGID_BODY)
            if self._v(4, 1):
                payload += struct.pack("<I", len(desc))
            payload += desc
        return _message(NAT_MODELDEF, payload)

    def _section(self, count: int, body: bytes) -> bytes:
        head = struct.pack("<I", count)
        if self._v(4, 1):
            head += struct.pack("<I", len(body))
        return head + body

    def frame_packet(self, t_s: float) -> bytes:
        """One NAT_FRAMEOFDATA for time ``t_s`` since start."""
        self._frame += 1
        payload = struct.pack("<I", self._frame)
        payload += self._section(0, b"")  # marker sets
        payload += self._section(0, b"")  # legacy unlabeled markers
        rb = b""
        for b in self.config.bodies:
            fn = self._pose_fns.get(b.id_num)
            if fn is not None:
                b.position_m, b.quat_xyzw, b.tracked = fn(t_s)
            rb += struct.pack("<I3f4f", b.id_num, *b.position_m, *b.quat_xyzw)
            rb += struct.pack("<fH", b.mean_error_m, 0x01 if b.tracked else 0x00)
        payload += self._section(len(self.config.bodies), rb)
        payload += self._section(0, b"")  # skeletons
        if self._v(4, 1):
            payload += self._section(0, b"")  # assets
        payload += self._section(0, b"")  # labeled markers
        payload += self._section(0, b"")  # force plates
        payload += self._section(0, b"")  # devices
        stamp = int(t_s * HIGH_RES_CLOCK_HZ)
        payload += struct.pack("<II", 0, 0)  # timecode, subframe
        payload += struct.pack("<d", t_s)
        payload += struct.pack("<QQQ", stamp, stamp + 20_000, stamp + 40_000)
        payload += struct.pack("<H", 0)  # params: not recording, models unchanged
        return _message(NAT_FRAMEOFDATA, payload)

    # -- serving ------------------------------------------------------------------------------------------
    def _send(self, data: bytes, addr: tuple[str, int]) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.sendto(data, addr)

    def _serve_commands(self) -> None:
        while not self._stop.is_set():
            sock = self._sock
            if sock is None:
                return
            try:
                data, addr = sock.recvfrom(65536)
            except (TimeoutError, BlockingIOError):
                continue
            except OSError:
                return
            if len(data) < 4:
                continue
            message_id, size = struct.unpack_from("<HH", data)
            text = data[4 : 4 + size].split(b"\0", 1)[0].decode("utf-8", "replace")
            if message_id == NAT_CONNECT:
                # answer before streaming to the new client: a frame arriving ahead of the server info
                # cannot be parsed (the protocol version is not known yet)
                self._send(self.server_info_packet(), addr)
            with self._lock:
                if message_id in (NAT_CONNECT, NAT_KEEPALIVE, NAT_REQUEST, NAT_REQUEST_MODELDEF):
                    self._clients[addr] = time.monotonic()
                if message_id == NAT_DISCONNECT:
                    self._clients.pop(addr, None)
            if message_id == NAT_REQUEST_MODELDEF:
                with self._lock:
                    packet = self.model_def_packet()
                self._send(packet, addr)
            elif message_id == NAT_REQUEST:
                self.commands.append(text)
                self._send(_message(NAT_RESPONSE, struct.pack("<i", 0)), addr)
            elif message_id == NAT_REQUEST_FRAMEOFDATA:
                with self._lock:
                    packet = self.frame_packet(time.monotonic() - self._t0)
                self._send(packet, addr)
            elif message_id not in (NAT_CONNECT, NAT_KEEPALIVE, NAT_DISCONNECT):
                self._send(_message(NAT_UNRECOGNIZED_REQUEST, b""), addr)

    def _stream(self) -> None:
        period = 1.0 / self.config.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()
            if not self.streaming:
                continue
            now = time.monotonic()
            with self._lock:
                for addr, seen in list(self._clients.items()):
                    if now - seen > self.config.client_timeout_s:
                        del self._clients[addr]
                clients = list(self._clients)
                if not clients:
                    continue
                packet = self.frame_packet(now - self._t0)
            for addr in clients:
                self._send(packet, addr)
            self.frames_sent += 1
