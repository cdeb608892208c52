"""The MuJoCo rig drawn in viser: which geoms are drawn, markers textured, poses sent only when they change.
A websocket client checks what a browser receives."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import mujoco
import numpy as np
import pytest
import viser

from app.bench.viser_client import ViserClient
from app.live.scene import MujocoScene, geom_color
from sim.world import SimWorld
from sim.world_config import WorldConfig


@pytest.fixture(scope="module")
def world() -> Iterator[SimWorld]:
    w = SimWorld(WorldConfig())
    try:
        yield w
    finally:
        w.close()


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        yield s
    finally:
        s.stop()


def _names(model: mujoco.MjModel, ids: Any) -> set[str]:
    return {model.geom(int(g)).name for g in ids}


def test_rig_geoms_are_drawn_and_the_room_is_not(world: SimWorld, server: viser.ViserServer) -> None:
    m = world.model
    scene = MujocoScene(server, m)
    drawn = _names(m, scene.geom_nodes)
    for name in ("table", "gripper_housing", "finger_left_plate", "finger_right_plate", "gel_pad", "dummy_pad"):
        assert name in drawn
    assert {"aruco_0", "aruco_1"} <= drawn
    assert not drawn & {"wall_front", "wall_back", "wall_left", "wall_right", "ceiling"}
    moving = {m.body(b).name for b in scene.moving_bodies}
    assert {"gripper", "finger_left", "finger_right"} <= moving and "world" not in moving
    # materials give the colours (housing dark, fingers orange), textures their mean colour (the table)
    assert geom_color(m, m.geom("gripper_housing").id)[0] == (51, 51, 56)
    rgb = geom_color(m, m.geom("table").id)[0]
    assert rgb[0] > rgb[1] > rgb[2]  # brown wood checker, not the white of the bare material


def test_a_browser_receives_meshes_and_textured_markers(world: SimWorld, server: viser.ViserServer) -> None:
    m = world.model
    MujocoScene(server, m)
    got: list[dict[str, Any]] = []
    lock = threading.Lock()

    def on_message(msg: dict[str, Any], _t: int) -> None:
        with lock:
            got.append(msg)

    client = ViserClient(f"ws://127.0.0.1:{server.get_port()}", on_message).start()
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with lock:
                if any(g.get("type") == "ReplayDoneMessage" for g in got):
                    break
            time.sleep(0.1)
    finally:
        client.close()
    with lock:
        by_type: dict[str, set[str]] = {}
        for g in got:
            by_type.setdefault(str(g.get("type")), set()).add(str(g.get("name", "")))
    meshes = by_type.get("MeshMessage", set())
    assert "/sim/gripper/gripper_housing" in meshes and "/sim/world/table" in meshes
    assert "/sim/finger_left/aruco_0" in by_type.get("GlbMessage", set())  # the textured marker quad


def test_update_sends_only_changed_poses_and_remove_clears(world: SimWorld, server: viser.ViserServer) -> None:
    m = world.model
    scene = MujocoScene(server, m)
    with world.lock:
        xpos, xquat = np.array(world.data.xpos), np.array(world.data.xquat)
    assert scene.update(xpos, xquat) == len(scene.moving_bodies)
    assert scene.update(xpos, xquat) == 0
    gripper = m.body("gripper").id
    xpos[gripper, 2] += 0.01
    assert scene.update(xpos, xquat) == 1
    scene.remove()
    assert scene.geom_nodes == {} and scene.moving_bodies == []
