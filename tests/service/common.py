"""Helpers for the service tests: start hvr-server processes on free loopback ports."""
import os
import re
import subprocess
import time


def start_server(bin_dir, avatars, extra=()):
    log = open(os.path.join(avatars, f"server-{time.time_ns()}.log"), "w+")
    p = subprocess.Popen([os.path.join(bin_dir, "server", "hvr-server"), "--listen", "127.0.0.1:0", "--avatars", avatars, *extra],
                         stderr=log, stdout=log)
    for _ in range(300):
        log.seek(0)
        m = re.search(r"\(port (\d+)", log.read())
        if m:
            return p, f"127.0.0.1:{m.group(1)}", log
        if p.poll() is not None:
            log.seek(0)
            raise RuntimeError("hvr-server exited: " + log.read())
        time.sleep(0.05)
    raise RuntimeError("hvr-server did not start")


def stop(p):
    p.terminate()
    try:
        p.wait(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()


class Checks:
    """ok/FAIL lines and a failure count for the script-style tests."""

    def __init__(self):
        self.failures = []

    def __call__(self, cond, msg):
        print(("ok   " if cond else "FAIL ") + msg)
        if not cond:
            self.failures.append(msg)

    def exit(self):
        print(f"{len(self.failures)} failure(s)")
        raise SystemExit(1 if self.failures else 0)
