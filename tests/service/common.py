"""Helpers for the script tests (service, training) and tools/loadtest.py: ok/FAIL checks, commands that must succeed, Python gRPC stubs, an avatar folder, hvr-server
processes on free loopback ports, /proc readings."""
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time


def generate_stubs(src, work):
    """Generates the hvr and health stubs into WORK/gen (protoc + grpc_python_plugin) and puts them on sys.path."""
    gen = os.path.join(work, "gen")
    os.makedirs(gen, exist_ok=True)
    for inc, proto in ((os.path.join(src, "proto"), "hvr/v1/hvr.proto"), (os.path.join(src, "tests", "service"), "health.proto")):
        subprocess.run(["protoc", "-I", inc, f"--python_out={gen}", f"--grpc_python_out={gen}",
                        "--plugin=protoc-gen-grpc_python=/usr/bin/grpc_python_plugin", proto], check=True)
    sys.path.insert(0, gen)


def avatar_folder(work, avatar, name):
    """WORK/avatars holding AVATAR as NAME.avatar.safetensors (what hvr-server serves as NAME)."""
    avatars = os.path.join(work, "avatars")
    os.makedirs(avatars, exist_ok=True)
    shutil.copy(avatar, os.path.join(avatars, name + ".avatar.safetensors"))
    return avatars


def service_test(prefix, avatar=None, name="synth", src=None):
    """The start every service script shares: a temporary work folder (PREFIX...), with SRC the gRPC
    stubs generated into it (importable after this call), with AVATAR WORK/avatars serving it as NAME, and
    the script's Checks. Returns (work, avatars or None, check)."""
    work = tempfile.mkdtemp(prefix=prefix)
    if src is not None:
        generate_stubs(src, work)
    return work, (avatar_folder(work, avatar, name) if avatar else None), Checks()


def proc_status(pid, key):
    """A /proc/PID/status field as an integer (VmRSS in kB, Threads), 0 when the process is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except FileNotFoundError:
        pass
    return 0


def wait_for_log(p, log, pattern, tries=300):
    """The first match of PATTERN in process P's LOG, waiting up to TRIES x 50 ms for the line; None
    when it does not come; an error when P exits first."""
    for _ in range(tries):
        log.seek(0)
        m = re.search(pattern, log.read())
        if m:
            return m
        if p.poll() is not None:
            log.seek(0)
            raise RuntimeError("hvr-server exited: " + log.read())
        time.sleep(0.05)
    return None


def start_server(bin_dir, avatars, extra=()):
    log = open(os.path.join(avatars, f"server-{time.time_ns()}.log"), "w+")
    p = subprocess.Popen([os.path.join(bin_dir, "server", "hvr-server"), "--listen", "127.0.0.1:0", "--avatars", avatars, *extra],
                         stderr=log, stdout=log)
    m = wait_for_log(p, log, r"\(port (\d+)")
    if m is None:
        raise RuntimeError("hvr-server did not start")
    return p, f"127.0.0.1:{m.group(1)}", log


def stop(p):
    p.terminate()
    try:
        p.wait(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()


def must(*cmd):
    """Runs a command that has to succeed and returns its stdout; on failure prints its output and stops the test."""
    r = subprocess.run(list(cmd), capture_output=True, text=True)
    if r.returncode != 0:
        print(r.stdout, r.stderr)
        raise SystemExit(f"FAIL {' '.join(cmd)} -> rc {r.returncode}")
    return r.stdout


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
