"""The MLflow UI in a real browser: the MLflow server on a free local port over the store of a
`mcgru compare` (smoke), headless Chromium (Debian's package) driven over the DevTools protocol
(tests/browser.py). Opened at the addresses mcgru gives (`mcgru.tracking.ui_url`), the experiment,
a training run and the comparison run are in model-training mode, show their descriptions, the
run list shows the metric columns and the comparison's figures are listed and displayed.

Screenshots go to $MCGRU_UI_SCREENSHOTS (`make ui-check`: ./ui-check/, ignored by git), else to
the test's temporary folder. Without Chromium the test skips, naming it, except under CI=true,
where `.ci/run` installs it and its absence fails.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from browser import Browser, find_chromium

from mcgru import tracking
from mcgru.config import TrackingConfig
from mcgru.tracking import descriptions

SERVER_START_S = 180  # the MLflow server starts in ~30 s on a loaded 2-core machine
PAGE_S = 60
MODEL_TRAINING_MODE = ("(() => { const links = [...document.querySelectorAll('nav a, aside a, a')]"
                       ".map(a => a.textContent.trim());"
                       " return links.includes('Model registry') && links.includes('Runs')"
                       " && !links.includes('Judges') && !links.includes('Prompts'); })()")
COMPARISON_FIGURES = ("mae_ranking.png", "ci_histogram.png", "time_histories.png", "table.csv", "table.json")


@pytest.fixture(scope="module")
def chromium():
    binary = find_chromium()
    if binary is None:
        message = ("chromium not found (Debian: apt-get install chromium; .ci/run installs it; or set "
                   "$CHROMIUM): the MLflow UI test needs a headless browser")
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    return binary


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def ui(comparison, tmp_path_factory):
    """`mlflow server` over the comparison's store on a free port; its base address. The server
    is ended (its process group) when the module's tests are done."""
    log = tmp_path_factory.mktemp("mlflow-ui") / "server.log"
    for attempt in range(3):  # a port taken between free_port() and the bind: try another
        port = free_port()
        server = subprocess.Popen(
            [sys.executable, "-m", "mlflow", "server", "--backend-store-uri",
             f"sqlite:///{comparison.root}/mlflow.db", "--host", "127.0.0.1", "--port", str(port),
             "--workers", "1"],
            stdout=open(log, "ab"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True, env={**os.environ, "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"})
        deadline = time.monotonic() + SERVER_START_S
        while time.monotonic() < deadline and server.poll() is None:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2)
                break
            except OSError:
                time.sleep(0.5)
        else:
            stop(server)
            if attempt == 2:
                pytest.fail(f"the MLflow server did not answer in {SERVER_START_S} s: {log.read_text()[-3000:]}")
            continue
        break
    yield f"http://127.0.0.1:{port}"
    stop(server)


def stop(server: subprocess.Popen) -> None:
    if server.poll() is None:
        os.killpg(server.pid, 15)  # its own session: the server and the workers it started
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, 9)
            server.wait(timeout=20)


@pytest.fixture(scope="module")
def screenshots(tmp_path_factory) -> Path:
    folder = Path(os.environ.get("MCGRU_UI_SCREENSHOTS") or tmp_path_factory.mktemp("screenshots"))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def close_assistant(browser: Browser) -> None:
    """Close MLflow's assistant panel, which opens by itself on a first visit."""
    browser.evaluate("document.querySelectorAll('[data-component-id=\"mlflow.assistant.chat_panel.close\"]')"
                     ".forEach(b => b.click())")


def show_whole_description(browser: Browser) -> None:
    """Expand the run's description ("Show more") unless it is expanded already: the UI is one
    page (its routes are the address's #...), so a description expanded on the previous run's page
    may stay expanded on this one."""
    shown = browser.wait_for(f"{visible_text('Show less')} ? 'less' : {visible_text('Show more')} ? 'more' : ''",
                             PAGE_S, "the description's Show more / Show less")
    if shown == "more":
        browser.click_text("Show more")
        browser.wait_for(visible_text("Show less"), PAGE_S, "the whole description")


def png_width(path: Path) -> int:
    """Pixel width of a PNG file (its IHDR chunk)."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", path
    return int.from_bytes(head[16:20], "big")


def visible_text(expression: str) -> str:
    return f"document.body.innerText.includes({expression!r})"


@pytest.mark.long  # run by `make test-long` (CI runs it after `make test`)
def test_the_ui_shows_the_experiment_a_run_and_the_comparison_in_model_training_mode(
        comparison, ui, chromium, screenshots):
    started = time.monotonic()
    experiment = comparison.experiment.experiment_id
    parent, run = comparison.parents[0], comparison.children["mcgru"]
    store = tracking.Store.from_config(TrackingConfig(tracking_uri=f"sqlite:///{comparison.root}/mlflow.db"))

    def address(*run_and_tab) -> str:
        return tracking.ui_url(ui, experiment, *run_and_tab)

    with Browser(chromium, width=1600, height=1400) as browser:
        # the experiment: model-training mode, its description, the run list with metric columns
        browser.navigate(address())
        browser.wait_for(MODEL_TRAINING_MODE, PAGE_S, "the sidebar of model-training mode")
        browser.wait_for(visible_text("MC-GRU surrogates of structural earthquake response"), PAGE_S,
                         "the experiment's description")
        header = ("[...document.querySelectorAll('.ag-header-cell')].map(c => c.textContent.trim())"
                  ".join('|')")
        browser.wait_for(f"['test/mae', 'test/r2', 'compare/mae'].every(c => ({header}).split('|').includes(c))",
                         PAGE_S, "the metric columns of the shared run-list view")
        browser.wait_for(visible_text(parent.info.run_name), PAGE_S, "the comparison run in the run list")
        close_assistant(browser)
        for button in ("mlflow.experiment.metadata_editor.expand_button",  # the whole description
                       "mlflow.experiment_page.shared_view.dismiss",  # the banner of a shared view
                       "codegen_mlflow_app_src_experiment-tracking_components_experiment-page_components_runs"
                       "_cells_runnamecellrenderer.tsx_46"):  # the comparison's children
            browser.evaluate(f"document.querySelectorAll('[data-component-id=\"{button}\"]').forEach(b => b.click())")
        browser.wait_for(visible_text("Metrics and their units"), PAGE_S, "the whole description")
        time.sleep(1)
        browser.screenshot(screenshots / "experiment.png")

        # a training run: model-training breadcrumb (Runs, not Evaluations), its description
        browser.navigate(address(run.info.run_id))
        browser.wait_for(visible_text(run.info.run_name), PAGE_S, "the run's page")
        browser.wait_for(MODEL_TRAINING_MODE, PAGE_S, "the sidebar of model-training mode")
        browser.wait_for(visible_text("trained on case bouc_wen"), PAGE_S, "the run's description")
        assert "Evaluations" not in browser.text()
        close_assistant(browser)
        show_whole_description(browser)
        time.sleep(1)
        browser.screenshot(screenshots / "run.png")

        # the comparison: its description, its figures listed, the MAE ranking displayed
        browser.navigate(address(parent.info.run_id))
        browser.wait_for(visible_text("Comparison on case bouc_wen"), PAGE_S, "the comparison's description")
        browser.wait_for(MODEL_TRAINING_MODE, PAGE_S, "the sidebar of model-training mode")
        close_assistant(browser)
        show_whole_description(browser)
        browser.wait_for(visible_text("compare/time_histories.png"), PAGE_S, "the list of the comparison's figures")
        time.sleep(1)
        browser.screenshot(screenshots / "comparison-overview.png")
        browser.navigate(address(parent.info.run_id, "artifacts/compare/mae_ranking.png"))
        listed = " && ".join(visible_text(name) for name in COMPARISON_FIGURES)
        browser.wait_for(listed, PAGE_S, f"the comparison's artifacts {', '.join(COMPARISON_FIGURES)}")
        for figure in ("mae_ranking.png", "time_histories.png", "ci_histogram.png"):
            browser.click_text(figure)  # the file in the artifact tree
            width = png_width(tracking.download(store, parent.info.run_id, f"compare/{figure}"))
            browser.wait_for(visible_text(f"compare/{figure}"), PAGE_S, f"compare/{figure} selected")
            browser.wait_for(f"[...document.images].some(i => i.src.startsWith('blob:') && i.complete"
                             f" && i.naturalWidth === {width})", PAGE_S, f"compare/{figure} displayed")
            browser.wait_for(MODEL_TRAINING_MODE, PAGE_S, "the sidebar of model-training mode")
            close_assistant(browser)
            time.sleep(1)
            browser.screenshot(screenshots / f"comparison-{figure}")
    assert comparison.experiment.tags[descriptions.EXPERIMENT_KIND_TAG] == descriptions.MODEL_TRAINING
    print(f"UI screenshots in {screenshots} ({time.monotonic() - started:.0f} s in the browser)")
