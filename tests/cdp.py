"""Headless Chromium driven over the DevTools protocol, for the browser tests of the live view.

Debian's ``chromium`` (``.ci/run`` installs it when missing) is started with a
fresh profile and ``--remote-debugging-port=0``; the port it picked is read
from the ``DevToolsActivePort`` file it writes, and one page target is
driven with ``websocket-client``. Only 127.0.0.1 is ever used.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
import urllib.request

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-extensions", "--mute-audio", "--hide-scrollbars", "--remote-debugging-address=127.0.0.1",
         "--remote-debugging-port=0"]


def chromium_path() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


class BrowserSession:
    """What both test browsers share: polling a page, saving a screenshot, ending the process.

    Subclasses set ``proc`` (the browser, in a process group of its own), ``ws``
    (its control socket) and give ``eval(expression)``.
    """

    def wait_for(self, expression: str, timeout_s: float = 30.0, every_s: float = 0.1):
        """Evaluate ``expression`` until it is truthy; its value, or None at the timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            v = self.eval(expression)
            if v:
                return v
            time.sleep(every_s)
        return None

    @staticmethod
    def _save(data: bytes, path) -> bytes:
        if path is not None:
            with open(path, "wb") as f:
                f.write(data)
        return data

    def kill(self) -> None:
        """End the browser at once (as closing its window would end its connections)."""
        ws = getattr(self, "ws", None)
        if ws is not None:
            try:
                ws.close()
            except Exception:
                pass
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait(timeout=10)


class Chromium(BrowserSession):
    """One headless browser with one page; every call has a timeout."""

    def __init__(self, profile_dir, width: int = 1280, height: int = 900, timeout_s: float = 60.0):
        import websocket

        self.profile = str(profile_dir)
        os.makedirs(self.profile, exist_ok=True)
        log = open(os.path.join(self.profile, "chromium.log"), "wb")
        self.proc = subprocess.Popen([chromium_path(), *FLAGS, f"--user-data-dir={self.profile}",
                                      f"--window-size={width},{height}", "about:blank"],
                                     stdout=log, stderr=log, stdin=subprocess.DEVNULL, start_new_session=True)
        log.close()
        port_file = os.path.join(self.profile, "DevToolsActivePort")
        deadline = time.monotonic() + timeout_s
        port = None
        while port is None:
            if self.proc.poll() is not None:
                raise RuntimeError(f"chromium exited with {self.proc.returncode}")
            if time.monotonic() > deadline:
                self.kill()
                raise RuntimeError("chromium did not open its DevTools port")
            try:
                with open(port_file) as f:
                    port = int(f.readline())
            except (OSError, ValueError):
                time.sleep(0.1)
        target = None
        while target is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                    target = next((t for t in json.load(r) if t.get("type") == "page"), None)
            except OSError:
                pass
            if target is None:
                if time.monotonic() > deadline:
                    self.kill()
                    raise RuntimeError("chromium has no page target")
                time.sleep(0.1)
        self.ws = websocket.create_connection(target["webSocketDebuggerUrl"], timeout=timeout_s,
                                              suppress_origin=True)
        self._id = 0

    def call(self, method: str, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:  # events arrive in between; only the answer to this call matters here
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def navigate(self, url: str) -> None:
        self.call("Page.enable")
        self.call("Page.navigate", url=url)

    def eval(self, expression: str):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            return None
        return r["result"].get("value")

    def screenshot(self, path=None, clip: dict | None = None) -> bytes:
        import base64

        params = {"format": "png"}
        if clip:
            params["clip"] = {**clip, "scale": 1}
        return self._save(base64.b64decode(self.call("Page.captureScreenshot", **params)["data"]), path)
