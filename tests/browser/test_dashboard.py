"""The dashboard in headless Chromium, end to end on the simulated rig: log in with the printed token,
record an episode through the UI (keyboard save), label it, build a dataset, start a smoke training job
and see its progress, open a deployment run, and see the viser live view. Screenshots are kept."""

from __future__ import annotations

import base64
import contextlib
import re
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Browser, Page, expect, sync_playwright

from tests.browser.conftest import CHROMIUM, CHROMIUM_ARGS, Served

pytestmark = pytest.mark.browser

#: how long an expectation waits for the page (Playwright's default is 5 s): starting an episode builds a
#: task world and its recorder, which on the 2-core CI machine under the suite's load can take longer
EXPECT_TIMEOUT_MS = 20_000


#: how long the by-hand flow's steps that build or tear down a task world, or wait on the embedded view's
#: renderer, may take on a loaded 2-core host (the suite's default wait is 20 s)
SLOW_UNDER_LOAD_MS = 180_000


def shot(page: Page, path: Path) -> None:
    """A screenshot through CDP (Playwright's own waits for web fonts the viser page may never get)."""
    cdp = page.context.new_cdp_session(page)
    try:
        path.write_bytes(base64.b64decode(cdp.send("Page.captureScreenshot", {"format": "png"})["data"]))
    finally:
        cdp.detach()


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def shots(artifacts_dir: Path) -> Path:
    d = artifacts_dir / "browser"
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="module")
def page(browser: Browser, served: Served) -> Iterator[Page]:
    ctx = browser.new_context(viewport={"width": 1400, "height": 900})
    pg = ctx.new_page()
    pg.set_default_timeout(60_000)
    expect.set_options(timeout=EXPECT_TIMEOUT_MS)
    try:
        yield pg
    finally:
        ctx.close()


def test_login_with_printed_token(page: Page, served: Served, shots: Path) -> None:
    page.goto(served.url + "/")
    expect(page.get_by_test_id("login")).to_be_visible()
    page.goto(served.login_url)
    expect(page.get_by_test_id("rig-state")).to_have_text("idle", timeout=120_000)
    expect(page.get_by_test_id("estop")).to_be_visible()
    shot(page, shots / "01-logged-in.png")


#: what the flow learnt so far (the tests of this module run in order on one page)
FLOW: dict[str, int] = {}


def _expect_ok(page: Page, step: str, error_test_id: str | None = None) -> None:
    """Fail naming ``step`` and the dashboard's error text when the page shows an error."""
    loc = page.get_by_test_id(error_test_id) if error_test_id else page.locator("main .error")
    texts = [t.strip() for t in loc.all_inner_texts() if t.strip()]
    if texts:
        pytest.fail(f"{step}: the dashboard shows an error: {' | '.join(texts)}")


def _need(key: str, step: str) -> int:
    if key not in FLOW:
        pytest.fail(f"{step} needs the earlier step that provides '{key}', which failed")
    return FLOW[key]


def test_record_episode_with_the_scripted_expert(page: Page, served: Served, shots: Path) -> None:
    page.get_by_test_id("nav-record").click()
    page.get_by_test_id("session-name").fill("browser session")
    page.get_by_test_id("session-task").select_option("grape")
    page.get_by_test_id("session-create").click()
    expect(page.get_by_test_id("session-select")).not_to_have_value("")
    _expect_ok(page, "creating a session")
    page.get_by_test_id("operator").select_option("expert")
    page.get_by_test_id("episode-start").click()
    expect(page.get_by_test_id("rig-state")).to_have_text("recording")
    _expect_ok(page, "starting an expert episode", "record-error")
    expect(page.get_by_test_id("record-status")).to_contain_text("demonstrating")
    shot(page, shots / "02-recording.png")
    expect(page.get_by_test_id("record-status")).not_to_contain_text("demonstrating", timeout=180_000)
    expect(page.get_by_test_id("operator-result")).to_contain_text("finished")
    page.locator("body").click(position={"x": 5, "y": 300})  # focus on the page, not on a form field
    page.keyboard.press("ArrowRight")  # save
    expect(page.get_by_test_id("record-status")).to_contain_text(re.compile(r"episode #\d+ saved"))
    _expect_ok(page, "saving the episode with the right-arrow key", "record-error")
    status = page.get_by_test_id("record-status").inner_text()
    FLOW["episode_id"] = int(re.search(r"episode #(\d+) saved", status).group(1))  # type: ignore[union-attr]
    expect(page.get_by_test_id("rig-state")).to_have_text("idle")


def test_by_hand_keys_discard_redo_and_stop(page: Page, served: Served, shots: Path) -> None:
    """A person's episode: the live view is embedded; left arrow discards and starts the next, Escape stops."""
    try:
        page.get_by_test_id("nav-record").click()
        expect(page.get_by_test_id("session-select")).not_to_have_value("")
        page.get_by_test_id("operator").select_option("human")
        expect(page.get_by_test_id("record-hint")).to_be_visible()
        page.get_by_test_id("episode-start").click()
        expect(page.get_by_test_id("rig-state")).to_have_text("recording")
        _expect_ok(page, "starting a person's episode", "record-error")
        first = int(re.search(r"recording episode #(\d+)", page.get_by_test_id("record-status").inner_text()).group(1))  # type: ignore[union-attr]
        expect(page.get_by_test_id("record-viser-frame")).to_be_visible()
        # the embedded view may take the focus while it loads: let it load, then give the focus back to the
        # dashboard the way an operator does, and see the page say that its keys are active
        viser = page.frame_locator("[data-testid=record-viser-frame]")
        expect(viser.locator("canvas").first).to_be_attached(timeout=120_000)
        # into the view: the page's keys are off, and it says so (the click waits on the view's renderer to
        # hit-test it, which under a heavily loaded host took over a minute)
        page.get_by_test_id("record-viser-frame").click(timeout=SLOW_UNDER_LOAD_MS)
        expect(page.get_by_test_id("record-keys")).to_contain_text("keys go to the live view")
        page.get_by_test_id("record-keys").click()
        expect(page.get_by_test_id("record-keys")).to_contain_text("active")
        # the keys act once the start request has finished, as the buttons show (a key pressed while a request
        # is in flight is ignored, so one press never runs two commands)
        expect(page.get_by_test_id("episode-discard")).to_be_enabled()
        page.keyboard.press("ArrowLeft")  # discard and redo
        # discarding stops the recorder and starts the next episode's world and recorder: slow under load
        expect(page.get_by_test_id("record-status")).to_contain_text(
            f"recording episode #{first + 1}", timeout=SLOW_UNDER_LOAD_MS
        )
        _expect_ok(page, "discard and redo with the left-arrow key", "record-error")
        expect(page.get_by_test_id("episode-stop")).to_be_enabled()
        page.keyboard.press("Escape")  # stop: kept, marked incomplete
        expect(page.get_by_test_id("rig-state")).to_have_text("idle", timeout=SLOW_UNDER_LOAD_MS)
        expect(page.get_by_test_id("record-status")).to_contain_text(f"episode #{first + 1} incomplete")
        _expect_ok(page, "stop with Escape", "record-error")
        page.get_by_test_id("operator").select_option("expert")
    except BaseException:
        with contextlib.suppress(Exception):  # the step's own failure is the one to report
            _stop_a_leftover_episode(page)
        raise


def _stop_a_leftover_episode(page: Page) -> None:
    """After a failed step, stop an episode still recording, as an operator would, and go back to the
    scripted expert, so that the tests after this one start from an idle rig (a person's episode is kept,
    marked incomplete)."""
    if page.get_by_test_id("rig-state").inner_text().strip() == "recording":
        stop = page.get_by_test_id("episode-stop")
        expect(stop).to_be_enabled(timeout=SLOW_UNDER_LOAD_MS)
        stop.click()
        expect(page.get_by_test_id("rig-state")).to_have_text("idle", timeout=SLOW_UNDER_LOAD_MS)
    page.get_by_test_id("operator").select_option("expert")


def test_label_the_episode(page: Page, shots: Path) -> None:
    episode_id = _need("episode_id", "labelling")
    page.get_by_test_id("nav-episodes").click()
    expect(page.get_by_test_id(f"episode-{episode_id}")).to_be_visible()
    page.get_by_test_id(f"label-success-{episode_id}").click()
    expect(page.get_by_test_id(f"label-{episode_id}")).to_have_text("success")
    _expect_ok(page, "labelling the episode")
    shot(page, shots / "03-episodes.png")


def test_build_a_dataset(page: Page, shots: Path) -> None:
    _need("episode_id", "building a dataset")
    page.get_by_test_id("nav-datasets").click()
    page.get_by_test_id("dataset-name").fill("browser dataset")
    page.get_by_test_id("dataset-variant").select_option("farm")
    page.get_by_test_id("dataset-session").select_option(index=1)
    page.get_by_test_id("dataset-build").click()
    page.wait_for_timeout(1000)
    _expect_ok(page, "POST /api/v1/datasets")
    table = page.get_by_test_id("datasets-table")
    expect(table).to_contain_text(re.compile("ready|failed"), timeout=300_000)
    if "failed" in table.inner_text():
        pytest.fail(f"the dataset build job failed: {table.inner_text()}")
    FLOW["dataset"] = 1
    shot(page, shots / "04-datasets.png")


def test_train_a_smoke_policy_and_see_progress(page: Page, shots: Path) -> None:
    _need("dataset", "training")
    page.get_by_test_id("nav-training").click()
    page.get_by_test_id("train-dataset").select_option(index=1)
    page.get_by_test_id("train-preset").select_option("smoke")
    jobs_before = page.locator("[data-testid^=job-status-]").count()
    page.get_by_test_id("train-steps").fill("abc")  # said, not sent as the preset's default
    page.get_by_test_id("train-start").click()
    expect(page.locator("p.error")).to_contain_text("positive whole number")
    expect(page.locator("[data-testid^=job-status-]")).to_have_count(jobs_before)
    page.get_by_test_id("train-steps").fill("30")
    page.get_by_test_id("train-start").click()
    page.wait_for_timeout(1000)
    _expect_ok(page, "POST /api/v1/jobs")
    jobs = page.get_by_test_id("jobs-table")
    expect(jobs).to_contain_text(re.compile("running|succeeded|failed"), timeout=120_000)
    expect(page.locator("[data-testid^=job-progress-]").first).to_be_visible()
    page.wait_for_function(
        "() => [...document.querySelectorAll('[data-testid^=job-progress-]')].some(p => p.value > 0)"
        " || /failed/.test(document.querySelector('[data-testid=jobs-table]').innerText)",
        timeout=300_000,
    )
    if "failed" in jobs.inner_text():
        pytest.fail(
            f"the training job failed: {jobs.inner_text()} | log: {page.get_by_test_id('job-log').inner_text()[-800:]}"
        )
    shot(page, shots / "05-training.png")


def test_open_a_deployment_run(page: Page, shots: Path) -> None:
    page.get_by_test_id("nav-deployment").click()
    page.get_by_test_id("run-name").fill("browser run")
    page.get_by_test_id("run-task").select_option("grape")
    page.get_by_test_id("run-policy").select_option("expert")
    page.get_by_test_id("run-n").fill("1")
    page.get_by_test_id("run-create").click()
    expect(page.get_by_test_id("runs-table")).to_contain_text("browser run")
    _expect_ok(page, "POST /api/v1/deployment-runs")
    page.locator("[data-testid^=run-open-]").first.click()
    expect(page.get_by_test_id("run-detail")).to_be_visible()
    expect(page.get_by_test_id("run-metrics")).to_contain_text("success")
    page.locator("[data-testid^=run-start-]").first.click()
    expect(page.locator("[data-testid^=run-status-]").first).to_have_text(
        re.compile("running|completed"), timeout=60_000
    )
    _expect_ok(page, "starting the deployment run")
    shot(page, shots / "06-deployment.png")


def _schema_has_live(served: Served) -> bool:
    schema = httpx.get(f"{served.url}/api/v1/openapi.json", timeout=10).json()
    return "/api/v1/live" in schema.get("paths", {})


def test_live_view_embedded(page: Page, served: Served, shots: Path) -> None:
    page.get_by_test_id("nav-live").click()
    if not _schema_has_live(served):
        # the server cannot tell the dashboard where its live view runs: give the port by hand
        page.get_by_test_id("viser-port").fill(str(served.viser_port))
        page.get_by_test_id("viser-port-apply").click()
    frame = page.get_by_test_id("viser-frame")
    expect(frame).to_be_visible()
    expect(frame).to_have_attribute("src", re.compile(rf":{served.viser_port}/"))
    viser = page.frame_locator("[data-testid=viser-frame]")
    expect(viser.get_by_text("Wrist camera")).to_be_visible(timeout=60_000)
    expect(viser.get_by_text("Force distribution", exact=False)).to_be_visible()
    expect(viser.get_by_text("Hand control (simulated rig)")).to_be_visible()
    page.wait_for_timeout(5000)  # scene nodes fade in
    shot(page, shots / "07-live-view.png")


def test_dashboard_learns_the_viser_port_from_the_server(page: Page, served: Served) -> None:
    if not _schema_has_live(served):
        pytest.fail(
            "the backend has no GET /api/v1/live ({url, port} of the viser live view): the dashboard falls back "
            "to port 8080, which is wrong for any other --viser-port; add the endpoint in app/api"
        )
    page.evaluate("window.localStorage.removeItem('farm_viser_port')")
    page.reload()
    page.get_by_test_id("nav-live").click()
    expect(page.get_by_test_id("live-source")).to_contain_text("reported by the server")
    expect(page.get_by_test_id("viser-frame")).to_have_attribute("src", re.compile(rf":{served.viser_port}/"))
