"""Open an HTML report in headless Chromium and check it as a reader would see it.

    python -m diffscale.report_check runs/demo/report.html [--screenshot shot.png]

Loads the page, waits until every image is decoded, and reports images that did not load (missing file,
broken data URI, zero size), images without alt text, console errors, uncaught exceptions and failed
resource loads; optionally saves a full-page PNG screenshot. Exit status 0 when the page is clean, 1 when
not, 2 when no Chromium is found.

Talks the Chrome DevTools Protocol over ``--remote-debugging-pipe`` (file descriptors 3 and 4): standard
library only, no network port, no driver. The browser is ``$DIFFSCALE_CHROMIUM`` or the first of
``chromium``, ``chromium-browser``, ``google-chrome``, ``google-chrome-stable`` on ``PATH``
(Debian: ``apt-get install chromium``).
"""
from __future__ import annotations

import argparse
import base64
import fcntl
import json
import os
import queue
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

# every <img>: decoded, with a size and alt text (resolved after decode() settles for each)
_IMAGES_JS = """
(async () => {
  const imgs = Array.from(document.images);
  const res = await Promise.all(imgs.map(async (im) => {
    let ok = true;
    try { await im.decode(); } catch (e) { ok = false; }
    return {src: (im.getAttribute('src') || '').slice(0, 80), ok: ok && im.complete && im.naturalWidth > 0,
            width: im.naturalWidth, height: im.naturalHeight, alt: im.getAttribute('alt') || ''};
  }));
  return JSON.stringify({images: res, height: document.documentElement.scrollHeight,
                         title: document.title});
})()
"""


def find_chromium() -> str | None:
    """The Chromium executable to use, or None."""
    env = os.environ.get("DIFFSCALE_CHROMIUM")
    if env:
        return env if (Path(env).exists() or shutil.which(env)) else None
    for b in BROWSERS:
        p = shutil.which(b)
        if p:
            return p
    return None


class _Pipe:
    """CDP over a pipe: NUL-terminated JSON messages; a reader thread queues everything Chromium sends."""

    def __init__(self, exe: str, profile: str):
        cmd_r, cmd_w = os.pipe()
        res_r, res_w = os.pipe()

        args = [exe, "--headless", "--remote-debugging-pipe", "--no-sandbox", "--disable-gpu",
                "--disable-dev-shm-usage", "--no-first-run", "--no-default-browser-check", "--hide-scrollbars",
                "--allow-file-access-from-files", f"--user-data-dir={profile}", "about:blank"]
        # Chromium reads commands on fd 3 and writes replies on fd 4: a shell moves the pipe ends there (no
        # preexec_fn: forking a multithreaded process such as a JAX test run with Python code in the child is unsafe)
        hi_r, hi_w = (fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10) for fd in (cmd_r, res_w))   # away from 3 and 4
        os.close(cmd_r)
        os.close(res_w)
        sh = f'exec "$@" 3<&{hi_r} 4>&{hi_w} {hi_r}<&- {hi_w}>&-'
        shell = shutil.which("bash") or "/bin/sh"              # dash's redirections take one-digit fds only
        self.proc = subprocess.Popen([shell, "-c", sh, "sh", *args], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, pass_fds=(hi_r, hi_w))
        os.close(hi_r)
        os.close(hi_w)
        self.w = os.fdopen(cmd_w, "wb", buffering=0)
        self.r = os.fdopen(res_r, "rb", buffering=0)
        self.q: queue.Queue = queue.Queue()
        self.events: list[dict] = []
        self._id = 0
        threading.Thread(target=self._read, daemon=True).start()
        self._stderr: list[bytes] = []
        threading.Thread(target=lambda: self._stderr.extend(self.proc.stderr), daemon=True).start()

    def _read(self):
        buf = b""
        while True:
            chunk = self.r.read(65536)
            if not chunk:
                self.q.put(None)
                return
            buf += chunk
            while b"\0" in buf:
                msg, buf = buf.split(b"\0", 1)
                self.q.put(json.loads(msg))

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout_s: float = 30.0) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        self.w.write(json.dumps(msg).encode() + b"\0")
        end = time.monotonic() + timeout_s
        while True:
            m = self._next(end, method)
            if m.get("id") == self._id:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m.get("result", {})
            self.events.append(m)

    def wait_event(self, name: str, timeout_s: float) -> dict:
        for i, e in enumerate(self.events):
            if e.get("method") == name:
                return e
        end = time.monotonic() + timeout_s
        while True:
            m = self._next(end, name)
            self.events.append(m)
            if m.get("method") == name:
                return m

    def _next(self, end: float, what: str) -> dict:
        try:
            m = self.q.get(timeout=max(0.01, end - time.monotonic()))
        except queue.Empty:
            raise TimeoutError(f"Chromium did not answer {what} in time") from None
        if m is None:
            err = b"".join(self._stderr).decode(errors="replace")[-2000:]
            raise RuntimeError(f"Chromium exited during {what}: {err}")
        return m

    def close(self):
        try:
            self.send("Browser.close", timeout_s=5)
        except Exception:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for f in (self.w, self.r):
            try:
                f.close()
            except OSError:
                pass


def check_report(path: str | Path, *, screenshot: str | Path | None = None, width_px: int = 1100,
                 timeout_s: float = 60.0, chromium: str | None = None) -> dict:
    """Open ``path`` in headless Chromium; returns ``{images, broken_images, missing_alt, console_errors,
    title, ok}`` (``ok``: every image loaded and has alt text, no console error); saves a full-page PNG to
    ``screenshot``. Raises ``FileNotFoundError`` when no Chromium is found."""
    exe = chromium or find_chromium()
    if exe is None:
        raise FileNotFoundError("no Chromium found: apt-get install chromium, or set DIFFSCALE_CHROMIUM")
    url = Path(path).resolve().as_uri()
    with tempfile.TemporaryDirectory(prefix="diffscale-chromium-") as profile:
        b = _Pipe(exe, profile)
        try:
            tid = b.send("Target.createTarget", {"url": "about:blank"})["targetId"]
            sid = b.send("Target.attachToTarget", {"targetId": tid, "flatten": True})["sessionId"]
            for dom in ("Page", "Runtime", "Log", "Network"):
                b.send(f"{dom}.enable", session=sid)
            b.send("Emulation.setDeviceMetricsOverride", {"width": width_px, "height": 900, "deviceScaleFactor": 1,
                                                          "mobile": False}, session=sid)
            b.events.clear()
            nav = b.send("Page.navigate", {"url": url}, session=sid)
            if nav.get("errorText"):
                raise RuntimeError(f"{url}: {nav['errorText']}")
            b.wait_event("Page.loadEventFired", timeout_s)
            r = b.send("Runtime.evaluate", {"expression": _IMAGES_JS, "awaitPromise": True, "returnByValue": True},
                       session=sid, timeout_s=timeout_s)
            if "exceptionDetails" in r:
                raise RuntimeError(f"image check failed: {r['exceptionDetails']}")
            page = json.loads(r["result"]["value"])
            if screenshot is not None:
                h = int(min(max(page["height"], 300), 30000))
                b.send("Emulation.setDeviceMetricsOverride", {"width": width_px, "height": h, "deviceScaleFactor": 1,
                                                              "mobile": False}, session=sid)
                shot = b.send("Page.captureScreenshot", {"format": "png"}, session=sid, timeout_s=timeout_s)
                Path(screenshot).parent.mkdir(parents=True, exist_ok=True)
                Path(screenshot).write_bytes(base64.b64decode(shot["data"]))
            time.sleep(0.2)                              # late console/log events
            while not b.q.empty():
                m = b.q.get_nowait()
                if m is not None:
                    b.events.append(m)
        finally:
            b.close()
    errors = []
    for e in b.events:
        m, p = e.get("method"), e.get("params", {})
        if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            errors.append("console." + p["type"] + ": " + " ".join(str(a.get("value", a.get("description", "")))
                                                                   for a in p.get("args", [])))
        elif m == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            errors.append("exception: " + str(d.get("exception", {}).get("description", d.get("text"))))
        elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
            ent = p["entry"]
            errors.append(f"log: {ent.get('text')} ({ent.get('url', '')[:120]})")
        elif m == "Network.loadingFailed" and not p.get("canceled"):
            errors.append(f"load failed: {p.get('errorText')} ({p.get('type')})")
    imgs = page["images"]
    broken = [i for i in imgs if not i["ok"]]
    no_alt = [i for i in imgs if not i["alt"].strip()]
    return {"title": page["title"], "images": imgs, "broken_images": broken, "missing_alt": no_alt,
            "console_errors": errors, "ok": not broken and not no_alt and not errors}


def main(argv=None) -> int:
    from diffscale.cli import HelpFormatter
    ap = argparse.ArgumentParser(prog="python -m diffscale.report_check", description=__doc__.split("\n\n")[0],
                                 formatter_class=HelpFormatter)
    ap.add_argument("report", nargs="+", help="HTML report(s) to open")
    ap.add_argument("--screenshot", default=None,
                    help="PNG path of the full-page screenshot (several reports: a folder)")
    ap.add_argument("--width-px", type=int, default=1100, help="viewport width, CSS px")
    ap.add_argument("--timeout-s", type=float, default=60.0, help="page-load timeout, s")
    a = ap.parse_args(argv)
    bad = 0
    for i, rep in enumerate(a.report):
        shot = a.screenshot
        if shot and len(a.report) > 1:
            shot = str(Path(shot) / f"{i:02d}_{Path(rep).resolve().parent.name}_{Path(rep).stem}.png")
        try:
            r = check_report(rep, screenshot=shot, width_px=a.width_px, timeout_s=a.timeout_s)
        except FileNotFoundError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        state = "ok" if r["ok"] else "PROBLEMS"
        print(f"{rep}: {state}: {len(r['images'])} images, {len(r['broken_images'])} not loaded, "
              f"{len(r['missing_alt'])} without alt text, {len(r['console_errors'])} console errors")
        for im in r["broken_images"]:
            print(f"  image not loaded: {im['src']}")
        for e in r["console_errors"]:
            print(f"  {e}")
        bad += not r["ok"]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
