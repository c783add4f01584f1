"""The advantage-weight widget in a real browser: JupyterLab started by `./run.sh lab`, the widget
driven in headless Chromium through Playwright with real input events (mouse drags on the sliders,
arrow keys, Ctrl+clicks on the operator list), and what it shows checked against weights computed
here: its figure (the PNG's bytes change) and its numbers (ESS, clipped fraction, weight mass per
operator). Screenshots and redraw times go to $ROMANFLOW_SMOKE_ARTIFACTS/browser_widget/.

The notebook is generated here (WIDGET_CELL mirrors notebook 03's widget cell: the live
controls, then the static figure) on a small synthetic data set with known operator offsets:
notebook 03 itself needs notebook 02's checkpoints and a minute of training before its widget
appears, which the unit tests and the smoke run already cover. A later cell holds the kernel
busy until the test lets it go, as the remaining cells do under Run All.

Needs Debian's chromium (`./run.sh setup` installs it as root) and the playwright package
(requirements.txt); without them the test skips and says what is missing, except in CI
(ROMANFLOW_CI=1), where it fails.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import nbformat
import psutil
import pytest

REPO = Path(__file__).resolve().parents[1]
IN_CI = os.environ.get("ROMANFLOW_CI") == "1"
CHROMIUM = os.environ.get("ROMANFLOW_CHROMIUM", "chromium")
NOTEBOOK = "widget_check.ipynb"
TIMEOUT_S = 30              # the longest wait for one redraw or one page element
START_TIMEOUT_S = 120       # JupyterLab's start on a loaded machine
MAX_STEP_PER_PX = 0.02      # the beta slider may move beta by at most 2% per pixel

DATA_SRC = """\
import numpy as np
rng = np.random.default_rng(0)
# clean data has the highest advantages, eps the lowest; the pick task holds clean data only
operator = np.array(["clean", "gauss", "eps"] * 100 + ["clean"] * 60)
task = np.array(["reach", "push"] * 150 + ["pick"] * 60)
offset = {"clean": 1.0, "gauss": 0.0, "eps": -1.0}
base = np.array([offset[o] for o in operator]) + rng.normal(size=operator.size)
adv_by_tau = {tau: base - 2 * (tau - 0.5) for tau in (0.5, 0.7, 0.9)}  # V rises with tau
"""
# ESS falls with beta only until the clip saturates (then it rises again, every weight at the
# clip): from beta 0.3 at clip 20 the drags below stay on the falling side (minimum near 1.5).
BETA0, TAU0, CLIP0 = 0.3, 0.7, 20.0
WIDGET_CELL = f"""\
import matplotlib.pyplot as plt
from IPython.display import display
from romanflow_lite.tools import widgets
explorer = widgets.AdvantageExplorer(adv_by_tau, task, operator, beta={BETA0}, tau={TAU0},
                                     clip={CLIP0}, adv_label="A / std(A)")
display(explorer.widget)  # as in notebook 03: the live controls first, the static figure below
fig = widgets.static_figure(adv_by_tau, task, operator, [({BETA0}, {TAU0}, {CLIP0}), (3.0, 0.9, {CLIP0})])
plt.show()
"""
PATHS_CELL = """\
import os
from romanflow_lite.base.files import project_path
print("kernel cwd:", os.getcwd())
print("RUN_DIR runs/smoke ->", project_path("runs/smoke"))
"""
# Stands for the cells after the widget under Run All: busy until the test creates `release`.
LATER_CELL = """\
import pathlib, time
t0 = time.time()
while not pathlib.Path("release").exists() and time.time() - t0 < 300:
    time.sleep(0.2)
print("later cell finished")
"""

STATE_JS = """async (box) => {
  const img = box.querySelector("img.widget-image");
  let sha = null;
  if (img && img.src) {
    const bytes = await (await fetch(img.src)).arrayBuffer();
    const digest = new Uint8Array(await crypto.subtle.digest("SHA-256", bytes));
    sha = Array.from(digest, b => b.toString(16).padStart(2, "0")).join("");
  }
  const shown = !!img && getComputedStyle(img).display !== "none";
  const sliders = {};
  for (const s of box.querySelectorAll(".widget-hslider")) {
    const handle = s.querySelector(".noUi-handle");
    sliders[s.querySelector("label").innerText.trim()] = {
      readout: s.querySelector(".widget-readout").innerText.trim(),
      pos: handle.getAttribute("aria-valuetext")};
  }
  return {
    sha, shown,
    broken: shown && img.complete && img.naturalWidth === 0,
    html: Array.from(box.querySelectorAll(".widget-html-content"), e => e.innerText),
    rows: Array.from(box.querySelectorAll("table.weight-mass tr"), tr =>
      Array.from(tr.cells, c => c.innerText.trim())).slice(1),
    sliders,
    task: box.querySelector(".widget-dropdown select").value,
    operators: Array.from(box.querySelector(".widget-select-multiple select").selectedOptions,
                          o => o.value),
  };
}"""


# ---------------------------------------------------------------- what the test needs, or why not

def _stamp_ok(venv: Path) -> bool:
    want = hashlib.sha256((REPO / "requirements.txt").read_bytes()
                          + (REPO / "pyproject.toml").read_bytes()).hexdigest()
    stamp = venv / ".romanflow-installed"
    return stamp.is_file() and stamp.read_text().strip() == want


def _missing() -> str | None:
    if shutil.which(CHROMIUM) is None:
        return (f"Debian's chromium (`{CHROMIUM}`) is not installed: install it with "
                f"`apt-get install -y chromium` as root, which `./run.sh setup` does when run as root")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright package is not installed: run `./run.sh setup` (requirements.txt)"
    if not _stamp_ok(Path(sys.prefix)):
        return (f"{sys.prefix} is not set up for the current requirements.txt/pyproject.toml "
                f"(`./run.sh lab` would reinstall it): run `./run.sh setup`")
    return None


def _require_tools() -> None:
    why = _missing()
    if why and IN_CI:
        pytest.fail(f"CI runs the browser test, but {why}")
    if why:
        pytest.skip(why)


# ---------------------------------------------------------------- JupyterLab and the browser

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _write_notebook(path: Path) -> None:
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3 (ipykernel)",
                                 "language": "python"}
    nb.cells = [nbformat.v4.new_markdown_cell("Widget check, generated by tests/test_browser_widget.py"),
                nbformat.v4.new_code_cell(PATHS_CELL),
                nbformat.v4.new_code_cell(DATA_SRC + WIDGET_CELL),
                nbformat.v4.new_code_cell(LATER_CELL)]
    nbformat.write(nb, path)


def _lab_settings(folder: Path) -> None:
    """User settings: render every cell (no windowing), start the notebook's kernel without
    asking, no news pop-up over the notebook."""
    for plugin, value in {"notebook-extension/tracker": {"windowingMode": "none",
                                                         "autoStartDefaultKernel": True},
                          "apputils-extension/notification": {"fetchNews": "false",
                                                              "checkForUpdates": False}}.items():
        f = folder / "@jupyterlab" / f"{plugin}.jupyterlab-settings"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps(value))


def _tree_hashes(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.glob("[0-9]*")) if p.suffix in (".ipynb", ".py")}


def _stop(proc: subprocess.Popen, timeout: float = 20) -> None:
    """SIGTERM (Lab then shuts its kernels down), SIGKILL after `timeout`, then any child left
    (kernels run in their own session, so the process group does not reach them)."""
    try:
        kids = psutil.Process(proc.pid).children(recursive=True)
    except psutil.NoSuchProcess:
        kids = []
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    _, alive = psutil.wait_procs(kids, timeout=10)
    for p in alive:
        p.kill()


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory) -> Path:
    keep = os.environ.get("ROMANFLOW_SMOKE_ARTIFACTS")
    folder = Path(keep) / "browser_widget" if keep else tmp_path_factory.mktemp("browser_widget")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


@pytest.fixture(scope="module")
def timings(artifacts):
    record = {}
    yield record
    (artifacts / "timings.json").write_text(json.dumps(record, indent=1))


@pytest.fixture(scope="module")
def lab(tmp_path_factory, artifacts):
    """`./run.sh lab` on a temporary workspace holding the generated notebook, as root if we are."""
    _require_tools()
    root = tmp_path_factory.mktemp("lab")
    work = root / "workspace"
    work.mkdir()
    _write_notebook(work / NOTEBOOK)
    _lab_settings(root / "settings")
    tracked = _tree_hashes(REPO / "notebooks")
    port, token = _free_port(), secrets.token_hex(16)
    env = {**os.environ, "ROMANFLOW_WORKSPACE": str(work), "ROMANFLOW_VENV": sys.prefix,
           "JUPYTER_CONFIG_DIR": str(root / "config"), "JUPYTER_DATA_DIR": str(root / "data"),
           "JUPYTER_RUNTIME_DIR": str(root / "runtime"),
           "JUPYTERLAB_SETTINGS_DIR": str(root / "settings"),
           "JUPYTERLAB_WORKSPACES_DIR": str(root / "lab-workspaces")}
    log_path = artifacts / "jupyterlab.log"
    started = time.monotonic()
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            ["bash", str(REPO / "run.sh"), "lab", "--no-browser", f"--port={port}",
             "--ServerApp.port_retries=0", "--ServerApp.ip=127.0.0.1",
             f"--IdentityProvider.token={token}"],
            cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        base = f"http://127.0.0.1:{port}"
        while True:
            if proc.poll() is not None:
                pytest.fail(f"./run.sh lab exited with {proc.returncode}:\n"
                            + log_path.read_text()[-3000:])
            try:
                with urllib.request.urlopen(f"{base}/api/status?token={token}", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() - started > START_TIMEOUT_S:
                pytest.fail(f"JupyterLab did not answer in {START_TIMEOUT_S} s:\n"
                            + log_path.read_text()[-3000:])
            time.sleep(0.5)
        yield SimpleNamespace(url=f"{base}/lab/tree/{NOTEBOOK}?token={token}", base=base,
                              token=token, work=work,
                              tracked=tracked, start_s=time.monotonic() - started)
    finally:
        _stop(proc)


@pytest.fixture(scope="module")
def page(lab, artifacts, timings):
    """Chromium on the notebook, Run All clicked in the menu (the kernel stays busy in the
    last cell until a test releases it)."""
    from playwright.sync_api import sync_playwright

    marker = f"--romanflow-browser-test={secrets.token_hex(8)}"  # finds our chromium processes
    pw = sync_playwright().start()
    browser = None
    try:
        browser = pw.chromium.launch(executable_path=shutil.which(CHROMIUM), headless=True,
                                     args=["--no-sandbox", marker], timeout=60_000)
        pg = browser.new_page(viewport={"width": 1400, "height": 1100})
        pg.set_default_timeout(TIMEOUT_S * 1000)
        t0 = time.monotonic()
        pg.goto(lab.url)
        pg.wait_for_selector(".jp-Notebook .jp-Cell")
        _wait_idle(pg, START_TIMEOUT_S)
        timings["lab_start_s"] = round(lab.start_s, 2)
        timings["notebook_open_s"] = round(time.monotonic() - t0, 2)
        pg.click("li.lm-MenuBar-item:has-text('Run')")
        pg.click(".lm-Menu-item:has-text('Run All Cells')")
        t0 = time.monotonic()
        # the widget, or a cell's traceback (then every test would only wait for its timeout)
        pg.wait_for_selector("img.widget-image, [data-mime-type='application/vnd.jupyter.stderr']",
                             state="attached", timeout=START_TIMEOUT_S * 1000)
        error = pg.locator("[data-mime-type='application/vnd.jupyter.stderr']")
        if error.count():
            pytest.fail(f"a cell of the generated notebook failed:\n{error.first.inner_text()}")
        timings["widget_after_run_all_s"] = round(time.monotonic() - t0, 2)
        yield pg
    finally:
        try:
            if browser is not None:
                if browser.contexts and browser.contexts[0].pages:  # the last view, for a failure
                    browser.contexts[0].pages[0].screenshot(path=str(artifacts / "99_last.png"),
                                                            full_page=True, timeout=10_000)
                browser.close()
        finally:
            pw.stop()
            for p in psutil.process_iter(["cmdline"]):
                if marker in (p.info["cmdline"] or []):
                    p.kill()


# ---------------------------------------------------------------- reading and driving the widget

KERNEL_JS = """() => {
  // The status bar's kernel item reads "No Kernel | Initializing", "<kernel> | Connecting",
  // then "<kernel> | Idle" (and stays so while cells run); the execution indicator says
  // busy or idle, but "idle" already before the kernel is connected. Both, then.
  const item = Array.from(document.querySelectorAll(".jp-StatusBar-Item"),
                          e => e.innerText.trim()).find(t => / \\| [A-Z][a-z]+$/.test(t));
  if (!item || item.startsWith("No Kernel")) return "none";
  const phase = item.split(" | ").pop().toLowerCase();
  if (phase !== "idle" && phase !== "busy") return phase;
  return document.querySelector(".jp-Notebook-ExecutionIndicator").dataset.status;
}"""


def _kernel_status(pg) -> str:
    return pg.evaluate(KERNEL_JS)


def _wait_idle(pg, timeout=TIMEOUT_S) -> None:
    pg.wait_for_function(f"() => ({KERNEL_JS})() === 'idle'", timeout=timeout * 1000)


def _release(lab, pg) -> None:
    (lab.work / "release").touch()
    _wait_idle(pg, 60)


def _box(pg):
    return pg.locator(".jp-OutputArea-output > .widget-vbox").first


def _slider(pg, label):
    return _box(pg).locator(".widget-hslider", has=pg.locator("label", has_text=re.compile(f"^{label}$")))


def _state(pg) -> dict:
    s = _box(pg).evaluate(STATE_JS)
    status = next((h for h in s["html"] if "ESS" in h or "Nothing to show" in h), "")
    s["status"] = status
    m = re.search(r"n = (\d+) samples, clipped ([\d.]+)%.*ESS = ([\d.]+)", status)
    s["n"], s["clipped_pct"], s["ess"] = (int(m[1]), float(m[2]), float(m[3])) if m else (0, None, None)
    s["mass"] = {r[0]: float(r[3]) for r in s["rows"]}
    s["mean_w"] = {r[0]: float(r[4]) for r in s["rows"]}
    return s


def _settle(pg, before: dict, what: str, timings: dict, timeout=TIMEOUT_S) -> dict:
    """Wait for the widget to show something else than `before`, then for it to stop changing
    (a key held down sends several values); records the time to the first change."""
    t0 = time.monotonic()
    while (now := _state(pg))["status"] == before["status"] and now["sha"] == before["sha"]:
        if time.monotonic() - t0 > timeout:
            pytest.fail(f"{what}: the widget did not change in {timeout} s (kernel "
                        f"{_kernel_status(pg)}); it shows {now['status']!r}")
        time.sleep(0.1)
    timings.setdefault("redraw_s", []).append([what, round(time.monotonic() - t0, 2)])
    while True:
        time.sleep(0.5)
        later = _state(pg)
        if later == now and _kernel_status(pg) == "idle":
            return later
        now = later


def _drag(pg, handle, dx: float) -> None:
    handle.scroll_into_view_if_needed()
    box = handle.bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    pg.mouse.move(x, y)
    pg.mouse.down()
    pg.mouse.move(x + dx, y, steps=max(5, int(abs(dx)) // 8))
    pg.mouse.up()


def _settings(s: dict) -> tuple[float, float, float]:
    return (10 ** float(s["sliders"]["beta"]["pos"]), float(s["sliders"]["tau"]["readout"]),
            10 ** float(s["sliders"]["clip"]["pos"]))


# ---------------------------------------------------------------- the numbers, computed here

def _data():
    ns = {}
    exec(DATA_SRC, ns)
    return ns["adv_by_tau"], ns["task"], ns["operator"]


def _expected(beta, tau, clip, task_filter="all", operators=("all",)) -> dict:
    """Eq. 11 weights one sample at a time, and the numbers the widget should print."""
    adv, task, operator = _data()
    keep = [(task_filter in ("all", t)) and ("all" in operators or o in operators)
            for t, o in zip(task, operator)]
    a = [x for x, k in zip(adv[tau], keep) if k]
    ops = [o for o, k in zip(operator, keep) if k]
    w = [min(math.exp(beta * x), clip) for x in a]
    total = sum(w)
    return {"n": len(a), "ess": total ** 2 / sum(x * x for x in w),
            "clipped_pct": 100 * sum(math.exp(beta * x) >= clip for x in a) / len(a),
            "mass": {o: sum(x for x, p in zip(w, ops) if p == o) / total for o in dict.fromkeys(ops)}}


def _check_numbers(s: dict) -> dict:
    """What the widget prints against _expected at the settings its controls show."""
    beta, tau, clip = _settings(s)
    exp = _expected(beta, tau, clip, s["task"], tuple(s["operators"]))
    where = f"at beta {beta:.4g}, tau {tau}, clip {clip:.4g}, task {s['task']}, operators {s['operators']}"
    assert s["n"] == exp["n"], where
    assert s["ess"] == pytest.approx(exp["ess"], abs=0.051), where
    assert s["clipped_pct"] == pytest.approx(exp["clipped_pct"], abs=0.051), where
    assert s["mass"].keys() == exp["mass"].keys(), where
    for op, m in exp["mass"].items():
        assert s["mass"][op] == pytest.approx(m, abs=0.00051), f"{op} {where}"
    return exp


def _shot(pg, artifacts: Path, name: str) -> None:
    _box(pg).screenshot(path=str(artifacts / f"{name}.png"))


# ---------------------------------------------------------------- the tests, in the order they run

def test_run_all_shows_the_widget_before_the_kernel_is_free(lab, page, artifacts, timings):
    assert page.locator(".jp-OutputArea-output", has_text="later cell finished").count() == 0
    before = _state(page)
    assert before["shown"] and before["sha"] and before["n"] == 360
    assert _kernel_status(page) == "busy"
    hint = next(h for h in before["html"] if "Run All" in h)
    assert "only once they have finished" in hint

    _drag(page, _slider(page, "beta").locator(".noUi-handle"), 60)
    time.sleep(3)
    waiting = _state(page)
    assert _kernel_status(page) == "busy"
    # the handle moved, but the kernel has not redrawn: figure and numbers are the old ones
    assert float(waiting["sliders"]["beta"]["pos"]) > float(before["sliders"]["beta"]["pos"])
    assert (waiting["status"], waiting["sha"]) == (before["status"], before["sha"])
    page.screenshot(path=str(artifacts / "01_run_all_busy.png"))

    (lab.work / "release").touch()
    after = _settle(page, before, "beta drag queued under Run All", timings)
    assert after["sha"] != before["sha"] and after["ess"] < before["ess"]
    _check_numbers(after)
    page.screenshot(path=str(artifacts / "02_after_run_all.png"))


def test_live_controls_sit_above_the_static_figure(lab, page):
    _release(lab, page)
    cell = page.locator(".jp-Cell", has=_box(page))
    static = cell.locator(".jp-RenderedImage img").first
    assert _box(page).bounding_box()["y"] < static.bounding_box()["y"]


def test_relative_paths_mean_the_project_root_in_lab(lab, page):
    _release(lab, page)
    out = page.locator(".jp-OutputArea-output", has_text="kernel cwd").inner_text()
    assert f"kernel cwd: {lab.work}" in out                  # Lab runs the kernel beside the notebook
    assert f"runs/smoke -> {REPO / 'runs' / 'smoke'}" in out  # and RUN_DIR still means the root


def test_dragging_beta(lab, page, artifacts, timings):
    _release(lab, page)
    handle = _slider(page, "beta").locator(".noUi-handle")
    before = _state(page)
    _drag(page, handle, 60)
    up = _settle(page, before, "beta drag right", timings)
    step = float(up["sliders"]["beta"]["pos"]) - float(before["sliders"]["beta"]["pos"])
    per_px = 10 ** (step / 60) - 1
    timings["beta_change_per_px"] = round(per_px, 4)
    assert 0 < per_px <= MAX_STEP_PER_PX, f"beta moves {100 * per_px:.1f}% per pixel"
    assert _settings(up)[0] > _settings(before)[0]
    assert up["sha"] != before["sha"]                        # a new figure
    assert up["ess"] < before["ess"] and up["clipped_pct"] > before["clipped_pct"]
    _check_numbers(up)
    _shot(page, artifacts, "03_beta_raised")

    _drag(page, handle, -60)
    down = _settle(page, up, "beta drag left", timings)
    assert down["ess"] > up["ess"] and down["sha"] != up["sha"]
    _check_numbers(down)


def test_arrow_keys_move_beta_and_tau(lab, page, artifacts, timings):
    _release(lab, page)
    before = _state(page)
    _slider(page, "beta").locator(".noUi-handle").click()   # focus; a click on the handle keeps it
    for _ in range(4):
        page.keyboard.press("ArrowRight")
    keyed = _settle(page, before, "beta arrow keys", timings)
    ratio = _settings(keyed)[0] / _settings(before)[0]
    assert ratio == pytest.approx(10 ** (4 * 0.005), rel=1e-6)  # four steps of the log slider
    assert keyed["ess"] < before["ess"] and keyed["sha"] != before["sha"]
    _check_numbers(keyed)

    _slider(page, "tau").locator(".noUi-handle").click()
    page.keyboard.press("ArrowRight")
    tau = _settle(page, keyed, "tau arrow key", timings)
    assert tau["sliders"]["tau"]["readout"] == "0.9"
    # a higher tau puts V higher: every advantage drops, and with it every operator's mean weight
    assert all(tau["mean_w"][op] < keyed["mean_w"][op] for op in keyed["mean_w"])
    assert tau["sha"] != keyed["sha"]
    _check_numbers(tau)
    _shot(page, artifacts, "04_tau_0.9")


def test_dragging_clip(lab, page, artifacts, timings):
    _release(lab, page)
    before = _state(page)
    _drag(page, _slider(page, "clip").locator(".noUi-handle"), -80)
    low = _settle(page, before, "clip drag left", timings)
    assert _settings(low)[2] < _settings(before)[2]
    # a lower clip flattens the top of the weights: more samples at the clip, a larger ESS
    assert low["clipped_pct"] > before["clipped_pct"] and low["ess"] > before["ess"]
    assert low["sha"] != before["sha"]
    _check_numbers(low)
    _shot(page, artifacts, "05_clip_lowered")


def test_operator_toggles(lab, page, artifacts, timings):
    _release(lab, page)
    options = _box(page).locator(".widget-select-multiple select")

    def click(name, **kw):
        before = _state(page)
        options.locator(f"option[value='{name}']").click(**kw)
        return _settle(page, before, f"operator {'ctrl+' if kw else ''}click {name}", timings)

    s = click("clean")                                      # a plain click selects only clean
    assert s["operators"] == ["clean"] and s["mass"] == {"clean": 1.0}
    for name in ("gauss", "eps"):
        s = click(name, modifiers=["Control"])
    assert s["operators"] == ["clean", "gauss", "eps"]
    three = _check_numbers(s)
    assert three["mass"]["clean"] > 1 / 3 > three["mass"]["eps"]  # clean chunks get the weight

    s_without = click("gauss", modifiers=["Control"])       # deselect gauss: its mass is gone
    assert s_without["operators"] == ["clean", "eps"] and "gauss" not in s_without["mass"]
    assert sum(s_without["mass"].values()) == pytest.approx(1.0, abs=0.002)
    assert s_without["mass"]["clean"] > s["mass"]["clean"] and s_without["sha"] != s["sha"]
    _check_numbers(s_without)
    _shot(page, artifacts, "06_gauss_deselected")

    click("clean", modifiers=["Control"])
    empty = click("eps", modifiers=["Control"])             # every operator deselected
    assert empty["operators"] == [] and "no operator is selected" in empty["status"]
    assert not empty["shown"] and not empty["broken"] and not empty["rows"]
    assert not page.locator("img.widget-image").first.is_visible()
    _shot(page, artifacts, "07_nothing_selected")

    back = click("all")
    assert back["shown"] and not back["broken"] and back["n"] == 360
    _check_numbers(back)


def test_task_dropdown_by_keyboard(lab, page, artifacts, timings):
    _release(lab, page)
    select = _box(page).locator(".widget-dropdown select")
    before = _state(page)
    select.click()                                          # opens the list
    page.keyboard.press("ArrowDown")                        # all -> pick (sorted task names)
    page.keyboard.press("Enter")
    pick = _settle(page, before, "task by keyboard", timings)
    assert pick["task"] == "pick" and pick["n"] == 60 and list(pick["mass"]) == ["clean"]
    _check_numbers(pick)
    _shot(page, artifacts, "08_task_pick")
    select.click()
    page.keyboard.press("ArrowUp")
    page.keyboard.press("Enter")
    back = _settle(page, pick, "task by keyboard, back", timings)
    assert back["task"] == "all" and back["n"] == 360


def test_saving_writes_the_workspace_not_the_tracked_notebooks(lab, page, artifacts):
    _release(lab, page)
    saved = lab.work / NOTEBOOK
    mtime = saved.stat().st_mtime
    page.locator(".jp-Notebook .jp-Cell").first.click()
    page.keyboard.press("Control+s")
    t0 = time.monotonic()
    while saved.stat().st_mtime == mtime:
        assert time.monotonic() - t0 < TIMEOUT_S, "Ctrl+S did not save the notebook"
        time.sleep(0.2)
    time.sleep(1)
    nb = nbformat.read(saved, as_version=4)
    assert any(cell.get("outputs") for cell in nb.cells)     # Lab saved outputs: into the copy
    # run.sh copied the course's pairs into the workspace, byte for byte, and Lab serves that
    # folder only (a server writes nothing outside its root), so the tracked notebooks carry no
    # outputs. (Not compared byte for byte after the session: in a shared working tree someone
    # may be editing them meanwhile.)
    copies = _tree_hashes(lab.work)
    assert copies and copies.items() <= lab.tracked.items()
    assert {Path(n).stem for n in copies} == {Path(n).stem for n in lab.tracked}
    assert (lab.work / ".gitignore").read_text().strip() == "*"
    with urllib.request.urlopen(f"{lab.base}/api/contents?token={lab.token}", timeout=10) as r:
        served = {item["name"] for item in json.load(r)["content"]}
    assert NOTEBOOK in served and "release" in served and "notebooks" not in served
    for tracked in sorted((REPO / "notebooks").glob("[0-9]*.ipynb")):
        assert not any(c.get("outputs") for c in nbformat.read(tracked, as_version=4).cells), tracked
    page.screenshot(path=str(artifacts / "09_saved.png"), full_page=True)
