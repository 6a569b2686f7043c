"""`hil view`: the live views in Rerun and Foxglove (hil.telemetry.view, hil.telemetry.views).

Real runs use the bench's own supervisor (udp_multicast in a private namespace, so root), the view
is a separate process attached to the run's hub, Chromium is Debian's, headless. Everything listens
on 127.0.0.1; every process a test starts is stopped by its PID (Chromium and the view's web-viewer
child by their process group, whose id is that PID); temp dirs, namespaces and /dev/shm files are
cleaned up even on failure. No timing assert: the side-by-side timing figures are measured, not
tested (docs/views.md).
"""
import asyncio
import base64
import contextlib
import glob
import json
import math
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from loopback import no_leftover_shm  # noqa: F401 (an autouse fixture)

from hil.can import netns
from hil.children import python_env
from hil.config import BusConfig, RunConfig
from hil.errors import RunError
from hil.net import free_port
from hil.telemetry.codec import TELEMETRY_DTYPES
from hil.telemetry.views.decimate import (
    DEFAULT_RATE_HZ,
    BinStream,
    bin_width,
    decimate_rows,
    decimate_series,
)

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = ROOT / "hil" / "telemetry" / "layouts" / "hil-view.json"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  # the web viewer is WebGL2/Wasm: SwiftShader renders it without a GPU
                  "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--window-size=1600,1000", "--hide-scrollbars", "--mute-audio",
                  "--disable-breakpad", "--disable-crash-reporter"]
needs_root = pytest.mark.skipif(os.geteuid() != 0,
                                reason="udp_multicast runs in a private network namespace, which needs root")


# -- fixtures and helpers ----------------------------------------------------------------------

@pytest.fixture(autouse=True)
def no_leftover_namespace():
    """No network namespace left behind by a test (no_leftover_shm sees to /dev/shm): those this
    process made, as another suite's come and go beside it."""
    ns = netns.of_process()
    yield
    assert netns.of_process() <= ns, f"network namespaces left behind: {netns.of_process() - ns}"


def children_of(pid: int) -> list[int]:
    out = []
    for stat in glob.glob("/proc/[0-9]*/stat"):
        try:
            fields = Path(stat).read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.split("/")[2]))
    return out


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is gone for our purposes
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def rss_mb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of a process in MB."""
    text = Path(f"/proc/{pid}/status").read_text()
    get = lambda key: int(re.search(rf"^{key}:\s+(\d+) kB", text, re.M).group(1)) / 1024
    return get("VmRSS"), get("VmHWM")


class View:
    """`python -m hil.telemetry.view ARGS` as a child in its own session; stopped by its PID."""

    def __init__(self, args: list[str], tmp: Path, name: str = "view"):
        self.log_path = tmp / f"{name}.log"
        self._log = open(self.log_path, "w")  # noqa: SIM115 - the child's output while it runs, closed by stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.telemetry.view", *args], stdin=subprocess.DEVNULL,
                                     stdout=self._log, stderr=subprocess.STDOUT, cwd=ROOT, env=python_env(),
                                     start_new_session=True)
        self.kids: set[int] = set()

    def text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for(self, pattern: str, timeout: float) -> re.Match:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.kids.update(children_of(self.proc.pid))
            m = re.search(pattern, self.text())
            if m:
                return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"view: no {pattern!r} within {timeout:g} s (exit {self.proc.poll()}):\n{self.text()}")

    def stop(self, timeout: float = 15.0) -> int | None:
        """SIGTERM (the view's way out), SIGKILL if it does not go; its children checked gone."""
        self.kids.update(children_of(self.proc.pid))
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        end = time.monotonic() + 5
        while any(alive(k) for k in self.kids) and time.monotonic() < end:
            time.sleep(0.05)
        left = [k for k in self.kids if alive(k)]
        for k in left:  # only the view's own children (the rerun web server), by PID
            os.kill(k, signal.SIGKILL)
        self._log.close()
        assert not left, f"the view left its children behind: {left}"
        return self.proc.returncode


def chromium_binary() -> str:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    pytest.fail("no chromium: install Debian's with `apt-get install -y chromium` (see docs/views.md)")


class Chromium:
    """Headless Chromium on one URL, driven over the DevTools protocol (on 127.0.0.1)."""

    def __init__(self, url: str, tmp: Path, width: int = 1600, height: int = 1000):
        self.udd = Path(tempfile.mkdtemp(prefix="chromium-", dir=tmp))
        self.size = (width, height)
        home = self.udd / "home"  # nothing of it lands in the real $HOME (crash reports, caches)
        env = dict(os.environ, HOME=str(home), XDG_CONFIG_HOME=str(home / ".config"),
                   XDG_CACHE_HOME=str(home / ".cache"), XDG_DATA_HOME=str(home / ".local" / "share"))
        self.proc = subprocess.Popen([chromium_binary(), *CHROMIUM_FLAGS, f"--user-data-dir={self.udd}",
                                      "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0", url],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, env=env,
                                     start_new_session=True,
                                     stderr=open(tmp / "chromium.log", "w"))  # noqa: SIM115 - the browser's log
        port_file = self.udd / "DevToolsActivePort"
        end = time.monotonic() + 30
        while time.monotonic() < end and not (port_file.exists() and port_file.read_text().strip()):
            assert self.proc.poll() is None, f"chromium exited: {(tmp / 'chromium.log').read_text()[-2000:]}"
            time.sleep(0.1)
        self.port = int(port_file.read_text().split()[0])

    def screenshot(self) -> bytes:
        return asyncio.run(self._screenshot())

    async def _screenshot(self) -> bytes:
        import websockets

        pages = json.load(urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/list", timeout=10))
        page = next(p for p in pages if p["type"] == "page")
        async with websockets.connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=10) as ws:
            async def call(i, method, params):
                await ws.send(json.dumps({"id": i, "method": method, "params": params}))
                while True:
                    m = json.loads(await asyncio.wait_for(ws.recv(), 60))
                    if m.get("id") == i:
                        return m
            w, h = self.size
            await call(1, "Emulation.setDeviceMetricsOverride",
                       {"width": w, "height": h, "deviceScaleFactor": 1, "mobile": False})
            m = await call(2, "Page.captureScreenshot", {"format": "png"})
        return base64.b64decode(m["result"]["data"])

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)  # its group: the browser's own children
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=5)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)  # renderers outliving the browser
        shutil.rmtree(self.udd, ignore_errors=True)


def pixel_figures(png: bytes) -> dict:
    """What a screenshot shows: distinct colours (4 bits per channel), the share of pixels away from
    the background, and the pixels of the actual contour's orange (255, 140, 0) in the X–Y view."""
    import io

    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int32)
    q = a // 16
    colours = int(np.unique(q[..., 0] * 256 + q[..., 1] * 16 + q[..., 2]).size)
    bg = np.median(a.reshape(-1, 3), axis=0)
    content = float((np.abs(a - bg).sum(axis=-1) > 40).mean())
    orange = int(((a[..., 0] > 220) & (a[..., 1] > 110) & (a[..., 1] < 170) & (a[..., 2] < 60)).sum())
    return {"colours": colours, "content": content, "orange": orange, "shape": a.shape}


def shows_plots(fig: dict) -> bool:
    # the loading screen: ~0.2 % content, ~20 orange pixels; the viewer with no data: no orange
    # beyond the toolbar's warning (~250 px); with the plots: ~10 % content, the contour >500 px
    return fig["content"] > 0.05 and fig["colours"] > 100 and fig["orange"] > 500


def nonlocal_listeners(pids) -> list[str]:
    out = subprocess.run(["ss", "-tlnpH"], capture_output=True, text=True, timeout=10).stdout
    bad = []
    for line in out.splitlines():
        if not any(f"pid={pid}," in line for pid in pids):
            continue
        local = line.split()[3]
        host = local.rsplit(":", 1)[0].strip("[]").split("%")[0]
        if host not in ("127.0.0.1", "::1", "::ffff:127.0.0.1"):
            bad.append(line)
    return bad


def listeners(pids) -> list[str]:
    out = subprocess.run(["ss", "-tlnpH"], capture_output=True, text=True, timeout=10).stdout
    return [ln for ln in out.splitlines() if any(f"pid={pid}," in ln for pid in pids)]


def real_run(out: Path, run_id: str, hub_port: int, duration: float, mode: str = "lockstep", on_start=None):
    """One run through the bench's supervisor, udp_multicast in a private namespace. A realtime
    one has the safety envelope lifted: these tests are about the views, and a stall of this
    machine must not end the run they watch."""
    from busrig import NO_ENVELOPE

    from hil.experiments import run as hilrun

    cfg = RunConfig(duration=duration, telemetry_hub=f"tcp/127.0.0.1:{hub_port}", mode=mode,
                    envelope=NO_ENVELOPE if mode == "realtime" else {})
    cfg.run_id = run_id
    cfg, busload = hilrun.prepare(cfg, BusConfig(), BusConfig.parse("udp_multicast"))
    return hilrun.run(cfg, out, busload, on_start=on_start)


# -- decimation ----------------------------------------------------------------------------------

RATE_S = 10.0          # seconds of input
INPUT_HZ = 5000.0      # the bench's rate per role


def every_nth(t, v, n=5):
    """The deliberately broken decimator: every Nth sample (the same output rate as ours at 5 kHz)."""
    return np.asarray(t)[::n], np.asarray(v)[::n]


def ours(t, v):
    return decimate_series(t, v, bin_width(DEFAULT_RATE_HZ))


def check_decimator(decimate, seed: int = 0):
    """The properties the views promise: every single-sample spike survives with its time, no value
    is invented, and the output rate is the documented one (DEFAULT_RATE_HZ per signal)."""
    rng = np.random.default_rng(seed)
    n = int(RATE_S * INPUT_HZ)
    t = np.arange(n) / INPUT_HZ
    v = 0.2 * np.sin(2 * np.pi * 1.3 * t) + 0.01 * rng.standard_normal(n)
    spikes = rng.choice(np.arange(10, n - 10), size=25, replace=False)
    signs = np.where(np.arange(spikes.size) % 2 == 0, 1.0, -1.0)
    v[spikes] = signs * (5.0 + np.arange(spikes.size))  # each spike its own height
    t_out, v_out = decimate(t, v)
    assert set(np.round(v_out, 12)) <= set(np.round(v, 12)), "the decimator invented values"
    for i, _s in zip(spikes, signs):
        hit = np.flatnonzero(v_out == v[i])
        assert hit.size == 1 and t_out[hit[0]] == t[i], f"the spike at t={t[i]:.4f} s did not survive"
    rate = t_out.size / RATE_S
    assert 0.95 * DEFAULT_RATE_HZ <= rate <= DEFAULT_RATE_HZ + 1, f"output rate {rate:.1f} Hz"
    assert np.all(np.diff(t_out) > 0), "output times not increasing"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_minmax_keeps_every_spike_at_the_documented_rate(seed):
    check_decimator(ours, seed)


def test_every_nth_sample_fails_the_same_test():
    with pytest.raises(AssertionError, match="did not survive"):
        check_decimator(every_nth)


def test_documented_rate_holds_for_any_input_rate():
    bin_s = bin_width(DEFAULT_RATE_HZ)
    assert bin_s == pytest.approx(0.002)
    for hz in (1000.0, 5000.0, 20000.0):  # 2, 10 and 40 samples per bin
        t = np.arange(int(5 * hz)) / hz
        t_out, _ = decimate_series(t, np.sin(40 * t), bin_s)
        assert t_out.size / 5.0 <= DEFAULT_RATE_HZ + 1
    t = np.arange(2000) / 200.0  # slower than the bins: passed through unchanged
    t_out, _v_out = decimate_series(t, np.cos(t), bin_s)
    np.testing.assert_array_equal(t_out, t)
    with pytest.raises(ValueError):
        bin_width(5.0)


def _rows(n: int, seed: int = 0, extra: bool = False) -> np.ndarray:
    """Controller-like telemetry rows at 5 kHz (optionally with a field the bench does not have)."""
    rng = np.random.default_rng(seed)
    dt = TELEMETRY_DTYPES["controller"]
    if extra:
        dt = np.dtype([*dt.descr, ("added_later", "<f4", (2,))])
    r = np.zeros(n, dt)
    r["seq"] = r["k"] = np.arange(n)
    r["t"] = np.arange(n) * 0.0002
    for name in ("u_x", "u_y", "eps_c", "eps_t", "xd", "yd"):
        r[name] = rng.standard_normal(n)
    r["theta_hat"] = rng.standard_normal((n, 8))
    r["theta_hat"][:, 7] = np.nan                       # PID: NaN, ignored
    r["theta_hat"][n // 3: n // 3 + 4, 6] = np.nan       # a few NaN among values
    r["wake_ns"] = rng.integers(0, 200_000, n)
    r["overrun"] = rng.random(n) < 0.01
    r["cmd_x"] = rng.integers(-32768, 32767, n)
    if extra:
        r["added_later"] = rng.standard_normal((n, 2))
    return r


def _expected_pair(v: np.ndarray) -> tuple:
    """The rule, independently: first minimum and first maximum ignoring NaN, in time order."""
    x = v.astype(np.float64)
    if np.all(np.isnan(x)):
        return (0, 0)
    i, j = int(np.nanargmin(x)), int(np.nanargmax(x))
    return (min(i, j), max(i, j))


@pytest.mark.parametrize("extra", [False, True])
def test_decimate_rows_pairs_each_fields_extremes_in_time_order(extra):
    rows = _rows(5003, extra=extra)
    bin_s = bin_width(DEFAULT_RATE_HZ)
    out, info = decimate_rows(rows, bin_s)
    assert out.dtype == rows.dtype
    starts = np.flatnonzero(np.diff(np.floor(rows["t"] / bin_s + 1e-9), prepend=-1))
    counts = np.diff(np.append(starts, rows.size))
    assert starts.size == 501 and counts[-1] == 3  # 500 bins of 10 samples, then 3
    assert out.size == int(np.where(counts == 1, 1, 2).sum())
    i = 0
    for b, s in enumerate(starts):
        e = starts[b + 1] if b + 1 < starts.size else rows.size
        seg = rows[s:e]
        n_out = 1 if seg.size == 1 else 2
        assert info.first[i] == s and info.last[i] == e - 1 and info.count[i] == seg.size
        for name in rows.dtype.names:
            cols = seg[name].reshape(seg.size, -1)
            got = out[name][i:i + n_out].reshape(n_out, -1)
            for j in range(cols.shape[1]):
                a, c = _expected_pair(cols[:, j])
                want = [cols[a, j], cols[c, j]][:n_out]
                np.testing.assert_array_equal(got[:, j], want, err_msg=f"bin {b} field {name}[{j}]")
        i += n_out
    assert i == out.size


def test_bin_stream_cut_anywhere_equals_the_whole():
    rows = _rows(12_345, seed=3)
    bin_s = bin_width(DEFAULT_RATE_HZ)
    rng = np.random.default_rng(4)
    stream = BinStream(bin_s)
    parts, i = [], 0
    while i < rows.size:
        n = int(rng.integers(1, 130))
        parts.append(stream.push(rows[i:i + n]))
        assert stream.held <= 10  # at most one open bin (10 samples at 5 kHz)
        i += n
    parts.append(stream.flush())
    joined = np.concatenate([p for p in parts if p is not None])
    assert joined.tobytes() == rows.tobytes()  # (bytes: NaN == NaN)
    streamed = [decimate_rows(p, bin_s)[0] for p in parts if p is not None and p.size]
    assert np.concatenate(streamed).tobytes() == decimate_rows(rows, bin_s)[0].tobytes()


# -- layout, blueprint and command line ------------------------------------------------------------

def _leaves(node):
    if isinstance(node, str):
        yield node
    else:
        yield from _leaves(node["first"])
        yield from _leaves(node["second"])


def test_foxglove_layout_plots_what_the_views_publish():
    from hil.telemetry.views.foxglove_view import BIN_FIELDS, TOPICS

    doc = json.loads(LAYOUT.read_text())
    assert set(doc) >= {"configById", "layout", "globalVariables", "userNodes", "playbackConfig"}
    cfg = doc["configById"]
    shown = set(_leaves(doc["layout"]))
    for panel in list(shown):
        if panel.startswith("Tab!"):
            shown |= {tab["layout"] for tab in cfg[panel]["tabs"]}
    assert shown == set(cfg), "every panel in the layout has a config and every config a place"
    fields = {TOPICS[r]: set(TELEMETRY_DTYPES[r].names) | set(BIN_FIELDS) for r in TOPICS}
    paths = []
    for panel, c in cfg.items():
        if panel.startswith("Plot!"):
            assert c["xAxisVal"] == "custom", panel
            paths += [c["xAxisPath"]["value"]] + [p["value"] for p in c["paths"]]
            topics = {p.split(".")[0] for p in [c["xAxisPath"]["value"]] + [p["value"] for p in c["paths"]]}
            assert len(topics) == 1, f"{panel}: a custom x axis pairs messages of one topic only"
    for path in paths:
        topic, field = path.split(".", 1)
        name = re.sub(r"\[\d+\]$", "", field)
        assert topic in fields and name in fields[topic], path
    wanted = {"eps_c", "eps_t", "u_x", "u_y", "wake_ns", "sync_to_rpdo_ns", "overrun", "xd", "yd"}
    assert wanted <= {p.split(".", 1)[1] for p in paths if p.startswith("/controller/")}
    assert {f"/controller/cycles.theta_hat[{j}]" for j in range(8)} <= set(paths)
    assert {"/plant/cycles.x", "/plant/cycles.y"} <= set(paths)
    assert cfg["RosOut!hilevents"]["topicToRender"] == "/events/log"
    assert cfg["RawMessages!hilevents"]["topicPath"] == "/events"


def test_rerun_blueprint_shows_every_entity():
    from hil.telemetry.views.rerun_view import SERIES, XY, blueprint

    bp = blueprint()  # builds with this rerun-sdk
    assert bp is not None
    text = Path(sys.modules["hil.telemetry.views.rerun_view"].__file__).read_text()
    origins = set(re.findall(r'origin="(/[^"]+)"', text))
    entities = {"/" + e for _r, e, *_ in SERIES} | {"/" + v[0] for v in XY.values()} | {"/overruns/count", "/events"}
    for e in entities:
        assert any(e == o or e.startswith(o + "/") for o in origins), f"{e} is in no view of the blueprint"


def test_the_command_is_registered_and_refuses_bad_arguments(tmp_path, capsys):
    from hil.cli import build_parser
    from hil.cli import main as cli_main

    parser = build_parser()
    args = parser.parse_args(["view", "--rerun"])
    assert args.func.__module__ == "hil.telemetry.view"
    with pytest.raises(SystemExit):
        parser.parse_args(["view"])  # --rerun or --foxglove
    with pytest.raises(SystemExit):
        parser.parse_args(["view", "--rerun", "--foxglove"])
    capsys.readouterr()
    not_mcap = tmp_path / "x.mcap"
    not_mcap.write_bytes(b"hello")
    for argv, what in ((["view", "--rerun", "--rate", "5"], "--rate"),
                       (["view", "--rerun", "--host", "example.org"], "--host"),
                       (["view", "--foxglove", "--save", str(tmp_path / "a.rrd")], "--save"),
                       (["view", str(not_mcap), "--foxglove"], "open a recording.mcap directly"),
                       (["view", str(not_mcap), "--rerun"], "not an MCAP file"),
                       (["view", "--rerun", "--connect", "tcp/10.1.2.3:7447", "--port", "0", "--grpc-port", "0",
                         "--wait", "0"], "telemetry stays on this machine")):
        assert cli_main(argv) == 2, argv
        err = capsys.readouterr().err
        assert what in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


# -- real runs -----------------------------------------------------------------------------------

def _ws_collect(url: str, topic: str, stop: threading.Event, out: dict) -> None:
    """A protocol-level Foxglove client: subprotocol foxglove.sdk.v1, subscribe to `topic`,
    keep every message-data frame (opcode 1, subscription id u32, log time u64, payload)."""
    import websockets

    async def go():
        deadline = time.monotonic() + 60
        while True:
            try:
                ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None, open_timeout=5)
                break
            except OSError:
                if time.monotonic() > deadline or stop.is_set():
                    raise
                await asyncio.sleep(0.2)
        async with ws:
            out["subprotocol"] = ws.subprotocol
            while not stop.is_set():
                try:
                    m = await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    continue
                if isinstance(m, str):
                    d = json.loads(m)
                    out.setdefault("ops", []).append(d.get("op"))
                    if d.get("op") == "advertise":
                        for ch in d["channels"]:
                            out.setdefault("topics", set()).add(ch["topic"])
                            if ch["topic"] == topic and "channel" not in out:
                                out["channel"] = ch
                                await ws.send(json.dumps({"op": "subscribe",
                                                          "subscriptions": [{"id": 1, "channelId": ch["id"]}]}))
                else:
                    op, sub, log_time = struct.unpack_from("<BIQ", m)
                    assert op == 1 and sub == 1
                    out.setdefault("messages", []).append((log_time, json.loads(m[13:])))
                    out["last"] = time.monotonic()

    try:
        asyncio.run(go())
    except Exception as exc:  # reported by the test
        out["error"] = repr(exc)


@pytest.fixture(scope="module")
def foxglove_run(tmp_path_factory):
    """A lockstep run (3 s, 15,000 cycles) with `hil view --foxglove` attached and a Foxglove
    client subscribed to the controller channel; then the view is stopped."""
    if os.geteuid() != 0:
        pytest.skip("udp_multicast runs in a private network namespace, which needs root")
    tmp = tmp_path_factory.mktemp("foxglove")
    hub, port, run_id = free_port(), free_port(), f"view-fox-{os.getpid()}"
    view = View(["--foxglove", "--run", run_id, "--connect", f"tcp/127.0.0.1:{hub}", "--port", str(port),
                 "--exit-after", "300"], tmp, "view-foxglove")
    stop, got = threading.Event(), {}
    client = threading.Thread(target=_ws_collect, args=(f"ws://127.0.0.1:{port}", "/controller/cycles", stop, got),
                              daemon=True)
    try:
        view.wait_for(r"foxglove server at ws://127\.0\.0\.1:\d+", 30)
        client.start()
        # subscribed before the run starts (the view advertises its channels at once): a lockstep
        # run's cycles may all be sent in less time than a client takes to subscribe
        end = time.monotonic() + 30
        while "channel" not in got and "error" not in got and time.monotonic() < end:
            time.sleep(0.05)
        before_run = "channel" in got
        idx = real_run(tmp / "run", run_id, hub, 3.0)
        view.wait_for(r"run \S+ ended", 30)
        end = time.monotonic() + 20
        while time.monotonic() < end and time.monotonic() - got.get("last", 0) < 2.0:
            time.sleep(0.2)
    finally:
        stop.set()
        client.join(10)
        rc = view.stop()
    yield {"out": tmp / "run", "idx": idx, "got": got, "view_log": view.text(), "view_rc": rc,
           "subscribed_before_run": before_run}


def test_a_foxglove_client_receives_the_recorded_values(foxglove_run):
    from hil.telemetry.recording import read_recording

    got = foxglove_run["got"]
    assert "error" not in got, got.get("error")
    assert foxglove_run["subscribed_before_run"], "the view did not advertise /controller/cycles before the run"
    assert got["subprotocol"] == "foxglove.sdk.v1"
    assert {"/controller/cycles", "/plant/cycles", "/events", "/events/log"} <= got["topics"]
    schema = json.loads(got["channel"]["schema"])
    assert got["channel"]["encoding"] == "json" and got["channel"]["schemaEncoding"] == "jsonschema"
    assert set(TELEMETRY_DTYPES["controller"].names) <= set(schema["properties"])
    assert foxglove_run["idx"]["lost_samples"]["total"] == 0
    assert foxglove_run["view_rc"] == 0, foxglove_run["view_log"]

    rec = read_recording(foxglove_run["out"] / "recording.mcap")
    rows = rec.rows["controller"]
    by_k = {int(k): i for i, k in enumerate(rows["k"])}
    bins: dict[tuple, list] = {}
    for _lt, msg in got.get("messages", []):
        bins.setdefault((msg["bin_first_k"], msg["bin_last_k"]), []).append(msg)
    assert bins, f"the client got no cycle message; the view said: {foxglove_run['view_log'][-400:]}"
    # from the first bin the view saw: a lockstep run in C may be cycling before the view has
    # subscribed, and what it sends from then on is what the view promises
    first = min(k0 for k0, _ in bins)
    assert first < rows["k"][-1] // 2, f"the view saw only the run's last bins (from k {first})"
    later = rows["t"][rows["k"] >= first]
    all_bins = np.unique(np.floor(later / bin_width(DEFAULT_RATE_HZ) + 1e-9)).size
    complete = compared = 0
    for (k0, k1), msgs in sorted(bins.items()):
        sel = rows[by_k[k0]:by_k[k1] + 1]
        assert list(sel["k"]) == list(range(k0, k1 + 1))
        if msgs[0]["bin_n"] != sel.size:
            continue  # the view missed some of this bin's samples
        complete += 1
        assert len(msgs) == (1 if sel.size == 1 else 2)
        assert msgs[0]["k"] == k0 and msgs[-1]["k"] == k1 and msgs[0]["t"] == float(sel["t"][0])
        for name in rows.dtype.names:
            cols = sel[name].reshape(sel.size, -1)
            for j in range(cols.shape[1]):
                a, b = _expected_pair(cols[:, j])
                for msg, i in zip(msgs, (a, b)):
                    want = cols[i, j].item()
                    want = None if isinstance(want, float) and math.isnan(want) else want
                    have = msg[name][j] if isinstance(msg[name], list) else msg[name]
                    assert have == want, f"bin k {k0}..{k1}, {name}[{j}]: view {have!r}, recording {want!r}"
                    compared += 1
    assert complete >= 0.9 * all_bins, f"{complete} complete bins of {all_bins}"
    assert compared > 50_000


def test_the_view_of_a_finished_or_cut_short_recording_needs_no_hub(foxglove_run, tmp_path):
    """The recording of the run above, after its hub is gone: complete, and cut at 60 %."""
    import rerun.chunk as rrc

    from hil.telemetry.recording import read_recording

    src = foxglove_run["out"] / "recording.mcap"
    cut = tmp_path / "cut.mcap"
    data = src.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    for path, state in ((src, "recording complete"), (cut, "recording cut short")):
        rrd = tmp_path / f"{path.stem}.rrd"
        view = View([str(path), "--rerun", "--port", "0", "--grpc-port", "0", "--save", str(rrd),
                     "--exit-after", "4"], tmp_path, f"view-{path.stem}")
        try:
            m = view.wait_for(r"rerun web viewer at (http://127\.0\.0\.1:\d+/\S+)", 60)
            view.wait_for(re.escape(state), 60)
            page = urllib.request.urlopen(m.group(1), timeout=10).read().decode()
            assert "Rerun" in page and "re_viewer" in page  # the web viewer, served from the wheel
            assert view.proc.wait(timeout=60) == 0, view.text()
        finally:
            view.stop()
        rec = read_recording(path)
        reader = rrc.RrdReader(rrd)
        assert reader.blueprints(), "no blueprint in the Rerun recording"
        rows = {}
        peak = None
        for chunk in reader.stream():
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
            if chunk.entity_path == "/error/eps_c" and not chunk.is_static:
                col = chunk.to_record_batch().column("Scalars:scalars").to_pylist()
                vals = [x for v in col for x in (v or [])]
                peak = max([peak or -math.inf, *vals])
        n = rec.rows["controller"].size
        assert n > 1000
        bins = np.unique(np.floor(rec.rows["controller"]["t"] / 0.002 + 1e-9)).size
        assert bins <= rows["/error/eps_c"] <= 2 * bins + 1  # min and max per bin
        assert peak == pytest.approx(float(np.nanmax(rec.rows["controller"]["eps_c"])) * 1e6, rel=1e-12)
        assert rows["/events"] == len(rec.events)
        assert rows.get("/xy/desired", 0) > 0 and rows.get("/xy/actual", 0) > 0
        for e in ("/error/eps_t", "/command/u_x", "/theta_hat/8", "/timing/wake", "/timing/sync_to_rpdo",
                  "/overruns/count"):
            assert rows.get(e, 0) > 0, e


@needs_root
def test_rerun_web_viewer_in_headless_chromium_shows_the_plots_during_a_run(tmp_path):
    hub, web, grpc = free_port(), free_port(), free_port()
    run_id = f"view-rerun-{os.getpid()}"
    view = View(["--rerun", "--run", run_id, "--connect", f"tcp/127.0.0.1:{hub}", "--port", str(web),
                 "--grpc-port", str(grpc), "--exit-after", "300"], tmp_path, "view-rerun")
    browser = None
    seen: dict = {"shots": []}
    try:
        m = view.wait_for(r"rerun web viewer at (http://127\.0\.0\.1:\d+/\S+)", 30)
        url = m.group(1)
        assert f"127.0.0.1%3A{grpc}" in url
        browser = Chromium(url, tmp_path)
        # let the viewer load (Wasm, WebGL on SwiftShader) before the run takes the CPUs
        end = time.monotonic() + 60
        while time.monotonic() < end and pixel_figures(browser.screenshot())["content"] < 0.01:
            time.sleep(1.0)

        def watch(procs):
            def go():
                try:
                    seen["listeners"] = listeners([view.proc.pid, *children_of(view.proc.pid)])
                    seen["nonlocal"] = nonlocal_listeners([view.proc.pid, *children_of(view.proc.pid)])
                    t0 = time.monotonic()
                    end = t0 + 90
                    while time.monotonic() < end and procs["controller"].poll() is None:
                        time.sleep(1.0)
                        t1 = time.monotonic()
                        png = browser.screenshot()
                        running = procs["controller"].poll() is None
                        fig = pixel_figures(png)
                        fig["at_s"], fig["took_s"] = round(t1 - t0, 1), round(time.monotonic() - t1, 1)
                        seen["shots"].append((running, fig))
                        if running and shows_plots(fig):
                            seen["png"] = png
                            if not os.environ.get("HIL_VIEWS_SCREENSHOT"):
                                # shown: the run need not go on (it is long enough for a screenshot
                                # that takes tens of seconds on a loaded host)
                                procs["controller"].send_signal(signal.SIGTERM)
                                break  # else: the last one while the run goes, for the README
                except Exception as exc:  # reported by the test
                    seen["error"] = repr(exc)
            t = threading.Thread(target=go, daemon=True)
            t.start()
            seen["thread"] = t

        # realtime, so that the run lasts as long as it says whatever the speed of its loops (a
        # lockstep run in C is over in seconds): long enough for the slowest screenshot; the
        # watcher ends it by SIGTERM once the plots show
        try:
            idx = real_run(tmp_path / "run", run_id, hub, 60.0, mode="realtime", on_start=watch)
        except RunError as exc:
            assert "stopped by SIGTERM" in str(exc) and "png" in seen, exc
            idx = exc.indexes
        seen["thread"].join(60)
    finally:
        if browser is not None:
            browser.stop()
        view.stop()
    assert "error" not in seen, seen["error"]
    assert "png" in seen, f"no screenshot with the plots while the run was going: {seen['shots']}"
    (tmp_path / "views_rerun.png").write_bytes(seen["png"])
    if os.environ.get("HIL_VIEWS_SCREENSHOT"):  # e.g. docs/views_rerun.png, for the README
        Path(os.environ["HIL_VIEWS_SCREENSHOT"]).write_bytes(seen["png"])
    assert len(seen["listeners"]) >= 2, seen["listeners"]  # the gRPC server and the web viewer
    assert not seen["nonlocal"], seen["nonlocal"]
    assert idx["lost_samples"]["total"] == 0


@needs_root
def test_attaching_and_detaching_views_mid_run_loses_no_sample(tmp_path):
    """A realtime run of 10 s (its length whatever the speed of its loops): a Rerun view attaches
    after 1.5 s and is stopped 1 s after it started watching; a Foxglove view then attaches with a
    client that subscribes and never reads (stuck) until the end. The run's recording has every
    sample."""
    import websockets.sync.client as wsc

    hub = free_port()
    run_id = f"view-attach-{os.getpid()}"
    seen: dict = {}
    views: list[View] = []

    def watch(procs):
        def go():
            try:
                time.sleep(1.5)
                a = View(["--rerun", "--run", run_id, "--connect", f"tcp/127.0.0.1:{hub}", "--port", "0",
                          "--grpc-port", "0", "--exit-after", "60"], tmp_path, "view-a")
                views.append(a)
                a.wait_for(r"watching run", 20)
                time.sleep(1.0)
                seen["a_rc"] = a.stop()
                port = free_port()
                b = View(["--foxglove", "--run", run_id, "--connect", f"tcp/127.0.0.1:{hub}", "--port", str(port),
                          "--backlog", "256", "--exit-after", "60"], tmp_path, "view-b")
                views.append(b)
                b.wait_for(r"watching run", 20)
                with wsc.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_queue=4,
                                 open_timeout=10) as ws:
                    end = time.monotonic() + 10
                    while time.monotonic() < end:
                        d = json.loads(ws.recv(timeout=5))
                        ch = [c for c in d.get("channels", []) if c["topic"] == "/controller/cycles"]
                        if ch:
                            ws.send(json.dumps({"op": "subscribe",
                                                "subscriptions": [{"id": 1, "channelId": ch[0]["id"]}]}))
                            seen["subscribed"] = True
                            break
                    # and never read again: the client is stuck until the run ends
                    while procs["controller"].poll() is None:
                        seen["b_rss"] = rss_mb(b.proc.pid)
                        time.sleep(0.5)
            except Exception as exc:  # reported by the test
                seen["error"] = repr(exc)
        t = threading.Thread(target=go, daemon=True)
        t.start()
        seen["thread"] = t

    try:
        idx = real_run(tmp_path / "run", run_id, hub, 10.0, mode="realtime", on_start=watch)
        seen["thread"].join(30)
    finally:
        rcs = [v.stop() for v in views]
    assert "error" not in seen, seen["error"]
    assert seen.get("subscribed"), "the stuck client never subscribed"
    assert idx["lost_samples"]["total"] == 0, idx["lost_samples"]
    assert seen["a_rc"] == 0 and rcs == [0, 0], [v.text() for v in views]
    for v in views:  # both views did receive, then stopped cleanly
        m = re.search(r"stopped: received (\d+) controller and (\d+) plant samples", v.text())
        assert m and int(m.group(1)) > 1000 and int(m.group(2)) > 1000, v.text()
    print(f"foxglove view with a stuck client: RSS {seen['b_rss'][0]:.0f} MB, peak {seen['b_rss'][1]:.0f} MB")


def test_a_run_that_ended_before_the_view_subscribed_is_seen_to_have_ended(monkeypatch):
    """The view found the run by its roles' tokens; a short run can end before the view's own
    subscription, whose history then holds no token and no end event comes: after GONE_S with no
    role alive, the run counts as ended. With a role alive it does not."""
    from hil.telemetry.session import loopback_session
    from hil.telemetry.views import pipeline

    monkeypatch.setattr(pipeline, "GONE_S", 0.3)
    ep = f"tcp/127.0.0.1:{free_port()}"
    with loopback_session("router", [ep]) as hub, loopback_session("client", [ep]) as role:
        gone = pipeline.LiveSource(hub, "short")
        assert not gone.ended()  # not yet: the tokens may still come
        token = role.liveliness().declare_token("hil/long/alive/controller")
        live = pipeline.LiveSource(hub, "long")
        time.sleep(0.6)
        assert gone.ended() and not live.ended(), live.alive
        token.undeclare()
        gone.close()
        live.close()
