#!/usr/bin/env python3
"""Opens koma's previs page in headless Chromium through chromedriver (W3C WebDriver, plain
HTTP and JSON, standard library only) and reports what the page shows.

    previs-check.py URL [--stream NAME] [--min-drawn N] [--seconds S] [--screenshot OUT.png]
                        [--timeout S] [--size 1280x800]

Waits until #koma-status names the stream and says at least N frames drawn (or --seconds
have passed, when given: then it also reads the page's frame rate over that time), saves a
screenshot, and prints one JSON object: status, drawn, fps, frames (requestAnimationFrame
frames counted by the page), streams (the selector's entries), scrub (the offline slider's
frame, null live), elapsed_s. Exit status 1 when the page never showed the
stream, 2 when chromedriver or chromium cannot be started. Used by tests/it/web.rs and to
take the README's screenshot.
"""
import argparse
import base64
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request


def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def call(base, method, path, body=None, timeout=30):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return json.loads(r.read().decode() or "{}")
    except urllib.error.HTTPError as e:
        raise RuntimeError(f"{method} {path}: HTTP {e.code}: {e.read().decode()[:500]}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("--stream", default="")
    ap.add_argument("--min-drawn", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--screenshot", default=None)
    ap.add_argument("--timeout", type=float, default=20.0)
    ap.add_argument("--size", default="1280x800")
    a = ap.parse_args()
    # The browser at the lowest priority: a test suite runs timing tests beside it.
    try:
        os.nice(19)
    except OSError:
        pass

    driver = shutil.which("chromedriver")
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if not driver or not browser:
        print("previs-check: chromedriver and chromium are needed (Debian: chromium chromium-driver)",
              file=sys.stderr)
        return 2
    port = free_port()
    proc = subprocess.Popen([driver, f"--port={port}"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    session = None
    profile = tempfile.mkdtemp(prefix="koma-previs-")
    try:
        deadline = time.monotonic() + 10
        while True:
            try:
                if call(base, "GET", "/status", timeout=2).get("value", {}).get("ready"):
                    break
            except (OSError, RuntimeError):
                pass
            if time.monotonic() > deadline or proc.poll() is not None:
                print("previs-check: chromedriver did not start", file=sys.stderr)
                return 2
            time.sleep(0.05)
        w, h = a.size.split("x")
        caps = {"capabilities": {"alwaysMatch": {"goog:chromeOptions": {
            "binary": browser,
            "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                     "--hide-scrollbars", f"--window-size={w},{h}",
                     f"--user-data-dir={profile}"],
        }}}}
        r = call(base, "POST", "/session", caps, timeout=60)
        session = r["value"]["sessionId"]
        s = f"/session/{session}"
        t0 = time.monotonic()
        call(base, "POST", s + "/url", {"url": a.url})

        def read():
            return call(base, "POST", s + "/execute/sync", {"script": """
                const st = document.getElementById('koma-status');
                const fe = document.getElementById('koma-fps');
                const tm = document.getElementById('koma-time');
                return {status: st ? st.textContent : '', drawn: st ? Number(st.dataset.drawn || 0) : 0,
                        frames: fe ? Number(fe.dataset.frames || 0) : 0,
                        streams: Array.from(document.querySelectorAll('#koma-stream option')).map((o) => o.textContent),
                        scrub: tm && !document.getElementById('koma-scrub').hidden ? Number(tm.value) : null};
            """, "args": []})["value"]

        shown = None
        deadline = t0 + a.timeout
        while time.monotonic() < deadline:
            v = read()
            if a.stream in v["status"] and v["drawn"] >= a.min_drawn:
                shown = v
                break
            time.sleep(0.1)
        fps = None
        if shown is not None and a.seconds:
            # The page's own count of requestAnimationFrame frames over a measured span.
            t1, f1 = time.monotonic(), shown["frames"]
            time.sleep(a.seconds)
            shown = read()
            fps = (shown["frames"] - f1) / (time.monotonic() - t1)
        if a.screenshot:
            png = call(base, "GET", s + "/screenshot")["value"]
            with open(a.screenshot, "wb") as f:
                f.write(base64.b64decode(png))
        last = shown or read()
        print(json.dumps({"status": last["status"], "drawn": last["drawn"], "frames": last["frames"],
                          "streams": last["streams"], "scrub": last["scrub"],
                          "fps": fps, "shown": shown is not None,
                          "elapsed_s": round(time.monotonic() - t0, 3)}))
        return 0 if shown is not None else 1
    except (RuntimeError, OSError, KeyError) as e:
        print(f"previs-check: {e}", file=sys.stderr)
        return 2
    finally:
        if session:
            try:
                call(base, "DELETE", f"/session/{session}", timeout=10)
            except (RuntimeError, OSError):
                pass
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
        shutil.rmtree(profile, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
