"""The Dagster UI in a real browser: `dagster-webserver` on a loopback port over a CI-sized instance (the main job
with evaluation and report), driven by Playwright with the system's Chromium (no browser download).

Checks: the lineage pages show every asset under its full name; an asset page renders a plot image from its
metadata, at least 600 px wide; the Checks tab shows a per-partition result; the `report` asset shows the results
with every image loaded and no "None" / "n/a" cell; the catalog row of `task_demos` shows its failed
`every_demo_passes` check (a third human demo's cam1 keypoint file is cut short); the Overview timeline draws the
main job's runs; the retrain schedule's tick preview says what each run does. Screenshots go to $XDIFF_UI_ARTIFACTS or a pytest temp folder (their paths are
printed; run with -s to see them).

Skipped when no Chromium binary or no `playwright` package is installed (`.ci/run` installs Debian's chromium).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import dagster as dg  # noqa: E402
import pytest  # noqa: E402

from builders import sample  # noqa: E402
from assets_defs.run import materialize_all  # noqa: E402

sync_api = pytest.importorskip("playwright.sync_api")


def _chromium() -> str | None:
    """The Chromium binary itself (Debian's /usr/bin/chromium is a shell wrapper around it)."""
    for candidate in (os.environ.get("XDIFF_CHROMIUM"), "/usr/lib/chromium/chromium", shutil.which("chromium"),
                      shutil.which("chromium-browser")):
        if candidate and Path(candidate).is_file() and os.access(candidate, os.X_OK):
            return candidate
    return None


CHROMIUM = _chromium()
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no chromium binary (apt-get install chromium)")

REPO = Path(__file__).resolve().parent.parent
LOCATION = "assets_defs.definitions"
TINY = {"classifier.num_steps": 40, "policy.num_steps": 2, "policy.optim.warmup_steps": 1,
        "quality.min_classifier_accuracy": 0.0, "torch_threads": 1, "evaluation.timeout_factor": 0.2}
WEB_START_TIMEOUT_S = 180


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _graphql(port: int, query: str) -> dict:
    request = urllib.request.Request(f"http://127.0.0.1:{port}/graphql", data=json.dumps({"query": query}).encode(),
                                     headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=10) as reply:
        return json.loads(reply.read())


def _wait_until_loaded(port: int, proc: subprocess.Popen, log: Path) -> None:
    """Until the webserver answers and its code location has loaded (or fail with the server's log)."""
    query = "{ workspaceOrError { ... on Workspace { locationEntries { name loadStatus } } } }"
    deadline = time.monotonic() + WEB_START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"dagster-webserver exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            entries = _graphql(port, query)["data"]["workspaceOrError"]["locationEntries"]
            if entries and all(e["loadStatus"] == "LOADED" for e in entries):
                return
        except (OSError, KeyError, TypeError, ValueError):
            pass
        time.sleep(0.5)
    pytest.fail(f"dagster-webserver not ready after {WEB_START_TIMEOUT_S} s:\n{log.read_text()[-3000:]}")


GOOD_HUMAN_DEMOS = 2  # human demos 0 and 1 are whole; demo 2's cam1 keypoints stop after KEPT_LINES frames
KEPT_LINES = 4


def build_world(world: Path) -> Path:
    """A CI-sized main job (3 human + 2 robot demos, evaluation and report) into world/{raw,out,home}. The third
    human demo's cam1 keypoint file is cut short, as a truncated copy would be: a green run, a red
    keypoint_coverage check, and the demo is left out of training."""
    sample.write_tiny_raw(world / "raw", human=GOOD_HUMAN_DEMOS + 1, robot=2, seed=1)
    keypoints = world / "raw" / "human" / sample.human_id(GOOD_HUMAN_DEMOS) / "cam1" / "keypoints.jsonl"
    keypoints.write_text("".join(keypoints.read_text().splitlines(keepends=True)[:KEPT_LINES]))
    summary = materialize_all(world / "raw", world / "out", world / "home", mode="in_process", preset="ci",
                              overrides=TINY, log=lambda _: None, evaluate=True, console_log_level="CRITICAL")
    assert not summary.failures, summary.table()
    return world


@pytest.fixture(scope="module")
def instance_world(tmp_path_factory):
    """build_world into a temp folder (`$XDIFF_UI_INSTANCE`: a folder with raw/, out/ and home/ from an earlier
    build_world instead)."""
    if os.environ.get("XDIFF_UI_INSTANCE"):  # reuse one built by an earlier run (when iterating on the UI checks)
        return Path(os.environ["XDIFF_UI_INSTANCE"])
    return build_world(tmp_path_factory.mktemp("ui_world"))


@pytest.fixture(scope="module")
def webserver(instance_world, tmp_path_factory):
    """`dagster-webserver` on 127.0.0.1:<free port>; stopped (its whole process group) at the end, even on failure."""
    exe = Path(sys.executable).with_name("dagster-webserver")
    if not exe.is_file():
        pytest.skip("dagster-webserver is not installed next to this Python")
    port = _free_port()
    log = tmp_path_factory.mktemp("ui_server") / "webserver.log"
    env = {**os.environ, "DAGSTER_HOME": str(instance_world / "home"), "PYTHONPATH": str(REPO),
           "XDIFF_RAW_ROOT": str(instance_world / "raw"), "XDIFF_OUTPUTS_ROOT": str(instance_world / "out")}
    with open(log, "wb") as out:
        proc = subprocess.Popen([str(exe), "-m", LOCATION, "-h", "127.0.0.1", "-p", str(port)], cwd=REPO, env=env,
                                stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _wait_until_loaded(port, proc, log)
        yield f"http://127.0.0.1:{port}"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory) -> Path:
    folder = Path(os.environ["XDIFF_UI_ARTIFACTS"]) if os.environ.get("XDIFF_UI_ARTIFACTS") else \
        tmp_path_factory.mktemp("ui_screenshots")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=CHROMIUM,
                                      args=["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"])
        try:
            yield chromium
        finally:
            chromium.close()


@pytest.fixture
def page(browser, webserver):
    context = browser.new_context(viewport={"width": 1920, "height": 1200}, base_url=webserver)
    page = context.new_page()
    page.set_default_timeout(60_000)
    # Dagster's "Join the community" dialog opens over any page; dismiss it whenever it shows.
    page.add_locator_handler(page.get_by_role("button", name="Skip"), lambda skip: skip.click())
    try:
        yield page
    finally:
        context.close()


def _shot(page, artifacts: Path, name: str, target=None) -> Path:
    path = artifacts / f"{name}.png"
    (target or page).screenshot(path=str(path))
    print(f"screenshot: {path}")
    return path


def _asset_groups() -> dict[str, list[str]]:
    from assets_defs.definitions import defs

    graph = defs.resolve_asset_graph()
    groups: dict[str, list[str]] = {}
    for key in graph.get_all_asset_keys():
        groups.setdefault(graph.get(key).group_name, []).append(key.to_user_string())
    return groups


def _plot_row(page, *parts: str):
    """The metadata table row of an inline plot (not its `_path` row)."""
    rows = page.locator("tr").filter(has_text="Show Markdown").filter(has_not_text="_path")
    for part in parts:
        rows = rows.filter(has_text=part)
    return rows.first


def _image_loaded(img) -> bool:
    return bool(img.evaluate("el => el.complete && el.naturalWidth > 50 && el.naturalHeight > 50"))


def test_catalog_and_lineage_list_every_asset_by_its_full_name(page, artifacts):
    groups = _asset_groups()
    assert {"human", "robot", "training", "evaluation"} <= set(groups)
    every = sorted(a for names in groups.values() for a in names)
    page.set_viewport_size({"width": 1920, "height": 60 * len(every) + 600})  # the catalog draws visible rows only
    page.goto("/assets")
    for asset in every:
        page.get_by_text(asset, exact=True).first.wait_for()
    _shot(page, artifacts, "catalog")
    page.set_viewport_size({"width": 1920, "height": 1200})
    for group, assets in sorted(groups.items()):
        page.goto(f"/locations/{LOCATION}/asset-groups/{group}/lineage")
        # The graph draws the nodes in view; at 1920x1200 they are full nodes (a smaller window zooms out to
        # name-only nodes, which cut names over 18 characters in the middle, as "retarg…_trajectory" was; every
        # asset name is kept to 18, tests/test_assets_graph.py).
        drawn = page.get_by_text(__import__("re").compile("^(" + "|".join(assets) + ")$"))
        drawn.first.wait_for()
        labels = [t.strip() for t in drawn.all_inner_texts()]
        assert labels and set(labels) <= set(assets), (group, labels)
        cut = page.get_by_text("…_").all_inner_texts()
        assert not cut, (group, cut)
        _shot(page, artifacts, f"lineage-{group}")
    # A small window zooms the graph out to name-only nodes, where a name over 18 characters is cut in the
    # middle: every name must still be drawn whole (the only "…" left is the Materialize button's).
    page.set_viewport_size({"width": 800, "height": 500})
    for group, assets in sorted(groups.items()):
        page.goto(f"/locations/{LOCATION}/asset-groups/{group}/lineage")
        page.get_by_text(assets[0], exact=True).first.wait_for()
        texts = {t.strip() for t in page.locator("body").inner_text().split("\n")}
        assert set(assets) <= texts, (group, sorted(set(assets) - texts))
        cut = sorted(t for t in texts if "…" in t and not t.startswith("Materialize"))
        assert not cut, (group, cut)
        _shot(page, artifacts, f"lineage-{group}-zoomed-out")


def test_asset_page_renders_a_plot_from_its_metadata(page, artifacts):
    page.goto("/assets/human_trajectory")
    key = page.get_by_text("plot/human_trajectory/", exact=False).first
    key.wait_for()
    row = _plot_row(page, "plot/human_trajectory/")
    row.get_by_text("Show Markdown").click()
    dialog = page.get_by_role("dialog")
    img = dialog.locator("img[src^='data:image/png']").first
    img.wait_for()
    page.wait_for_function("el => el.complete && el.naturalWidth > 0", arg=img.element_handle())
    assert _image_loaded(img)
    drawn = img.bounding_box()  # as the dialog draws it, not only the PNG's own size
    assert drawn and drawn["width"] >= 600, drawn
    _shot(page, artifacts, "asset-plot")
    page.keyboard.press("Escape")
    # Curves are plots, not long lists: k*'s usable fraction over the diffusion steps.
    page.goto("/assets/kstar_annotations")
    row = _plot_row(page, "plot/kstar_annotations/", "_usable_fraction")
    row.get_by_text("Show Markdown").click()
    curve = page.get_by_role("dialog").locator("img[src^='data:image/png']").first
    curve.wait_for()
    page.wait_for_function("el => el.complete && el.naturalWidth > 0", arg=curve.element_handle())
    assert _image_loaded(curve)
    _shot(page, artifacts, "kstar-usable-fraction")


def test_checks_tab_shows_a_per_partition_result(page, artifacts):
    page.goto("/assets/human_trajectory?view=checks")
    page.get_by_text("trajectory_jumps").first.wait_for()
    page.get_by_text("Latest execution").first.wait_for()
    details = page.locator("main") if page.locator("main").count() else page.locator("body")
    partition = page.get_by_text("Partition", exact=True).first
    partition.wait_for()
    # The latest result names its demo partition (not "—").
    demos = [sample.human_id(i) for i in range(GOOD_HUMAN_DEMOS + 1)]
    latest = re.search(r"\nPartition\n([^\n]*)\n", details.inner_text())
    assert latest and latest.group(1).strip() in demos, latest and latest.group(0)
    _shot(page, artifacts, "checks-tab")
    page.get_by_text("Execution history").first.click()
    for demo in demos:  # every demo's evaluation is listed with its partition
        page.get_by_text(demo).first.wait_for()
    _shot(page, artifacts, "checks-history")


def test_report_asset_shows_the_results_table(page, artifacts):
    page.goto("/assets/report")
    row = page.locator("tr", has=page.get_by_text("report", exact=True)).first
    row.get_by_text("Show Markdown").click()
    dialog = page.get_by_role("dialog")
    table = dialog.locator("table").first
    table.wait_for()
    text = table.inner_text()
    assert "xdiffusion" in text.lower() or "x-diffusion" in text.lower(), text[:500]
    assert "push_plate" in dialog.inner_text()
    _shot(page, artifacts, "report-table")


def test_the_instance_shows_no_community_dialog(webserver):
    """The generated dagster.yaml sets `nux: enabled: false`: the UI is told not to open "Join the community"."""
    port = int(webserver.rsplit(":", 1)[1])
    assert _graphql(port, "{ shouldShowNux }")["data"]["shouldShowNux"] is False


def _report_dialog(page):
    page.goto("/assets/report")
    row = page.locator("tr", has=page.get_by_text("report", exact=True)).first
    row.get_by_text("Show Markdown").click()
    dialog = page.get_by_role("dialog")
    dialog.locator("table").first.wait_for()
    return dialog


def test_report_shows_every_image_and_fills_every_cell(page, artifacts):
    """The report as on disk: figures inline (no broken image), the k* and data tables filled from what the main
    job ran, and no "None" or "n/a": a section it did not run says so."""
    dialog = _report_dialog(page)
    images = dialog.locator("img")
    assert images.count() >= 3  # table, bars, usable fraction (and the classifier curves)
    for i in range(images.count()):
        image = images.nth(i)
        assert image.get_attribute("src").startswith("data:image/png;base64,")
        page.wait_for_function("el => el.complete", arg=image.element_handle())
        assert image.evaluate("el => el.naturalWidth > 0 && el.naturalHeight > 0"), i  # a broken image has 0
    cells = [c.strip() for c in dialog.locator("td").all_inner_texts()]
    assert cells and not [c for c in cells if c in ("None", "n/a", "nan", "")], cells
    text = dialog.inner_text()
    assert "None" not in text and "n/a" not in text.lower()
    kstar = re.search(r"\npush_plate\t0\t[^\n]*\t(\d\.\d\d)\t[\d.]+/[\d.]+/[\d.]+\n", text)  # share k*=K, accuracy
    assert kstar, text[text.find("5. Classifier"):][:800]
    data = re.search(r"\npush_plate\t2\t3\t2\t\d+\t[^\n]*" + sample.human_id(GOOD_HUMAN_DEMOS), text)
    assert data, text[text.find("Data and diagnostics"):][:800]
    assert "Not run here: needs rollouts of Robot only (DP) beside X-Diffusion's" in text
    _shot(page, artifacts, "report-full", dialog)


def test_a_failed_demo_check_turns_the_report_row_of_the_catalog_red(page, artifacts):
    """Demo 2's cut keypoint file: a red keypoint_coverage in its own partition, and every_demo_passes fails on
    the non-partitioned report, whose catalog row shows the failed check (a partitioned row shows counts only)."""
    bad = sample.human_id(GOOD_HUMAN_DEMOS)
    page.set_viewport_size({"width": 1920, "height": 60 * 40 + 600})  # the catalog draws visible rows only
    page.goto("/assets")
    name = page.get_by_text("report", exact=True).first
    name.wait_for()
    row = name.locator("xpath=ancestor::div[contains(@class,'rowGrid')][1]")
    row.locator("[aria-label='check_failed']").wait_for()
    assert "Materialized" in row.inner_text()
    _shot(page, artifacts, "catalog-report-row-failed-check", row)
    page.set_viewport_size({"width": 1920, "height": 1200})
    for asset in ("report", "task_demos"):
        page.goto(f"/assets/{asset}?view=checks")
        page.get_by_text("every_demo_passes").first.wait_for()
        details = page.locator("body")
        page.get_by_text("kept out of training").first.wait_for()
        text = details.inner_text()
        assert "Failed" in text and f"{bad} (keypoints_2d:keypoint_coverage: camera cam1 sees the hand in" in text, \
            text[:3000]
        _shot(page, artifacts, f"checks-{asset}-every-demo-passes")


def test_the_overview_timeline_draws_the_main_jobs_runs(page, artifacts, instance_world):
    """The main job creates its runs with the code location's origin (as the sensor's and the schedule's runs
    have it), so the Overview timeline, which skips runs without one, draws them: a row per job, and the run
    chunk's popover links to the main job's own runs."""
    with dg.DagsterInstance.from_config(str(instance_world / "home")) as instance:
        main = {r.dagster_run.run_id for r in instance.get_run_records(
            dg.RunsFilter(job_name="human_demo_job", tags={"xdiff/entry": "materialize_all"}))}
    assert len(main) == GOOD_HUMAN_DEMOS + 1
    page.goto("/overview/activity/timeline")
    row = page.locator("[class*='timelineRowContainer']").filter(
        has=page.locator("a[href$='/jobs/human_demo_job']"))
    row.wait_for(timeout=120_000)
    assert "No runs or scheduled ticks" not in page.locator("body").inner_text()
    row.locator("[class*='runChunk'] .chunk-popover-target").first.click()
    popover = page.locator(".bp5-popover").filter(has_text="human_demo_job")
    popover.locator("a[href*='/runs/']").first.wait_for()
    hrefs = popover.locator("a[href*='/runs/']").evaluate_all("els => els.map(e => e.getAttribute('href'))")
    shown = {m.group(0) for h in hrefs for m in [re.search(r"[0-9a-f]{8}-[0-9a-f-]{27}", h)] if m}
    assert shown and shown <= main, (hrefs, main)
    _shot(page, artifacts, "overview-timeline")


def test_the_retrain_schedule_preview_says_what_each_run_does(page, artifacts, instance_world):
    """After a new verdict of a push_plate demo, the tick preview lists one run per task; each request's tags say
    which retrains and which only refreshes its manifest. (Adds a task partition and an event to the instance:
    run last.)"""
    with dg.DagsterInstance.from_config(str(instance_world / "home")) as instance:
        instance.add_dynamic_partitions("tasks", ["pan_on_plate"])
        instance.report_runless_asset_event(dg.AssetMaterialization("robot_verdict", partition=sample.robot_id(0)))
    page.goto(f"/locations/{LOCATION}/schedules/retrain_schedule")
    page.get_by_role("button", name="Preview tick result").click()
    dialog = page.get_by_role("dialog").first
    dialog.get_by_role("button", name="Continue").click()
    dialog.get_by_text("Requested runs").wait_for()
    buttons = dialog.locator("tbody tr button")
    assert buttons.count() == 2, dialog.inner_text()
    _shot(page, artifacts, "tick-preview", dialog)
    does = []
    for i in range(buttons.count()):
        buttons.nth(i).click()
        tags = page.get_by_role("dialog").filter(has_text="Run configuration")
        tags.get_by_text("xdiff/does").wait_for()
        does += [line for line in tags.inner_text().split("\n") if line.startswith("xdiff/does")]
        _shot(page, artifacts, f"tick-preview-tags-{i}", tags)
        tags.get_by_role("button", name="OK").click()
        tags.wait_for(state="hidden")
    assert sorted(does) == ["xdiff/does: refresh manifest pan_on_plate (no new demos of its own; its training stays "
                            "as it is)", "xdiff/does: retrain push_plate (1 new demo output(s))"], does
