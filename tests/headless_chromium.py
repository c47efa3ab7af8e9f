"""Headless Chromium on pages served from 127.0.0.1 only: for the three.js client's tests and screenshot.

``serve(routes)`` runs an HTTP server thread on 127.0.0.1 mapping URL prefixes to directories or to bytes;
a page reports back by POSTing JSON to /result. ``run_page`` starts Debian's ``chromium`` (software GL
through SwiftShader, no network services, a fresh profile), waits for that POST and stops the browser.
"""

import http.server
import json
import os
import queue
import shutil
import signal
import subprocess
import tempfile
import threading
import time
import urllib.parse
from contextlib import contextmanager

CLIENT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "clients", "three")
FLAGS = ("--headless=new", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
         "--disable-default-apps", "--mute-audio")
TYPES = {".html": "text/html", ".js": "text/javascript", ".json": "application/json",
         ".bin": "application/octet-stream", ".glb": "model/gltf-binary", ".png": "image/png"}


def chromium():
    """Path of the chromium binary ($CHROMIUM, else chromium or chromium-browser on PATH), or None."""
    return os.environ.get("CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")


def three_installed():
    return os.path.isfile(os.path.join(CLIENT, "node_modules", "three", "build", "three.module.js"))


class _Handler(http.server.BaseHTTPRequestHandler):
    routes = {}
    results = None

    def log_message(self, *args):  # keep test output quiet
        pass

    def do_GET(self):
        path = urllib.parse.urlparse(self.path).path
        body = self._lookup(path)
        if body is None:
            self.send_error(404)
            return
        self.send_response(200)
        self.send_header("Content-Type", TYPES.get(os.path.splitext(path)[1], "application/octet-stream"))
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def do_POST(self):
        length = int(self.headers.get("Content-Length", 0))
        self.results.put(json.loads(self.rfile.read(length)))
        self.send_response(204)
        self.end_headers()

    def _lookup(self, path):
        for prefix, target in self.routes.items():
            if isinstance(target, bytes):
                if path == prefix:
                    return target
            elif path.startswith(prefix):
                relative = os.path.normpath(path[len(prefix):].lstrip("/"))
                if relative.startswith(".."):
                    return None
                file = os.path.join(target, relative)
                if os.path.isfile(file):
                    with open(file, "rb") as stream:
                        return stream.read()
        return None


@contextmanager
def serve(routes):
    """Serve ``routes`` ({url prefix: directory or bytes}) on 127.0.0.1; yields (base URL, result queue)."""
    results = queue.Queue()
    handler = type("Handler", (_Handler,), {"routes": dict(routes), "results": results})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", results
    finally:
        server.shutdown()
        server.server_close()


@contextmanager
def browser(url, *extra):
    """chromium (FLAGS, a fresh profile) on ``url``, stopped on exit; yields the Popen, whose ``log`` is
    the path of its stderr."""
    with tempfile.TemporaryDirectory(prefix="sh-probes-chromium-") as scratch:
        log = os.path.join(scratch, "stderr.txt")
        with open(log, "wb") as stderr:
            process = subprocess.Popen(
                [chromium(), *FLAGS, f"--user-data-dir={os.path.join(scratch, 'profile')}", *extra, url],
                stdin=subprocess.DEVNULL, stdout=stderr, stderr=stderr, start_new_session=True)
        process.log = log
        try:
            yield process
        finally:
            _stop(process)


def _stop(process):
    """End the browser and the helpers it spawned: its own process group (start_new_session above)."""
    if process.poll() is None:
        try:
            os.killpg(process.pid, signal.SIGTERM)
            process.wait(timeout=10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(process.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            process.wait()


def run_page(base, results, path, timeout=180.0, window=(64, 64), flags=()):
    """Open ``base + path`` in a ``window`` (width, height), with extra chromium ``flags``, and return the
    JSON the page POSTs to /result (RuntimeError after ``timeout`` seconds)."""
    with browser(base + path, f"--window-size={window[0]},{window[1]}", *flags) as process:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                return results.get(timeout=1.0)
            except queue.Empty:
                if process.poll() is not None:
                    with open(process.log, "rb") as log:
                        raise RuntimeError(f"chromium exited with {process.returncode}: "
                                           f"{log.read().decode(errors='replace')[-2000:]}") from None
        raise RuntimeError(f"{path} did not report within {timeout:.0f} s")
