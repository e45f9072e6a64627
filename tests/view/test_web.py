"""The web viewer as a person would use it: serve a simulated run with ``RerunView(web=True)`` on
loopback, open the printed URL in headless Chromium and check the screenshot shows the plots.

Chromium is driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``, no extra
Python package): ``--screenshot`` with ``--virtual-time-budget`` fires before the viewer's
WebAssembly has loaded (virtual time does not wait for compilation), so the page is given real
time and screenshots are taken until the plot colours appear. Skipped without Chromium
(Debian: ``apt-get install chromium``).
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import subprocess
import time

import numpy as np
import pytest

CHROMIUM = next(
    (shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)),
    None,
)
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="headless Chromium not installed (Debian: apt-get install chromium)"
)

# line colours of agent.view.viewer's overview plots (sRGB)
PLOT_COLOURS = {
    "ore mass": (230, 140, 20),
    "flow": (40, 160, 220),
    "measured acceleration": (60, 200, 90),
    "thesis prediction": (240, 80, 160),
    "support residual": (220, 60, 60),
    "load factor": (250, 200, 40),
}


class _DevTools:
    """Minimal Chrome DevTools Protocol client over --remote-debugging-pipe (fds 3 and 4)."""

    def __init__(self, args: list[str]) -> None:
        to_chrome_r, self._w = os.pipe()
        self._r, from_chrome_w = os.pipe()

        def child_fds() -> None:  # in the child: its fd 3 reads commands, fd 4 writes replies
            a, b = os.dup(to_chrome_r), os.dup(from_chrome_w)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.proc = subprocess.Popen(
            [*args, "--remote-debugging-pipe"],
            preexec_fn=child_fds,
            close_fds=False,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._buf = b""
        self._id = 0

    def call(self, method: str, session: str | None = None, **params) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        while True:
            while b"\0" not in self._buf:
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise RuntimeError(f"chromium closed the DevTools pipe during {method}")
                self._buf += chunk
            raw, self._buf = self._buf.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def close(self) -> None:
        try:
            self.call("Browser.close")
        except (RuntimeError, OSError):
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()  # the browser we started
            self.proc.wait(10)
        for fd in (self._w, self._r):
            try:
                os.close(fd)
            except OSError:
                pass


def _colour_pixels(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 28) -> int:
    return int(np.sum(np.all(np.abs(img[..., :3].astype(int) - rgb) <= tol, axis=-1)))


def test_web_viewer_page_shows_the_plots(tmp_path):
    from PIL import Image

    from agent.monitor.config import AgentConfig
    from agent.monitor.pipeline import BinPipeline
    from agent.view.viewer import RerunView
    from drivers.sim_drivers import SimulatedDrivers
    from drivers.transport import free_port

    drivers = SimulatedDrivers("model-400-quake", seed=1)
    infos = drivers.channel_infos()
    pipe = BinPipeline(AgentConfig(), infos, start_ns=0)
    view = RerunView(
        infos, "tlo1", start_ns=0, web=True, grpc_port=free_port(), web_port=free_port()
    )
    browser = None
    try:
        assert view.wait_ready(30.0)
        assert view.url.startswith("http://127.0.0.1:")
        n = 0
        for blocks in drivers.blocks(14.0):
            for b in blocks:
                view.submit(pipe.ingest(b))
                n += 1
                if n % 500 == 0:
                    view.wait_idle(30.0)
        assert view.flush(30.0)
        assert view.dropped == 0

        browser = _DevTools(
            [
                CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync",
                f"--user-data-dir={tmp_path / 'chromium'}", "--window-size=1600,1000",
                "about:blank",
            ]
        )  # fmt: skip
        target = browser.call("Target.createTarget", url="about:blank")
        session = browser.call("Target.attachToTarget", targetId=target["targetId"], flatten=True)[
            "sessionId"
        ]
        browser.call(
            "Emulation.setDeviceMetricsOverride",
            session=session, width=1600, height=1000, deviceScaleFactor=1, mobile=False,
        )  # fmt: skip
        browser.call("Page.navigate", session=session, url=view.url)
        found: dict[str, int] = {}
        img = None
        settled = 0
        deadline = time.monotonic() + 45.0
        while time.monotonic() < deadline:
            time.sleep(3.0)
            shot = browser.call("Page.captureScreenshot", session=session, format="png")
            png = base64.b64decode(shot["data"])
            (tmp_path / "web.png").write_bytes(png)
            img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
            found = {k: _colour_pixels(img, c) for k, c in PLOT_COLOURS.items()}
            if sum(v >= 60 for v in found.values()) >= 5:
                settled += 1
                if settled >= 2:  # a second look once the plots have taken their ranges
                    break
        keep = os.environ.get("SILOQUAKE_SCREENSHOT")
        if keep:
            shutil.copy(tmp_path / "web.png", keep)
        assert img is not None and img.shape[:2] == (1000, 1600)
        assert float(img.std()) > 20.0, "blank page (loading screen or nothing drawn)"
        shown = [k for k, v in found.items() if v >= 60]
        assert len(shown) >= 5, f"plot colours on the page (pixels): {found}"
    finally:
        if browser is not None:
            browser.close()
        view.close(timeout_s=10.0)
