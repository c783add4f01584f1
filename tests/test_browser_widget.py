"""The course's widgets in a real browser: JupyterLab started by `./run.sh lab`, each widget driven
in headless Chromium through Playwright with real input events (mouse drags on the sliders, arrow
keys, Ctrl+clicks on the operator list, dropdowns by keyboard, clicks on toggle buttons), and
what it shows checked against numbers computed here: its figure (the PNG's bytes change) and its
numbers (the status line and its table). Screenshots and redraw times go to
$ROMANFLOW_SMOKE_ARTIFACTS/browser_widget/.

The widgets, each in a cell of one notebook generated here, as the course's notebooks build them:

    AdvantageExplorer    notebook 03: beta, tau, clip, task, operators, the episode-outcome filter
                         and the filtered-BC preset, on a small synthetic data set with known
                         operator offsets (WIDGET_CELL mirrors 03's cell: live controls, then the
                         static figure)
    HublExplorer         notebook 04: alpha, on two synthetic episodes whose targets are walked here
    TemperatureExplorer  notebook 01: the sampling temperature, on a stand-in for the toy flow (one
                         fixed z; the side and the jitter depend on T z)
    CostModelExplorer    notebook 06: H, flow blocks, student depth and batch, on the committed lite
                         reference's latency.json itself

The course's own notebooks need a run folder and minutes of training before their widgets appear
(notebook 03 needs notebook 02's checkpoints); the pipeline's smoke run executes them (tests/
test_notebooks.py) and the unit tests (tests/test_widgets.py) check the same classes' numbers. A
later cell holds the kernel busy until the test lets it go, as the remaining cells do under Run All.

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
from test_widgets import brute_hubl_target  # the same step-by-step walk as the unit tests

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
succeeded = (base + rng.normal(size=operator.size)) > 0.5  # episode outcomes: high advantage, more often
"""
# ESS falls with beta only until the clip saturates (then it rises again, every weight at the
# clip): from beta 0.3 at clip 20 the drags below stay on the falling side (minimum near 1.5).
BETA0, TAU0, CLIP0 = 0.3, 0.7, 20.0
WIDGET_CELL = f"""\
import matplotlib.pyplot as plt
from IPython.display import display
from romanflow_lite.tools import widgets
explorer = widgets.AdvantageExplorer(adv_by_tau, task, operator, beta={BETA0}, tau={TAU0},
                                     clip={CLIP0}, adv_label="A / std(A)", outcome=succeeded)
display(explorer.widget)  # as in notebook 03: the live controls first, the static figure below
fig = widgets.static_figure(adv_by_tau, task, operator, [({BETA0}, {TAU0}, {CLIP0}), (3.0, 0.9, {CLIP0})])
plt.show()
"""
HUBL_SRC = """\
import numpy as np
GAMMA, H = 0.9, 4


def episode_windows(T, success, rank, seed):
    \"\"\"One episode's windows as the chunk dataset gives them: padded with done 1 after its end.\"\"\"
    rng = np.random.default_rng(seed)
    r, d = np.zeros(T), np.zeros(T)
    if success:
        r[-1] = d[-1] = 1.0
    G = np.zeros(T + 1)
    for t in reversed(range(T)):
        G[t] = r[t] + GAMMA * (1 - d[t]) * G[t + 1]
    idx = np.arange(T)[:, None] + np.arange(H)
    pad = lambda x, fill: np.concatenate([x, np.full(H, fill)])
    return dict(label=("successful" if success else "failed") + f" episode {seed}", t=np.arange(T),
                rewards=pad(r, 0.0)[idx], dones=pad(d, 1.0)[idx], next_returns=pad(G[1:], 0.0)[idx],
                rank=np.full(T, rank), next_values=rng.uniform(0, 0.5, size=(T, H)), returns=G[:T])


hubl_episodes = [episode_windows(30, True, 0.9, 1), episode_windows(30, False, 0.4, 2)]
hubl_scores = np.array([0.0] * 4 + [0.1, 0.2, 0.3, 0.5, 0.6, 0.8])  # ranks: failures 0.4, 0.6 -> 0.9
"""
HUBL_CELL = """\
from IPython.display import display
from romanflow_lite.tools import widgets
hubl_explorer = widgets.HublExplorer(hubl_episodes, hubl_scores, hubl_scores > 0, GAMMA, alpha=0.2)
display(hubl_explorer.widget)
"""
TEMPERATURE_SRC = """\
import numpy as np
import torch
from romanflow_lite import toy
obstacle = toy.ObstacleTask()
offsets = np.array([-0.1, 0.0, 0.1])
z_fixed = np.random.default_rng(5).normal(size=(3, 60, obstacle.chunk * 2 + 1))


def stand_in(T):
    \"\"\"(3, 60, H, 2) paths: above where -o / 0.05 + 3 T z_0 > 0, jitter 0.08 T z (a flow's z = T z_fixed).\"\"\"
    out = []
    for c, o in enumerate(offsets):
        above = (-o / 0.05 + 3 * T * z_fixed[c, :, 0]) > 0
        clean = toy.mode_paths(torch.full((60,), float(o)), torch.as_tensor(above), obstacle).numpy()
        out.append(clean + 0.08 * T * z_fixed[c, :, 1:].reshape(60, obstacle.chunk, 2))
    return np.array(out)


paths_by_T = {round(0.1 * k, 2): stand_in(round(0.1 * k, 2)) for k in range(16)}
demo_p = toy.p_above(torch.tensor(offsets), obstacle).numpy()
"""
TEMPERATURE_CELL = """\
from IPython.display import display
from romanflow_lite.tools import widgets
temperature_explorer = widgets.TemperatureExplorer(paths_by_T, offsets, obstacle, demo_p, temperature=1.0)
display(temperature_explorer.widget)
"""
REFERENCE_LATENCY = "data/reference/lite/metaworld/results/latency.json"
COST_CELL = f"""\
from IPython.display import display
from romanflow_lite.base.files import project_path
from romanflow_lite.tools import widgets
cost_explorer = widgets.CostModelExplorer.from_reference(project_path("{REFERENCE_LATENCY}"))
display(cost_explorer.widget)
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
  const dropdowns = {};
  for (const d of box.querySelectorAll(".widget-dropdown")) {
    dropdowns[d.querySelector("label").innerText.trim()] = d.querySelector("select").value;
  }
  const tables = {};
  for (const t of box.querySelectorAll("table")) {
    tables[t.className] = Array.from(t.querySelectorAll("tr"), tr =>
      Array.from(tr.cells, c => c.innerText.trim())).slice(1);
  }
  const multi = box.querySelector(".widget-select-multiple select");
  const toggled = box.querySelector(".widget-toggle-button.mod-active");
  return {
    sha, shown,
    broken: shown && img.complete && img.naturalWidth === 0,
    html: Array.from(box.querySelectorAll(".widget-html-content"), e => e.innerText),
    rows: tables["weight-mass"] || [],
    tables, sliders, dropdowns,
    task: dropdowns["task"] || null,
    toggled: toggled ? toggled.innerText.trim() : null,
    operators: multi ? Array.from(multi.selectedOptions, o => o.value) : [],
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
                nbformat.v4.new_code_cell(HUBL_SRC + HUBL_CELL),
                nbformat.v4.new_code_cell(TEMPERATURE_SRC + TEMPERATURE_CELL),
                nbformat.v4.new_code_cell(COST_CELL),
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


EXPLORER, HUBL, TEMPERATURE, COST = ("rf-advantage-explorer", "rf-hubl-explorer", "rf-temperature-explorer",
                                     "rf-cost-model")


def _box(pg, kind=EXPLORER):
    return pg.locator(f".jp-OutputArea-output > .widget-vbox.{kind}").first


def _slider(pg, label, kind=EXPLORER):
    return _box(pg, kind).locator(".widget-hslider", has=pg.locator("label", has_text=re.compile(f"^{label}$")))


def _dropdown(pg, label, kind=EXPLORER):
    return _box(pg, kind).locator(".widget-dropdown", has=pg.locator("label", has_text=re.compile(f"^{label}$"))
                                  ).locator("select")


def _state(pg, kind=EXPLORER) -> dict:
    s = _box(pg, kind).evaluate(STATE_JS)
    # the status line: every HTML of the widget but the hint, which starts "Redrawn by the kernel"
    s["status"] = next((h for h in s["html"] if not h.startswith("Redrawn by the kernel")), "")
    if kind != EXPLORER:
        return s
    # two lines, the shown scheme's first: NF-IQL's and filtered BC's
    st = s["status"]
    m = re.search(r"n = (\d+) samples, clipped ([\d.]+)%[^\n]*?ESS = ([\d.]+)", st)
    s["n"], s["clipped_pct"], s["ess"] = (int(m[1]), float(m[2]), float(m[3])) if m else (0, None, None)
    m = re.search(r"NF-IQL weights[^\n]*share of weight on successful episodes ([\d.]+|undefined)", st)
    s["success_share"] = _number(m[1]) if m else None
    m = re.search(r"(\d+) of successful episodes, ESS = ([\d.]+) \(ESS/n = ([\d.]+)\), share of weight on "
                  r"successful episodes ([\d.]+|undefined)", st)
    s["n_successful"], s["fbc_ess"], s["fbc_success_share"] = (int(m[1]), float(m[2]), _number(m[4])) if m else (
        None, None, None)
    s["scheme"] = "filtered BC" if st.startswith("shown: filtered-BC weights") else "NF-IQL"
    s["mass"] = {r[0]: float(r[3]) for r in s["rows"]}
    s["mean_w"] = {r[0]: float(r[4]) for r in s["rows"]}
    s["fbc_mass"] = {r[0]: _number(r[5]) for r in s["rows"]}
    return s


def _number(text: str) -> float:
    return math.nan if text.startswith("undefined") else float(text)


def _settle(pg, before: dict, what: str, timings: dict, timeout=TIMEOUT_S, kind=EXPLORER) -> dict:
    """Wait for the widget to show something else than `before`, then for it to stop changing
    (a key held down sends several values); records the time to the first change."""
    t0 = time.monotonic()
    while (now := _state(pg, kind))["status"] == before["status"] and now["sha"] == before["sha"]:
        if time.monotonic() - t0 > timeout:
            pytest.fail(f"{what}: the widget did not change in {timeout} s (kernel "
                        f"{_kernel_status(pg)}); it shows {now['status']!r}")
        time.sleep(0.1)
    timings.setdefault("redraw_s", []).append([what, round(time.monotonic() - t0, 2)])
    while True:
        time.sleep(0.5)
        later = _state(pg, kind)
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
    return ns["adv_by_tau"], ns["task"], ns["operator"], ns["succeeded"]


def _expected(beta, tau, clip, task_filter="all", operators=("all",), episodes="all") -> dict:
    """Eq. 12 weights and filtered BC's 0/1 weights one sample at a time, and the numbers the
    widget should print."""
    adv, task, operator, succeeded = _data()
    wanted = {"all": (True, False), "successful episodes": (True,), "failed episodes": (False,)}[episodes]
    keep = [(task_filter in ("all", t)) and ("all" in operators or o in operators) and bool(s) in wanted
            for t, o, s in zip(task, operator, succeeded)]
    a = [x for x, k in zip(adv[tau], keep) if k]
    ops = [o for o, k in zip(operator, keep) if k]
    ok = [bool(s) for s, k in zip(succeeded, keep) if k]
    w = [min(math.exp(beta * x), clip) for x in a]
    fbc = [1.0 if s else 0.0 for s in ok]

    def shares(weights):
        total = sum(weights)
        return {o: (sum(x for x, p in zip(weights, ops) if p == o) / total if total else math.nan)
                for o in dict.fromkeys(ops)}
    total = sum(w)
    return {"n": len(a), "ess": total ** 2 / sum(x * x for x in w),
            "clipped_pct": 100 * sum(math.exp(beta * x) >= clip for x in a) / len(a),
            "mass": shares(w), "success_share": sum(x for x, s in zip(w, ok) if s) / total,
            "n_successful": sum(ok), "fbc_mass": shares(fbc),
            "fbc_ess": sum(fbc) ** 2 / sum(x * x for x in fbc) if sum(fbc) else 0.0,
            "fbc_success_share": 1.0 if sum(fbc) else math.nan}


def _check_numbers(s: dict) -> dict:
    """What the widget prints against _expected at the settings its controls show."""
    beta, tau, clip = _settings(s)
    episodes = s["dropdowns"]["episodes"]
    exp = _expected(beta, tau, clip, s["task"], tuple(s["operators"]), episodes)
    where = (f"at beta {beta:.4g}, tau {tau}, clip {clip:.4g}, task {s['task']}, operators {s['operators']}, "
             f"episodes {episodes}")
    assert s["n"] == exp["n"], where
    assert s["ess"] == pytest.approx(exp["ess"], abs=0.051), where
    assert s["clipped_pct"] == pytest.approx(exp["clipped_pct"], abs=0.051), where
    assert s["mass"].keys() == exp["mass"].keys(), where
    for op, m in exp["mass"].items():
        assert s["mass"][op] == pytest.approx(m, abs=0.00051), f"{op} {where}"
        assert s["fbc_mass"][op] == pytest.approx(exp["fbc_mass"][op], abs=0.00051, nan_ok=True), f"{op} {where}"
    assert s["success_share"] == pytest.approx(exp["success_share"], abs=0.00051), where
    assert s["n_successful"] == exp["n_successful"], where
    assert s["fbc_ess"] == pytest.approx(exp["fbc_ess"], abs=0.051), where
    assert s["fbc_success_share"] == pytest.approx(exp["fbc_success_share"], abs=0.00051, nan_ok=True), where
    return exp


def _shot(pg, artifacts: Path, name: str, kind=EXPLORER) -> None:
    _box(pg, kind).screenshot(path=str(artifacts / f"{name}.png"))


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
    select = _dropdown(page, "task")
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


def _choose(pg, select, steps: int) -> None:
    """Pick an option of a dropdown by keyboard: open it, arrow down (or up) `steps`, Enter."""
    select.click()
    for _ in range(abs(steps)):
        pg.keyboard.press("ArrowDown" if steps > 0 else "ArrowUp")
    pg.keyboard.press("Enter")


def test_episode_filter_and_the_filtered_bc_preset(lab, page, artifacts, timings):
    _release(lab, page)
    before = _state(page)
    assert before["dropdowns"]["episodes"] == "all" and before["toggled"] == "NF-IQL weights"
    _check_numbers(before)
    _, _, _, succeeded = _data()
    # the advantages favour the successful episodes here, so NF-IQL leans on them a little
    assert before["success_share"] > succeeded.mean()

    _choose(page, _dropdown(page, "episodes"), 1)                      # all -> successful episodes
    ok = _settle(page, before, "episodes: successful, by keyboard", timings)
    assert ok["dropdowns"]["episodes"] == "successful episodes" and ok["n"] == succeeded.sum()
    assert ok["success_share"] == 1.0 and ok["sha"] != before["sha"]
    _check_numbers(ok)

    _choose(page, _dropdown(page, "episodes"), -1)                     # back to all
    back = _settle(page, ok, "episodes: all, by keyboard", timings)
    assert back["n"] == 360
    _box(page).locator("button.widget-toggle-button", has_text="filtered-BC weights").click()
    preset = _settle(page, back, "filtered-BC preset clicked", timings)
    assert preset["toggled"] == "filtered-BC weights" and preset["scheme"] == "filtered BC"
    assert preset["sha"] != back["sha"]                                  # the left panel: w in {0, 1}
    # w = 1 on successful episodes: all the weight there, ESS = their number
    assert preset["fbc_success_share"] == 1.0 and preset["fbc_ess"] == pytest.approx(succeeded.sum())
    exp = _check_numbers(preset)
    assert exp["fbc_ess"] / exp["n"] < exp["ess"] / exp["n"] or exp["fbc_mass"] != exp["mass"]
    _shot(page, artifacts, "10_filtered_bc_preset")

    _choose(page, _dropdown(page, "episodes"), 2)                      # all -> failed episodes
    failed = _settle(page, preset, "episodes: failed under the preset", timings)
    assert failed["n"] == (~succeeded).sum() and failed["fbc_ess"] == 0.0
    assert math.isnan(failed["fbc_success_share"]) and all(math.isnan(m) for m in failed["fbc_mass"].values())
    _check_numbers(failed)

    _box(page).locator("button.widget-toggle-button", has_text="NF-IQL weights").click()
    nfiql = _settle(page, failed, "NF-IQL weights clicked", timings)
    assert nfiql["scheme"] == "NF-IQL" and nfiql["success_share"] == 0.0
    _choose(page, _dropdown(page, "episodes"), -2)
    assert _settle(page, nfiql, "episodes: all again", timings)["n"] == 360


# ---------------------------------------------------------------- HUBL's alpha (notebook 04)

def _hubl_expected(alpha: float) -> list[tuple[str, float, float, float]]:
    """Per episode: lambda = alpha rank (eq. 20), and the mean |target - G_t| of eq. 8's raw and of
    the relabeled targets (eq. 21), each window walked step by step."""
    ns = {}
    exec(HUBL_SRC, ns)
    gamma, out = ns["GAMMA"], []
    for e in ns["hubl_episodes"]:
        err = {}
        for a in (0.0, alpha):
            diffs = [abs(brute_hubl_target(e, w, a, gamma) - e["returns"][w]) for w in range(len(e["t"]))]
            err[a] = sum(diffs) / len(diffs)
        out.append((e["label"], alpha * e["rank"][0], err[0.0], err[alpha]))
    return out


def _check_hubl(s: dict) -> float:
    alpha = float(s["sliders"]["alpha"]["readout"])
    rows = s["tables"]["hubl-episodes"]
    for row, (label, lam, raw, new) in zip(rows, _hubl_expected(alpha), strict=True):
        assert row[0] == label and float(row[1]) == pytest.approx(lam, abs=5e-4), (alpha, row)
        assert float(row[2]) == pytest.approx(raw, abs=5e-5) and float(row[3]) == pytest.approx(new, abs=5e-5), row
    return alpha


def test_hubl_alpha_slider(lab, page, artifacts, timings):
    _release(lab, page)
    before = _state(page, HUBL)
    assert _check_hubl(before) == 0.2 and "lambda staircase" not in before["status"]
    _drag(page, _slider(page, "alpha", HUBL).locator(".noUi-handle"), 150)
    up = _settle(page, before, "HUBL alpha drag right", timings, kind=HUBL)
    alpha = _check_hubl(up)
    assert alpha > 0.2 and up["sha"] != before["sha"]
    # a larger alpha: every episode's targets closer to its observed return
    for b_row, u_row in zip(before["tables"]["hubl-episodes"], up["tables"]["hubl-episodes"]):
        assert float(u_row[3]) < float(b_row[3]) and u_row[2] == b_row[2]   # raw targets do not move
    assert f"every failed episode (40% of them) on one step, lambda {0.4 * alpha:.3f}" in up["status"]
    _shot(page, artifacts, "11_hubl_alpha", HUBL)

    _slider(page, "alpha", HUBL).locator(".noUi-handle").click()
    for _ in range(3):
        page.keyboard.press("ArrowLeft")
    keyed = _settle(page, up, "HUBL alpha arrow keys", timings, kind=HUBL)
    assert _check_hubl(keyed) == pytest.approx(alpha - 0.03)


# ---------------------------------------------------------------- the sampling temperature (notebook 01)

def _temperature_expected(T: float) -> list[tuple[float, float, float]]:
    """Per offset: P(above), P(above) of the demonstrator, hit rate, from the paths' geometry."""
    ns = {}
    exec(TEMPERATURE_SRC, ns)
    task, paths = ns["obstacle"], ns["paths_by_T"][T]
    mid, out = task.chunk // 2, []
    for c, o in enumerate(ns["offsets"]):
        above = [(p[mid - 1, 1] + p[mid, 1]) / 2 - o > 0 for p in paths[c]]
        hits = []
        for p in paths[c]:
            best = math.inf
            for (ax, ay), (bx, by) in zip(p[:-1], p[1:]):
                dx, dy = bx - ax, by - ay
                t = max(0.0, min(1.0, (-ax * dx + (o - ay) * dy) / max(dx * dx + dy * dy, 1e-12)))
                best = min(best, math.hypot(ax + t * dx, ay + t * dy - o))
            hits.append(best < task.radius)
        out.append((sum(above) / len(above), float(ns["demo_p"][c]), sum(hits) / len(hits)))
    return out


def _check_temperature(s: dict) -> float:
    T = float(s["sliders"]["T"]["readout"])
    rows = s["tables"]["temperature-stats"]
    for row, (p_above, demo, hit) in zip(rows, _temperature_expected(T), strict=True):
        assert float(row[1]) == pytest.approx(p_above, abs=5e-4), (T, row)
        assert float(row[2]) == pytest.approx(demo, abs=5e-4) and float(row[3]) == pytest.approx(hit, abs=5e-4)
    assert f"T = {T:.2f}" in s["status"]
    return T


def test_temperature_slider(lab, page, artifacts, timings):
    _release(lab, page)
    before = _state(page, TEMPERATURE)
    assert _check_temperature(before) == 1.0
    _slider(page, "T", TEMPERATURE).locator(".noUi-handle").click()
    for _ in range(10):                                                 # 1.0 -> 0.0 on the 0.1 grid
        page.keyboard.press("ArrowLeft")
    zero = _settle(page, before, "temperature arrow keys to 0", timings, kind=TEMPERATURE)
    assert _check_temperature(zero) == 0.0 and zero["sha"] != before["sha"]
    # T = 0: one path per offset, so each offset passes on one side only
    assert {float(r[1]) for r in zero["tables"]["temperature-stats"]} <= {0.0, 1.0}
    _shot(page, artifacts, "12_temperature_0", TEMPERATURE)
    _drag(page, _slider(page, "T", TEMPERATURE).locator(".noUi-handle"), 600)   # to the end of the grid
    hot = _settle(page, zero, "temperature drag right", timings, kind=TEMPERATURE)
    assert _check_temperature(hot) == 1.5
    # both modes at every offset once the temperature is high
    assert all(0 < float(r[1]) < 1 for r in hot["tables"]["temperature-stats"])


# ---------------------------------------------------------------- the cost model (notebook 06)

def _cost_expected(H: int, L: int, batch: int, depth_s: int) -> dict:
    """Notebook 06's cost table written out, with the reference's fitted coefficients."""
    from romanflow_lite.config import DistillConfig, FlowConfig
    ref = json.loads((REPO / REFERENCE_LATENCY).read_text())
    name = ref["student_profile"]["dataset"]
    f = FlowConfig.at(ref["scale"], chunk=ref["datasets"][name]["chunk"], action_dim=4)
    d = DistillConfig.at(ref["scale"])
    nc, m = f.n_context, ref["latency_model"]

    def ms(calls, token_layers, pairs, width):
        macs = batch * (12 * width * width * token_layers + 2 * width * pairs)
        return 1e3 * (m["fixed_s"] + m["per_layer_call_s"] * calls + m["per_mac_s"] * macs)
    naive = ms(L * H * f.depth, L * f.depth * sum(nc + j + 1 for j in range(H)),
               L * f.depth * sum((nc + j + 1) ** 2 for j in range(H)), f.width)
    cached = ms(L * H * f.depth, L * f.depth * (nc + H),
                L * f.depth * ((nc + 1) ** 2 + sum(nc + 1 + j for j in range(1, H))), f.width)
    stages = (L + 1) * depth_s
    student = ms(stages, stages * (nc + H), stages * (nc + H) ** 2, d.width)
    return {"teacher, naive inverse": naive, "teacher, cached inverse": cached, "one-step student": student}


def _check_cost(s: dict) -> dict:
    setting = {k: int(s["sliders"][k]["readout"]) for k in ("H", "blocks L", "student depth")}
    batch = int(s["dropdowns"]["batch"])
    exp = _cost_expected(setting["H"], setting["blocks L"], batch, setting["student depth"])
    rows = {r[0]: r for r in s["tables"]["cost-model"]}
    for policy, want in exp.items():
        assert float(rows[policy][3]) == pytest.approx(want, abs=0.006), (setting, batch, policy)
    speedup = exp["teacher, cached inverse"] / exp["one-step student"]
    assert f"predicted {speedup:.2f}x faster" in s["status"]
    return {**setting, "batch": batch, "speedup": speedup, "rows": rows}


def test_cost_model_sliders(lab, page, artifacts, timings):
    _release(lab, page)
    ref = json.loads((REPO / REFERENCE_LATENCY).read_text())
    name = ref["student_profile"]["dataset"]
    before = _state(page, COST)
    start = _check_cost(before)
    # at the timed sizes the trained policies' own timings stand beside the prediction
    trained = {r["policy"]: r["median_ms"] for r in ref["datasets"][name]["rows"] if r["threads"] == 1 and r["batch"] == 1}
    assert f"{trained['student']:.2f} (trained weights)" in start["rows"]["one-step student"][4]

    _drag(page, _slider(page, "H", COST).locator(".noUi-handle"), 120)
    longer = _settle(page, before, "cost model: H drag right", timings, kind=COST)
    grown = _check_cost(longer)
    assert grown["H"] > start["H"] and grown["speedup"] > start["speedup"] and longer["sha"] != before["sha"]
    _shot(page, artifacts, "13_cost_model_H", COST)

    _slider(page, "student depth", COST).locator(".noUi-handle").click()
    page.keyboard.press("ArrowRight")
    deeper = _settle(page, longer, "cost model: student depth arrow key", timings, kind=COST)
    assert _check_cost(deeper)["student depth"] == start["student depth"] + 1
    assert "not measured" in deeper["tables"]["cost-model"][2][4]      # nobody timed that student

    options = [str(b) for b in _dropdown(page, "batch", COST).evaluate("s => Array.from(s.options, o => o.value)")]
    steps = options.index(str(ref["sweep_batch"])) - options.index("1")
    _choose(page, _dropdown(page, "batch", COST), steps)
    batched = _settle(page, deeper, "cost model: batch by keyboard", timings, kind=COST)
    assert _check_cost(batched)["batch"] == ref["sweep_batch"]

    _slider(page, "blocks L", COST).locator(".noUi-handle").click()
    page.keyboard.press("ArrowLeft")
    fewer = _settle(page, batched, "cost model: blocks L arrow key", timings, kind=COST)
    assert _check_cost(fewer)["blocks L"] == start["blocks L"] - 1 and fewer["sha"] != batched["sha"]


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
    # outputs. (Not compared byte for byte after the Lab run: someone may be editing the
    # tracked notebooks of a working tree meanwhile.)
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
