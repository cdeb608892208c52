"""A websocket client of a viser server that speaks viser 1.x's wire protocol as a browser does, and the
record of the image updates it receives per stream of the live view."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgspec
import viser
import zstandard
from websockets.asyncio.client import ClientConnection, connect

from app.live.streams import IMAGE_STREAMS
from app.live.view import LiveView


def decode_frame(frame: bytes) -> list[dict[str, Any]]:
    """The messages of one server->client websocket frame of viser 1.x.

    Layout: 8 bytes msgpack length, 8 bytes zstd length (little endian), the zstd-compressed msgpack of
    ``{"messages": [...], ...}``, then raw binary buffers (not decoded here).
    """
    inner_len = int.from_bytes(frame[0:8], "little")
    comp_len = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + comp_len], max_output_size=inner_len)
    payload = msgspec.msgpack.decode(inner)
    return list(payload.get("messages", ()))


def encode_message(type_name: str, **fields: Any) -> bytes:
    """A client->server viser message (msgpack of the message's fields and its ``type``)."""
    return msgspec.msgpack.encode({**fields, "type": type_name})


@dataclass
class ViserClient:
    """A websocket client of a viser server on its own thread; records message arrivals.

    ``on_message(msg, arrival_ns)`` is called for every decoded message on the client's thread.
    """

    url: str
    on_message: Callable[[dict[str, Any], int], None]
    connected: threading.Event = field(default_factory=threading.Event)
    _stop: threading.Event = field(default_factory=threading.Event)
    _loop: asyncio.AbstractEventLoop | None = None
    _ws: ClientConnection | None = None
    _thread: threading.Thread | None = None
    error: BaseException | None = None

    @property
    def native_id(self) -> int | None:
        """The OS thread id of the client's thread (to leave it out of server CPU figures)."""
        return self._thread.native_id if self._thread is not None else None

    def start(self, timeout_s: float = 10.0) -> ViserClient:
        """Connect on the client's thread; TimeoutError when no connection is made within ``timeout_s``."""
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), name="viser-client", daemon=True)
        self._thread.start()
        if not self.connected.wait(timeout_s):
            raise TimeoutError(f"no websocket connection to {self.url} within {timeout_s} s: {self.error}")
        return self

    async def _run(self) -> None:
        self._loop = asyncio.get_running_loop()
        try:
            subprotocol = f"viser-v{viser.__version__}"
            async with connect(self.url, subprotocols=[subprotocol], max_size=None) as ws:  # type: ignore[list-item]
                self._ws = ws
                # a browser reports its viewport camera first; viser counts a client as connected from then on
                await ws.send(
                    encode_message(
                        "ViewerCameraMessage",
                        wxyz=(1.0, 0.0, 0.0, 0.0),
                        position=(1.0, -1.0, 1.0),
                        fov=1.0,
                        near=0.01,
                        far=100.0,
                        image_height=720,
                        image_width=1280,
                        look_at=(0.0, 0.0, 0.0),
                        up_direction=(0.0, 0.0, 1.0),
                    )
                )
                self.connected.set()
                while not self._stop.is_set():
                    try:
                        raw = await asyncio.wait_for(ws.recv(), timeout=0.2)
                    except TimeoutError:
                        continue
                    if not isinstance(raw, bytes):
                        continue
                    now = time.monotonic_ns()
                    for msg in decode_frame(raw):
                        self.on_message(msg, now)
        except Exception as err:
            self.error = err

    def send(self, type_name: str, **fields: Any) -> None:
        """Send one message to the server (as a browser does when a control changes)."""
        if self._loop is None or self._ws is None:
            raise RuntimeError("the client is not connected")
        ws = self._ws
        fut = asyncio.run_coroutine_threadsafe(ws.send(encode_message(type_name, **fields)), self._loop)
        fut.result(timeout=5.0)

    def close(self) -> None:
        """Stop receiving and end the client's thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


def image_arrivals(
    view: LiveView,
) -> tuple[dict[str, list[tuple[int, int]]], Callable[[dict[str, Any], int], None]]:
    """Per stream, the image updates received as ``(arrival host ns, key)`` (the key as the view computes
    it, :class:`app.live.streams.SentImage`), and the client callback that fills them."""
    uuids = {h._impl.uuid: name for name, h in view.image_handles().items()}
    arrivals: dict[str, list[tuple[int, int]]] = {k: [] for k in IMAGE_STREAMS}

    def on_message(msg: dict[str, Any], now_ns: int) -> None:
        if msg.get("type") != "GuiUpdateMessage":
            return
        stream = uuids.get(str(msg.get("uuid")))
        data = (msg.get("updates") or {}).get("_data")
        if stream is not None and isinstance(data, bytes):
            arrivals[stream].append((now_ns, hash(data)))

    return arrivals, on_message
