"""The cohort report in a real headless Chromium: summary numbers, a drawn 3D view, no network.

Chromium is driven through the DevTools protocol (a minimal stdlib WebSocket client below):
the page's own network log, its rendered DOM values and clipped screenshots of the canvases.
Background traffic of Chromium itself goes to a local proxy that refuses everything.

Set ``SPINEFLOW_SAVE_SCREENSHOT=1`` to also write ``docs/report-screenshot.png`` from the
report at ``SPINEFLOW_SCREENSHOT_REPORT``, else ``reports/cohort_qc.html`` when it exists,
else the synthetic report built here.
"""

from __future__ import annotations

import base64
import http.server
import json
import os
import re
import shutil
import socket
import struct
import subprocess
import threading
import time
import urllib.request
import zlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from spineflow.report import build_cohort_report, find_subject_files
from spineflow.testing.report_sample import write_sample_results

pytestmark = pytest.mark.browser

CHROMIUM = os.environ.get("SPINEFLOW_CHROMIUM", "/usr/bin/chromium")
REPO = Path(__file__).resolve().parents[1]
WINDOW = (1400, 1000)
EVIL = "<script>alert(1)</script>"


class _RefusingProxy(http.server.ThreadingHTTPServer):
    """An HTTP proxy on loopback that answers every request with 403 (and records it)."""

    daemon_threads = True

    def __init__(self) -> None:
        self.requests: list[str] = []
        proxy = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def _refuse(self) -> None:
                proxy.requests.append(self.requestline)
                self.send_error(403)

            do_GET = do_POST = do_HEAD = do_PUT = do_OPTIONS = do_CONNECT = _refuse

            def log_message(self, *args) -> None:
                pass

        super().__init__(("127.0.0.1", 0), Handler)
        threading.Thread(target=self.serve_forever, daemon=True).start()

    def stop(self) -> None:
        self.shutdown()
        self.server_close()


class DevTools:
    """One headless Chromium and a DevTools session on its first page (stdlib only)."""

    def __init__(self, profile: Path, proxy_port: int, window: tuple[int, int] = WINDOW) -> None:
        profile.mkdir(parents=True, exist_ok=True)
        self.process = subprocess.Popen(
            [
                CHROMIUM,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--disable-extensions",
                "--disable-default-apps",
                "--no-pings",
                "--enable-unsafe-swiftshader",
                "--use-angle=swiftshader",
                "--hide-scrollbars",
                f"--user-data-dir={profile}",
                f"--window-size={window[0]},{window[1]}",
                "--force-device-scale-factor=1",
                f"--proxy-server=http://127.0.0.1:{proxy_port}",
                "--proxy-bypass-list=<-loopback>",
                "--remote-debugging-port=0",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        self.events: list[dict] = []
        self._next_id = 0
        try:
            port = self._port(profile / "DevToolsActivePort")
            opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
            for _ in range(100):
                pages = json.loads(opener.open(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
                pages = [p for p in pages if p.get("type") == "page"]
                if pages:
                    break
                time.sleep(0.1)
            self._connect(pages[0]["webSocketDebuggerUrl"])
        except BaseException:
            self.close()
            raise

    def _port(self, path: Path) -> int:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if path.exists() and path.read_text().strip():
                return int(path.read_text().split()[0])
            if self.process.poll() is not None:
                raise RuntimeError(f"chromium exited with {self.process.returncode}")
            time.sleep(0.05)
        raise TimeoutError("chromium did not open its DevTools port")

    def _connect(self, url: str) -> None:
        match = re.match(r"ws://([^/:]+):(\d+)(/.*)", url)
        host, port, path = match.group(1), int(match.group(2)), match.group(3)
        self.sock = socket.create_connection((host, port), timeout=60)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                "Sec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        response = b""
        while b"\r\n\r\n" not in response:
            response += self.sock.recv(4096)
        head, self._buffer = response.split(b"\r\n\r\n", 1)
        assert head.startswith(b"HTTP/1.1 101"), head

    def _read(self, n: int) -> bytes:
        while len(self._buffer) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("DevTools socket closed")
            self._buffer += chunk
        data, self._buffer = self._buffer[:n], self._buffer[n:]
        return data

    def _receive(self) -> dict:
        message = b""
        while True:
            first, second = self._read(2)
            length = second & 0x7F
            if length == 126:
                length = struct.unpack(">H", self._read(2))[0]
            elif length == 127:
                length = struct.unpack(">Q", self._read(8))[0]
            payload = self._read(length)
            opcode = first & 0x0F
            if opcode == 8:
                raise ConnectionError("DevTools socket closed by chromium")
            if opcode in (9, 10):
                continue
            message += payload
            if first & 0x80:
                return json.loads(message)

    def send(self, method: str, **params) -> dict:
        """Call a DevTools method; events arriving meanwhile go to ``self.events``."""
        self._next_id += 1
        payload = json.dumps({"id": self._next_id, "method": method, "params": params}).encode()
        mask = os.urandom(4)
        header = bytes([0x81])
        if len(payload) < 126:
            header += bytes([0x80 | len(payload)])
        elif len(payload) < 1 << 16:
            header += bytes([0x80 | 126]) + struct.pack(">H", len(payload))
        else:
            header += bytes([0x80 | 127]) + struct.pack(">Q", len(payload))
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(header + mask + masked)
        while True:
            message = self._receive()
            if message.get("id") == self._next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            self.events.append(message)

    def evaluate(self, expression: str):
        result = self.send("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in result:
            raise RuntimeError(result["exceptionDetails"])
        return result["result"].get("value")

    def open(self, url: str, ready: str = "true", timeout: float = 60.0) -> None:
        """Navigate and wait until the JS expression ``ready`` is truthy."""
        self.send("Page.navigate", url=url)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.evaluate(f"document.readyState === 'complete' && Boolean({ready})"):
                return
            time.sleep(0.2)
        raise TimeoutError(f"{url}: not ready ({ready})")

    def screenshot(self, x: float, y: float, width: float, height: float) -> bytes:
        """PNG of a page region in CSS px (document coordinates)."""
        result = self.send(
            "Page.captureScreenshot",
            format="png",
            captureBeyondViewport=True,
            clip={"x": x, "y": y, "width": width, "height": height, "scale": 1},
        )
        return base64.b64decode(result["data"])

    def requests(self) -> list[str]:
        return [
            e["params"]["request"]["url"]
            for e in self.events
            if e.get("method") == "Network.requestWillBeSent"
        ]

    def exceptions(self) -> list[dict]:
        return [e["params"] for e in self.events if e.get("method") == "Runtime.exceptionThrown"]

    def close(self) -> None:
        if getattr(self, "sock", None) is not None:
            self.sock.close()
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def _read_png(data: bytes) -> np.ndarray:
    """(h, w, 3) uint8 RGB of an 8-bit RGB/RGBA, non-interlaced PNG (stdlib zlib only)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    position, chunks, header = 8, [], None
    while position < len(data):
        length, kind = struct.unpack(">I4s", data[position : position + 8])
        body = data[position + 8 : position + 8 + length]
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            chunks.append(body)
        position += 12 + length
    width, height, depth, colour, _, _, interlace = header
    assert depth == 8 and colour in (2, 6) and interlace == 0, header
    channels = 3 if colour == 2 else 4
    raw = np.frombuffer(zlib.decompress(b"".join(chunks)), dtype=np.uint8)
    stride = width * channels
    rows = raw.reshape(height, stride + 1)
    image = np.zeros((height, stride), dtype=np.int64)
    previous = np.zeros(stride, dtype=np.int64)
    for row in range(height):
        kind, line = rows[row, 0], rows[row, 1:].astype(np.int64)
        if kind == 0:
            out = line
        elif kind == 2:
            out = (line + previous) & 255
        else:
            out = np.zeros(stride, dtype=np.int64)
            for i in range(stride):
                left = out[i - channels] if i >= channels else 0
                up = previous[i]
                corner = previous[i - channels] if i >= channels else 0
                if kind == 1:
                    predictor = left
                elif kind == 3:
                    predictor = (left + up) // 2
                else:
                    p = left + up - corner
                    pa, pb, pc = abs(p - left), abs(p - up), abs(p - corner)
                    predictor = left if pa <= pb and pa <= pc else (up if pb <= pc else corner)
                out[i] = (line[i] + predictor) & 255
        image[row] = out
        previous = out
    return image.reshape(height, width, channels)[:, :, :3].astype(np.uint8)


CANVASES = """Array.from(document.querySelectorAll('canvas.view3d')).map(c => {
  const r = c.getBoundingClientRect();
  return {x: r.left + scrollX, y: r.top + scrollY, w: r.width, h: r.height,
          renderer: c.getAttribute('data-renderer'), drawn: c.getAttribute('data-drawn'),
          triangles: Number(c.getAttribute('data-triangles'))};
})"""
SUMMARY = """Object.fromEntries(Array.from(document.querySelectorAll(
  '[id^=summary-], [id^=flags-]')).map(e => [e.id, e.textContent.trim()]))"""
READY = "document.documentElement.hasAttribute('data-report-errors')"


def _canvas_pixels(tools: DevTools, canvas: dict) -> tuple[float, int]:
    """(fraction of non-white pixels, distinct colours) of a canvas's screenshot."""
    image = _read_png(tools.screenshot(canvas["x"] + 2, canvas["y"] + 2, canvas["w"] - 4, canvas["h"] - 4))
    return float(np.any(image < 235, axis=2).mean()), len(np.unique(image.reshape(-1, 3), axis=0))


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        raise RuntimeError(f"Chromium not found at {CHROMIUM}: install the Debian chromium package")
    root = tmp_path_factory.mktemp("browser")
    write_sample_results(root / "results", failed={"bad": EVIL}, qc=True)
    report, csv = root / "reports" / "cohort_qc.html", root / "reports" / "cohort_metrics.csv"
    build_cohort_report(find_subject_files(root / "results"), report, csv, source=str(root / "results"))
    proxy = _RefusingProxy()
    tools = DevTools(root / "profile", proxy.server_address[1])
    try:
        tools.send("Network.enable")
        tools.send("Runtime.enable")
        tools.send("Page.enable")
        tools.open(report.as_uri(), READY)
        yield {"root": root, "report": report, "csv": csv, "tools": tools, "proxy": proxy}
    finally:
        tools.close()
        proxy.stop()


def test_summary_numbers_match_metrics_csv(browser):
    shown = {k: int(v) for k, v in browser["tools"].evaluate(SUMMARY).items()}
    frame = pd.read_csv(browser["csv"])
    assert shown["summary-rows"] == len(frame)
    assert shown["summary-structures"] == len(frame[["subject", "structure"]].drop_duplicates())
    assert shown["summary-subjects"] == frame["subject"].nunique() + 1  # + the failed one
    assert shown["summary-subjects-failed"] == 1
    for (variant, flag), count in frame.groupby(["variant", "flag"]).size().items():
        assert shown[f"flags-{variant}-{flag}"] == count
    rank = {"ok": 0, "warn": 1, "fail": 2}
    verdict = (
        frame[frame["variant"].isin(["raw", "smoothed"])]
        .assign(r=lambda f: f["flag"].map(rank))
        .groupby(["subject", "structure"])["r"]
        .max()
        .value_counts()
    )
    for flag, r in rank.items():
        assert shown[f"summary-verdict-{flag}"] == int(verdict.get(r, 0))
    assert shown["summary-verdict-fail"] >= 1  # the spiked vertebra


def test_failed_subject_id_is_shown_as_text_and_never_runs(browser):
    tools = browser["tools"]
    cells = tools.evaluate(
        "Array.from(document.querySelectorAll('#failed-subjects td')).map(t => t.textContent)"
    )
    assert EVIL in cells  # rendered as literal text
    assert tools.evaluate("document.querySelectorAll('td script, td b').length") == 0
    assert tools.evaluate("document.documentElement.getAttribute('data-report-errors')") == "0"
    assert tools.exceptions() == []


def test_3d_view_draws_a_non_blank_canvas(browser):
    tools = browser["tools"]
    canvases = tools.evaluate(CANVASES)
    assert len(canvases) >= 2
    # WebGL (SwiftShader) with Debian's chromium; the 2D fallback is tested on its own below
    assert all(c["drawn"] == "yes" and c["renderer"] in ("webgl", "2d") for c in canvases), canvases
    assert all(c["triangles"] > 500 for c in canvases)
    for canvas in canvases[:2]:
        non_white, colours = _canvas_pixels(tools, canvas)
        assert non_white > 0.05, (canvas, non_white)
        assert colours > 30, (canvas, colours)  # shaded, not a flat fill


def test_dragging_rotates_both_panels_together(browser):
    tools = browser["tools"]
    tools.evaluate("document.querySelector('section.subject-view').scrollIntoView()")
    canvases = tools.evaluate(CANVASES)[:2]
    before = [_read_png(tools.screenshot(c["x"], c["y"], c["w"], c["h"])) for c in canvases]
    view = tools.evaluate("[scrollX, scrollY]")
    x = canvases[0]["x"] - view[0] + canvases[0]["w"] / 2
    y = canvases[0]["y"] - view[1] + canvases[0]["h"] / 2
    tools.send("Input.dispatchMouseEvent", type="mousePressed", x=x, y=y, button="left", clickCount=1)
    for step in range(1, 6):
        tools.send(
            "Input.dispatchMouseEvent",
            type="mouseMoved",
            x=x + 30 * step,
            y=y + 5 * step,
            button="left",
            buttons=1,
        )
    tools.send(
        "Input.dispatchMouseEvent", type="mouseReleased", x=x + 150, y=y + 25, button="left", clickCount=1
    )
    after = [_read_png(tools.screenshot(c["x"], c["y"], c["w"], c["h"])) for c in canvases]
    for old, new in zip(before, after):
        assert old.shape == new.shape
        assert np.mean(np.any(old != new, axis=2)) > 0.01  # both panels redrawn, rotated


def test_flagged_table_sorts_on_click(browser):
    tools = browser["tools"]
    column = """Array.from(document.querySelectorAll('#flagged tbody tr')).map(r => r.cells[1].textContent)"""
    tools.evaluate("document.querySelectorAll('#flagged thead th')[1].click()")
    ascending = tools.evaluate(column)
    assert ascending == sorted(ascending) and len(ascending) >= 2
    tools.evaluate("document.querySelectorAll('#flagged thead th')[1].click()")
    assert tools.evaluate(column) == sorted(ascending, reverse=True)


def test_2d_canvas_fallback_draws_too(browser):
    tools = browser["tools"]
    tools.open(browser["report"].as_uri() + "?renderer=2d", READY)
    try:
        canvases = tools.evaluate(CANVASES)
        assert all(c["renderer"] == "2d" and c["drawn"] == "yes" for c in canvases), canvases
        for canvas in canvases[:2]:
            non_white, colours = _canvas_pixels(tools, canvas)
            assert non_white > 0.05 and colours > 30, (canvas, non_white, colours)
    finally:
        tools.open(browser["report"].as_uri(), READY)


def test_no_request_leaves_the_file(browser):
    tools, report = browser["tools"], browser["report"]
    requested = tools.requests()
    assert requested, "the network log recorded nothing, not even the report"
    assert all(url.split("?")[0].split("#")[0] == report.as_uri() for url in requested), requested
    text = report.read_text()
    assert re.search(r"""Content-Security-Policy" content="default-src &#x27;none&#x27;""", text)
    assert not re.search(r"""(?:src|href|action)\s*=\s*["']?\s*(?:https?:)?//""", text, re.I)
    assert not re.search(r"url\(\s*['\"]?(?:https?:)?//", text, re.I)
    # the same log does see a page that asks for the network (so this check can fail)
    probe = browser["root"] / "probe.html"
    probe.write_text('<!DOCTYPE html><img src="http://spineflow-probe.invalid/x.png">')
    tools.open(probe.as_uri())
    time.sleep(0.5)
    assert any("spineflow-probe.invalid" in url for url in tools.requests())
    tools.open(report.as_uri(), READY)


def test_save_screenshot_for_docs(browser):
    if os.environ.get("SPINEFLOW_SAVE_SCREENSHOT") != "1":
        return
    report = Path(os.environ.get("SPINEFLOW_SCREENSHOT_REPORT") or REPO / "reports" / "cohort_qc.html")
    if not report.exists():
        report = browser["report"]
    tools = browser["tools"]
    tools.open(report.resolve().as_uri(), READY)
    bottom = tools.evaluate(
        "(() => { const s = document.querySelector('section.subject-view');"
        " const r = s.getBoundingClientRect(); return r.bottom + scrollY + 12; })()"
    )
    png = tools.screenshot(0, 0, WINDOW[0], bottom)
    assert _read_png(png).shape[:2] == (round(bottom), WINDOW[0])
    target = REPO / "docs" / "report-screenshot.png"
    target.parent.mkdir(exist_ok=True)
    temporary = target.with_suffix(".png.tmp")
    temporary.write_bytes(png)
    os.replace(temporary, target)
