"""Headless Firefox driven over WebDriver BiDi: the live view's page checked in a second engine.

Used only when Debian's ``firefox-esr`` (or ``firefox``) is installed; the
same few calls as :class:`tests.cdp.Chromium`. Only 127.0.0.1 is ever used.
"""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
import threading

from .cdp import BrowserSession


def firefox_path() -> str | None:
    return shutil.which("firefox-esr") or shutil.which("firefox")


class Firefox(BrowserSession):
    """One headless Firefox with one browsing context; every call has a timeout."""

    def __init__(self, profile_dir, width: int = 1280, height: int = 900, timeout_s: float = 60.0):
        import websocket

        self.profile = str(profile_dir)
        os.makedirs(self.profile, exist_ok=True)
        env = {**os.environ, "MOZ_HEADLESS": "1"}
        self.proc = subprocess.Popen([firefox_path(), "--headless", "--no-remote", "--profile", self.profile,
                                      "--remote-debugging-port=0", f"--width={width}", f"--height={height}",
                                      "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     stdin=subprocess.DEVNULL, env=env, start_new_session=True, text=True)
        found: list[str] = []
        ready = threading.Event()

        def read_stderr():  # keeps draining after the address is found, so Firefox never blocks on it
            for line in self.proc.stderr:
                m = re.search(r"WebDriver BiDi listening on (ws://\S+)", line)
                if m and not found:
                    found.append(m.group(1))
                    ready.set()

        threading.Thread(target=read_stderr, daemon=True).start()
        if not ready.wait(timeout_s):
            self.kill()
            raise RuntimeError("firefox did not open its WebDriver BiDi port")
        self.ws = websocket.create_connection(found[0].rstrip("/") + "/session", timeout=timeout_s,
                                              suppress_origin=True)
        self._id = 0
        self.call("session.new", capabilities={})
        self.context = self.call("browsingContext.getTree")["contexts"][0]["context"]
        self.call("browsingContext.setViewport", context=self.context, viewport={"width": width, "height": height})

    def call(self, method: str, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self._id:
                if msg.get("type") == "error":
                    raise RuntimeError(f"{method}: {msg.get('error')}: {msg.get('message')}")
                return msg.get("result", {})

    def navigate(self, url: str) -> None:
        self.call("browsingContext.navigate", context=self.context, url=url, wait="none")

    def eval(self, expression: str):
        r = self.call("script.evaluate", expression=f"JSON.stringify({expression})", awaitPromise=True,
                      target={"context": self.context}, resultOwnership="none")
        if r.get("type") != "success" or r["result"].get("type") != "string":
            return None
        return json.loads(r["result"]["value"])

    def screenshot(self, path=None, clip: dict | None = None) -> bytes:
        params = {"context": self.context}
        if clip:
            params["clip"] = {"type": "box", **clip}
        return self._save(base64.b64decode(self.call("browsingContext.captureScreenshot", **params)["data"]), path)
