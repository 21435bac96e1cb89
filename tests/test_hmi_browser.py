"""The HMI page in a real browser: Debian's headless Chromium, driven by Selenium, against
:class:`workbench.hmi.HmiServer` on 127.0.0.1.

Chromium and its driver come from ``scripts/install-test-tools.sh`` (``./run test`` calls it). These
tests skip only when they are missing *and* the tests do not run as root (who could install them);
as root (CI) a missing browser is a failure.
"""

from __future__ import annotations

import os
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

from workbench.hmi import HmiServer

pytestmark = pytest.mark.timeout(60)

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--window-size=1280,800")

LABELS = {-2: "Press heel hard", -1: "Press heel", 0: "Rest", 1: "Press toes", 2: "Press toes hard"}


def _browser_missing() -> str | None:
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not os.access(p, os.X_OK)]
    return ", ".join(missing) if missing else None


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    missing = _browser_missing()
    if missing:
        if os.geteuid() != 0:
            pytest.skip(f"{missing} not installed and not root to install it "
                        "(run scripts/install-test-tools.sh as root)")
        pytest.fail(f"{missing} not installed although running as root: run scripts/install-test-tools.sh "
                    "(./run test does it before pytest)")
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    class LoopbackService(Service):
        """Talk to chromedriver on 127.0.0.1 (Selenium would say ``localhost``)."""

        @property
        def service_url(self) -> str:
            return f"http://127.0.0.1:{self.port}"

        def is_connectable(self) -> bool:
            from selenium.webdriver.common.utils import is_url_connectable
            return is_url_connectable(self.port, host="127.0.0.1")

    options = Options()
    options.binary_location = str(CHROMIUM)
    for arg in CHROMIUM_ARGS:
        options.add_argument(arg)
    options.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}")
    service = LoopbackService(executable_path=str(CHROMEDRIVER), service_args=["--allowed-ips=127.0.0.1"],
                              log_output=subprocess.DEVNULL)
    drv = webdriver.Chrome(service=service, options=options)
    drv.set_page_load_timeout(20)
    drv.set_script_timeout(10)
    try:
        yield drv
    finally:
        drv.quit()


@pytest.fixture
def server():
    hmi = HmiServer(host="127.0.0.1", port=0).start()
    yield hmi
    hmi.stop()


def state(indicator: int, *, t: float = 1.0, status: str = "running", cause=None,
          target: float = 12.0, actual: float = 9.5) -> dict:
    return {"time_s": t, "indicator": indicator, "target_angle_deg": target, "actual_angle_deg": actual,
            "status": status, "cause": cause}


def page_digit(drv) -> int | None:
    """The indicator as the patient reads it: the big digit's rendered text (U+2212 is the minus sign)."""
    text = drv.find_element("id", "indicator-digit").text.strip().replace("\u2212", "-")
    try:
        return int(text)
    except ValueError:
        return None


def is_stale(drv) -> bool:
    return drv.execute_script("return document.body.dataset.stale") == "true"


def wait_until(predicate, timeout_s: float, what: str) -> float:
    """Poll ``predicate`` every 20 ms; return the seconds it took, fail after ``timeout_s``."""
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout_s:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)
    return time.monotonic() - t0


def open_page(drv, url: str) -> None:
    drv.get(url)
    wait_until(lambda: not is_stale(drv), 10.0, "the page to connect")


def test_page_shows_each_published_indicator_and_takes_a_screenshot(driver, server, tmp_path):
    server.publish(state(0))
    open_page(driver, server.url)
    assert page_digit(driver) == 0
    latencies = {}
    for v in (1, -2, 0, 2, -1, 2):
        server.publish(state(v, t=5.0 + v))
        latencies[v] = wait_until(lambda: page_digit(driver) == v, 5.0, f"digit {v} on the page")
        assert driver.find_element("id", "indicator-label").text == LABELS[v]
        assert driver.execute_script("return document.body.dataset.indicator") == str(v)
    # Chevrons: as many as the intensity, pointing to the toes (v > 0); colour per direction.
    shown = driver.execute_script(
        "return ['chevron-1', 'chevron-2'].map(id => getComputedStyle(document.getElementById(id)).visibility)")
    assert shown == ["visible", "visible"]
    panel_bg = driver.execute_script(
        "return getComputedStyle(document.getElementById('indicator-panel')).backgroundColor")
    assert panel_bg == "rgb(216, 67, 21)"  # --toes-hard
    assert driver.find_element("id", "target-angle").text == "12.0"
    assert driver.find_element("id", "actual-angle").text == "9.5"
    assert driver.find_element("id", "status-text").text.upper() == "RUNNING"
    assert max(latencies.values()) < 1.0, f"publish-to-display latencies {latencies}"

    # Every resource the page loaded came from our server.
    origins = driver.execute_script(
        "return [location.origin].concat(performance.getEntriesByType('resource').map(e => new URL(e.name).origin))")
    assert set(origins) == {f"http://127.0.0.1:{server.port}"}

    png = tmp_path / "hmi-press-toes-hard.png"
    assert driver.save_screenshot(str(png))
    from PIL import Image
    with Image.open(png) as img:
        assert img.format == "PNG"
        img.load()
        assert img.width >= 1000 and img.height >= 600
        # The big digit's panel dominates the picture: the --toes-hard colour covers a large share.
        rgb = img.convert("RGB")
        sample = [rgb.getpixel((x, y)) for x in range(0, img.width, 16) for y in range(0, img.height, 16)]
        share = sum(1 for p in sample if abs(p[0] - 216) + abs(p[1] - 67) + abs(p[2] - 21) < 30) / len(sample)
        assert share > 0.25, f"indicator colour covers only {share:.0%} of the screen"
    out = os.environ.get("HMI_SCREENSHOT_DIR")  # to look at it: HMI_SCREENSHOT_DIR=/tmp pytest ...
    if out:
        Path(out, png.name).write_bytes(png.read_bytes())


def test_protective_stop_shows_the_cause(driver, server, tmp_path):
    server.publish(state(1, status="protective_stop", cause="pedal torque above limit"))
    open_page(driver, server.url)
    wait_until(lambda: driver.find_element("id", "cause").text == "pedal torque above limit", 5.0, "the cause")
    assert driver.find_element("id", "status-text").text.upper() == "PROTECTIVE STOP"
    assert driver.find_element("id", "indicator-label").text == "Stopped \u2014 relax your foot"
    bar = driver.execute_script("return getComputedStyle(document.getElementById('status-bar')).backgroundColor")
    assert bar == "rgb(198, 40, 40)"
    out = os.environ.get("HMI_SCREENSHOT_DIR")
    if out:
        driver.save_screenshot(str(Path(out, "hmi-protective-stop.png")))


def test_stopped_server_shows_stale_within_2_s_and_page_reconnects(driver, server):
    server.publish(state(-1))
    open_page(driver, server.url)
    wait_until(lambda: page_digit(driver) == -1, 5.0, "digit -1")
    port = server.port
    server.stop()
    took = wait_until(lambda: is_stale(driver), 2.0, "the stale display after the server stopped")
    banner = driver.find_element("id", "stale-banner")
    assert banner.is_displayed() and "Connection lost" in banner.text
    print(f"server stopped -> stale shown after {took:.2f} s")

    # A new server on the same port (the runtime restarted): the page comes back by itself.
    with HmiServer(host="127.0.0.1", port=port) as again:
        again.publish(state(2))
        took = wait_until(lambda: not is_stale(driver) and page_digit(driver) == 2, 10.0,
                          "the page to reconnect and show digit 2")
        assert not driver.find_element("id", "stale-banner").is_displayed()
        print(f"server restarted -> live again after {took:.2f} s")


def test_dropped_stream_reconnects_without_flashing_stale(driver, server):
    server.publish(state(1))
    open_page(driver, server.url)

    def connections() -> int:  # hello events the page received (one per event stream)
        return int(driver.execute_script("return document.body.dataset.connections || '0'"))

    before = connections()
    server.disconnect_clients()
    stale_seen = []
    took = wait_until(lambda: stale_seen.append(is_stale(driver)) or connections() > before, 5.0,
                      "the page to open a new event stream")
    server.publish(state(-2))
    wait_until(lambda: page_digit(driver) == -2, 5.0, "digit -2 after reconnecting")
    if took < 0.8:  # the watchdog shows stale only after 1 s of silence (a loaded machine may be slower)
        assert not any(stale_seen), f"reconnected in {took:.2f} s but the stale banner flashed"
    print(f"stream dropped -> reconnected after {took:.2f} s")


class FreezingProxy:
    """A TCP relay from a local port to the server that can stop forwarding without closing anything:
    the link the page sees goes silent (Wi-Fi lost, half-open socket), which only the heartbeat
    watchdog can detect."""

    def __init__(self, target_port: int):
        self.target_port = target_port
        self.flowing = threading.Event()
        self.flowing.set()
        self.closed = threading.Event()
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(0.1)
        self.port = self.listener.getsockname()[1]
        self.sockets: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while not self.closed.is_set():
            try:
                client, _ = self.listener.accept()
            except (socket.timeout, OSError):
                continue
            upstream = socket.create_connection(("127.0.0.1", self.target_port))
            self.sockets += [client, upstream]
            threading.Thread(target=self._pump, args=(client, upstream), daemon=True).start()
            threading.Thread(target=self._pump, args=(upstream, client), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket):
        src.settimeout(0.1)
        while not self.closed.is_set():
            if not self.flowing.wait(0.1):
                continue
            try:
                data = src.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                break
            if not data:
                break
            self.flowing.wait()
            try:
                dst.sendall(data)
            except OSError:
                break
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def close(self):
        self.closed.set()
        self.flowing.set()
        self.listener.close()
        for s in self.sockets:
            s.close()


def test_silent_link_shows_stale_within_2_s_and_recovers(driver, server):
    server.publish(state(2))
    proxy = FreezingProxy(server.port)
    try:
        open_page(driver, f"http://127.0.0.1:{proxy.port}/")
        wait_until(lambda: page_digit(driver) == 2, 5.0, "digit 2 through the relay")
        proxy.flowing.clear()
        took = wait_until(lambda: is_stale(driver), 2.0, "the stale display on a silent link")
        print(f"link silent -> stale shown after {took:.2f} s")
        proxy.flowing.set()
        server.publish(state(-1))
        took = wait_until(lambda: not is_stale(driver) and page_digit(driver) == -1, 10.0,
                          "the page to recover on the restored link")
        print(f"link restored -> live again after {took:.2f} s")
    finally:
        proxy.close()
