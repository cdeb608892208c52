"""The viser page itself in Debian's headless Chromium: the 3D scene of the rig (gripper housing, orange
fingers, the table) is visible from the initial camera and the panels are there. The screenshot is kept
under artifacts/tests/live/ for a person to look at."""

from __future__ import annotations

import base64
import io
import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import sync_playwright

from app.live import LiveView, LiveViewConfig, RigOnlyRuntime
from farm_core.rig import Rig, RigConfig, build_rig

pytestmark = pytest.mark.browser

CHROMIUM = os.environ.get("FARM_CHROMIUM", "/usr/bin/chromium")
#: WebGL in headless Chromium without a GPU: SwiftShader through ANGLE
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-first-run"]


@pytest.fixture(scope="module")
def view(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveView]:
    rig: Rig = build_rig(
        RigConfig(name="sim", kind="sim", sim={"realtime": True, "camera_width": 212, "camera_height": 120})
    )
    rig.connect()
    # software WebGL on 2 cores: the page decodes only the images that change (as the browser tests run)
    config = LiveViewConfig(
        port=0, feats_weights=tmp_path_factory.mktemp("w") / "none.safetensors", resend_unchanged=False
    )
    v = LiveView(RigOnlyRuntime(rig), config)
    try:
        yield v
    finally:
        v.close()
        rig.disconnect()


def _scene_pixels(png: bytes, panel_left_px: int) -> tuple[float, float, float]:
    """Fractions of the 3D area (left of the panel) that are dark housing grey, finger orange, table brown."""
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int32)[:, :panel_left_px]
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    dark = (r < 90) & (g < 90) & (b < 100)
    orange = (r > 150) & (g > 60) & (g < 170) & (b < 90) & (r - b > 100)
    brown = (r > 150) & (r - b > 30) & (r - b < 110) & (g > 120)
    n = float(dark.size)
    return float(dark.sum()) / n, float(orange.sum()) / n, float(brown.sum()) / n


def test_viser_page_shows_the_rig(view: LiveView, artifacts_dir: Path) -> None:
    if not Path(CHROMIUM).exists():
        pytest.fail(f"Chromium not found at {CHROMIUM}: `make install` installs Debian's chromium")
    out = artifacts_dir / "live"
    out.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1100, "height": 700})
            page.goto(view.url)
            page.get_by_text("Wrist camera").wait_for(timeout=60_000)
            page.get_by_text("Force distribution", exact=False).wait_for(timeout=30_000)
            page.get_by_text("Hand control (simulated rig)").wait_for(timeout=30_000)
            # scene nodes fade in; software WebGL on a loaded machine takes a while. Screenshots go through
            # CDP: Playwright's own waits for web fonts, which viser's page may request from the network
            cdp = page.context.new_cdp_session(page)
            fractions = (0.0, 0.0, 0.0)
            deadline = time.monotonic() + 60
            png = b""
            while time.monotonic() < deadline:
                png = base64.b64decode(cdp.send("Page.captureScreenshot", {"format": "png"})["data"])
                fractions = _scene_pixels(png, panel_left_px=740)
                if fractions[0] > 0.005 and fractions[1] > 0.001 and fractions[2] > 0.2:
                    break
                time.sleep(1.0)
            (out / "viser-page.png").write_bytes(png)
        finally:
            browser.close()
    dark, orange, brown = fractions
    assert dark > 0.005, f"the gripper housing is not visible ({dark:.4f} of the 3D view dark)"
    assert orange > 0.001, f"the fingers are not visible ({orange:.4f} orange)"
    assert brown > 0.2, f"the table is not visible ({brown:.3f} brown)"
    assert view.n_clients() >= 0
