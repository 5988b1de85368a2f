"""Screenshots of recordings in the real Rerun web viewer, rendered by a headless Chromium.

    python benchmarks/recording_screenshot.py RRD_OR_RUN [RRD_OR_RUN ...] [--out-dir shots]
        [--size 1600x900] [--wait 20] [--timeout 300] [--chromium chromium] [--port 9190] [--grpc-port 9976]

For every target (a ``.rrd`` file, or a run folder: its newest ``.rrd``, as ``hwattack view`` picks
it) this serves the file with the same web viewer that ``hwattack view TARGET --web`` starts
(:func:`hwattack.recording.plan_view`), opens the viewer's URL in a headless Chromium and writes
``<out-dir>/<file stem>.png`` (the viewport of ``--size`` pixels) once the viewer has loaded the
recording: after at least ``--wait`` seconds, when two captures 5 s apart are the same picture
(or at ``--timeout`` seconds, with a warning). The viewer opens on the recording's default blueprint
with the time cursor where it puts it on loading (the end of the recording).

Needs a Chromium (or Google Chrome) executable: ``--chromium`` or the first of ``chromium``,
``chromium-browser``, ``google-chrome`` on PATH. It is driven through the DevTools protocol on a
pipe (``--remote-debugging-pipe``), so no extra Python package is needed. The browser runs with a
fresh temporary profile and ``--headless --no-sandbox --disable-gpu`` (WebGL through its software
renderer), without background networking, component updates or sync. Both the viewer's server and
the browser are ended when the script ends.

Run it with the project's environment (``.venv/bin/python``, which has ``hwattack`` and the
``rerun`` executable). It is not part of the test suite: it reviews what a person sees, e.g.

    hwattack record --defender kalman_gated --attacker switching --out shots/follow.rrd
    hwattack record --scenario platoon --defender kalman_gated --attacker constant:beacon --out shots/platoon.rrd
    python benchmarks/recording_screenshot.py shots/follow.rrd shots/platoon.rrd --out-dir shots
"""

from __future__ import annotations

import argparse
import base64
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from hwattack import recording

BROWSERS = ("chromium", "chromium-browser", "google-chrome")


class DevTools:
    """The DevTools protocol over ``--remote-debugging-pipe``: JSON messages ending in a NUL byte,
    commands written to the browser's fd 3, answers and events read from its fd 4."""

    def __init__(self, exe: str, profile: Path, size: tuple[int, int]):
        # the browser reads commands from its fd 3 and writes to its fd 4; the pipes' ends are moved
        # above 9 first, so that moving them to 3 and 4 in the child never overwrites one another
        to_browser_r, self._to_browser = (_above_9(fd) for fd in os.pipe())
        self._from_browser, from_browser_w = (_above_9(fd) for fd in os.pipe())
        argv = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run", "--enable-unsafe-swiftshader",
                f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}", "--remote-debugging-pipe",
                "about:blank"]

        def pipe_fds():  # in the child, before exec; close_fds=False keeps the two dup2 copies open
            os.dup2(to_browser_r, 3)
            os.dup2(from_browser_w, 4)

        self.proc = subprocess.Popen(argv, preexec_fn=pipe_fds, close_fds=False, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, start_new_session=True)
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buffer = b""
        self._next_id = 0

    def call(self, method: str, session: str | None = None, **params) -> dict:
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params}
        if session:
            message["sessionId"] = session
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        while True:
            reply = self._read()
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def _read(self) -> dict:
        while b"\0" not in self._buffer:
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise RuntimeError("the browser closed its DevTools pipe")
            self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def close(self) -> None:
        end(self.proc)
        os.close(self._to_browser)
        os.close(self._from_browser)


def _above_9(fd: int) -> int:
    moved = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
    os.close(fd)
    return moved


def end(proc: subprocess.Popen) -> None:
    """End ``proc`` and its process group (started with start_new_session)."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def wait_for_http(url: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the web viewer did not answer on {url} within {timeout:.0f} s") from None
            time.sleep(0.5)


def screenshot(target: Path, png: Path, exe: str, size: tuple[int, int], wait: float, timeout: float, port: int,
               grpc_port: int) -> Path:
    plan = recording.plan_view(target, web=True, port=port, grpc_port=grpc_port)
    server = subprocess.Popen(plan.argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for_http(f"http://127.0.0.1:{port}/", timeout=60)
        with tempfile.TemporaryDirectory(prefix="viewer-profile-") as profile:
            browser = DevTools(exe, Path(profile), size)
            try:
                target_id = browser.call("Target.createTarget", url="about:blank")["targetId"]
                session = browser.call("Target.attachToTarget", targetId=target_id, flatten=True)["sessionId"]
                browser.call("Emulation.setDeviceMetricsOverride", session, width=size[0], height=size[1],
                             deviceScaleFactor=1, mobile=False)
                browser.call("Page.navigate", session, url=plan.url)
                started = time.monotonic()
                time.sleep(wait)
                shot, previous = None, None
                while shot is None or shot != previous:
                    if time.monotonic() - started > timeout:
                        print(f"warning: the viewer was still changing after {timeout:.0f} s", file=sys.stderr)
                        break
                    previous = shot
                    time.sleep(0 if previous is None else 5)
                    shot = browser.call("Page.captureScreenshot", session, format="png")["data"]
            finally:
                browser.close()
    finally:
        end(server)
    png.parent.mkdir(parents=True, exist_ok=True)
    png.write_bytes(base64.b64decode(shot))
    return png


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("targets", nargs="+", type=Path, help="a .rrd file or a run folder (its newest .rrd)")
    parser.add_argument("--out-dir", type=Path, default=Path("shots"))
    parser.add_argument("--size", default="1600x900", help="viewport WIDTHxHEIGHT in pixels")
    parser.add_argument("--wait", type=float, default=20.0, help="seconds before the first capture")
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds after which to take the shot anyway")
    parser.add_argument("--chromium", default=None, help="the browser executable")
    parser.add_argument("--port", type=int, default=9190)
    parser.add_argument("--grpc-port", type=int, default=9976)
    args = parser.parse_args(argv)
    exe = args.chromium or next((found for b in BROWSERS if (found := shutil.which(b))), None)
    if exe is None:
        parser.error(f"no browser found (tried {', '.join(BROWSERS)}); give --chromium PATH")
    width, height = (int(v) for v in args.size.lower().split("x"))
    for target in args.targets:
        rrd = recording.newest_rrd(target)
        png = screenshot(rrd, args.out_dir / f"{rrd.stem}.png", exe, (width, height), args.wait, args.timeout,
                         args.port, args.grpc_port)
        print(f"{rrd} -> {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
