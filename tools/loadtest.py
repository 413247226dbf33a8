#!/usr/bin/python3
"""Load and fault test of hvr-server, loopback only, every loop bounded in count and time.

Starts its own hvr-server on 127.0.0.1 (a free port) with the given avatar and runs:
  load      N closed-loop clients (each its own connection) for --seconds at --size px: OK /
            RESOURCE_EXHAUSTED / other codes, p50 / p99 latency and queue time, successes per client and
            Jain's fairness index, server RSS and threads over time
  idle      --idle silent RenderLive streams opened beside the load (they must not block it)
  slow      a slow reader: a RenderSequence whose client reads one chunk per second
  sighup    a SIGHUP every 0.2 s during the load (reload storms)
  sigterm   SIGTERM with renders in flight: they finish, the server exits 0

Usage: tools/loadtest.py --bin-dir build --avatar AVATAR [--clients 8,32,64] [--seconds 60] [--size 32]
Needs Debian's python3-grpcio and protoc / grpc_python_plugin (stubs generated in a temporary folder).
Prints one JSON line per scenario (for docs/reliability.md) and a readable summary."""
import argparse
import json
import os
import shutil
import signal
import sys
import tempfile
import threading
import time

ap = argparse.ArgumentParser()
ap.add_argument("--bin-dir", required=True)
ap.add_argument("--avatar", required=True)
ap.add_argument("--clients", default="8,32,64")
ap.add_argument("--seconds", type=float, default=60)
ap.add_argument("--size", type=int, default=32)
ap.add_argument("--idle", type=int, default=8)
ap.add_argument("--sampling", default="fast", choices=["fast", "reference"])
ap.add_argument("--server-args", default="", help="extra hvr-server flags")
a = ap.parse_args()
if a.seconds > 3600 or max(int(c) for c in a.clients.split(",")) > 256:
    sys.exit("loadtest: at most 3600 s and 256 clients")

src = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
work = tempfile.mkdtemp(prefix="hvr-load-")
sys.path.insert(0, os.path.join(src, "tests", "service"))
from common import avatar_folder, generate_stubs, proc_status, start_server  # noqa: E402

generate_stubs(src, work)
import grpc  # noqa: E402
from hvr.v1 import hvr_pb2, hvr_pb2_grpc  # noqa: E402

avatars = avatar_folder(work, a.avatar, "load")


def request(size, i=0):
    q = hvr_pb2.RenderRequest(avatar="load")
    q.frame.pose.hand_pose.extend([0.05 * ((i + k) % 7) for k in range(45)])
    q.frame.pose.global_orient.extend([0.1, 1.5, 0.1])
    q.frame.size = size
    q.options.sampling = hvr_pb2.SAMPLING_FAST if a.sampling == "fast" else hvr_pb2.SAMPLING_REFERENCE
    return q


def render(stub, q, timeout=300):
    t = time.time()
    queue_ms = 0.0
    try:
        for c in stub.Render(q, timeout=timeout):
            if c.HasField("header"):
                queue_ms = c.header.queue_ms
        return "OK", time.time() - t, queue_ms
    except grpc.RpcError as e:
        return e.code().name, time.time() - t, queue_ms


def pct(v, p):
    if not v:
        return 0.0
    v = sorted(v)
    return v[min(len(v) - 1, int(p / 100 * len(v)))]


def jain(x):
    return (sum(x) ** 2) / (len(x) * sum(v * v for v in x)) if any(x) else 0.0


def load(addr, pid, n, seconds, sighup=False):
    stop = time.time() + seconds
    per = [dict(ok=0, codes={}) for _ in range(n)]
    lat, queue = [], []
    mu = threading.Lock()

    def client(i):
        ch = grpc.insecure_channel(addr)
        stub = hvr_pb2_grpc.HandRendererStub(ch)
        k = 0
        while time.time() < stop and k < 100000:
            code, dt, qms = render(stub, request(a.size, i + k))
            k += 1
            with mu:
                per[i]["codes"][code] = per[i]["codes"].get(code, 0) + 1
                if code == "OK":
                    per[i]["ok"] += 1
                    lat.append(dt)
                    queue.append(qms / 1000)
            if code not in ("OK", "RESOURCE_EXHAUSTED"):
                time.sleep(0.1)
        ch.close()

    ts = [threading.Thread(target=client, args=(i,)) for i in range(n)]
    for t in ts:
        t.start()
    rss, thr, hups = [], [], 0
    while any(t.is_alive() for t in ts):
        rss.append(proc_status(pid, "VmRSS") // 1024)
        thr.append(proc_status(pid, "Threads"))
        if sighup and time.time() < stop:
            os.kill(pid, signal.SIGHUP)
            hups += 1
        time.sleep(0.2)
    for t in ts:
        t.join()
    codes = {}
    for p in per:
        for c, k in p["codes"].items():
            codes[c] = codes.get(c, 0) + k
    oks = [p["ok"] for p in per]
    return dict(clients=n, seconds=seconds, size=a.size, codes=codes, p50_s=round(pct(lat, 50), 3), p99_s=round(pct(lat, 99), 3),
                queue_p50_s=round(pct(queue, 50), 3), queue_p99_s=round(pct(queue, 99), 3), min_ok=min(oks), max_ok=max(oks),
                jain=round(jain(oks), 3), rss_mb_max=max(rss or [0]), threads_max=max(thr or [0]), sighups=hups)


results = []
try:
    p, addr, _log = start_server(a.bin_dir, avatars, ["--quiet", *a.server_args.split()])
    hold = threading.Event()

    def silent():
        hold.wait(a.seconds * 4 + 60)
        return
        yield  # noqa

    idle_chans = [grpc.insecure_channel(addr) for _ in range(a.idle)]
    idle_calls = [hvr_pb2_grpc.HandRendererStub(c).RenderLive(silent()) for c in idle_chans]
    for n in [int(c) for c in a.clients.split(",")]:
        r = load(addr, p.pid, n, a.seconds)
        r["scenario"] = f"load beside {a.idle} idle streams"
        results.append(r)
        print(json.dumps(r), flush=True)
    hold.set()
    for c in idle_chans:
        c.close()
    # Slow reader: one chunk per second of a sequence; others keep rendering meanwhile.
    ch = grpc.insecure_channel(addr)
    stub = hvr_pb2_grpc.HandRendererStub(ch)
    sq = hvr_pb2.RenderSequenceRequest(avatar="load")
    for i in range(4):
        sq.frames.add().CopyFrom(request(a.size, i).frame)
    sq.options.output.chunk_bytes = 4096
    it = stub.RenderSequence(sq, timeout=120)
    slow_got = 0
    side = []
    t_end = time.time() + min(10, a.seconds)
    try:
        for _ in it:
            slow_got += 1
            side.append(render(stub, request(a.size))[0])
            time.sleep(1.0)
            if time.time() > t_end:
                it.cancel()
                break
    except grpc.RpcError:
        pass
    r = dict(scenario="slow reader (1 chunk/s)", chunks_read=slow_got, renders_beside=len(side), renders_ok=side.count("OK"))
    results.append(r)
    print(json.dumps(r), flush=True)
    # SIGHUP storm during load.
    r = load(addr, p.pid, 8, min(20, a.seconds), sighup=True)
    r["scenario"] = "SIGHUP every 0.2 s"
    results.append(r)
    print(json.dumps(r), flush=True)
    # SIGTERM with renders in flight.
    done = []
    ts = [threading.Thread(target=lambda i=i: done.append(render(stub, request(max(64, a.size), i))[0])) for i in range(4)]
    for t in ts:
        t.start()
    time.sleep(0.3)
    p.send_signal(signal.SIGTERM)
    for t in ts:
        t.join()
    rc = p.wait(timeout=120)
    r = dict(scenario="SIGTERM with 4 renders in flight", codes={c: done.count(c) for c in set(done)}, exit_code=rc)
    results.append(r)
    print(json.dumps(r), flush=True)
finally:
    if p.poll() is None:
        p.kill()
    shutil.rmtree(work, ignore_errors=True)

print("\nscenario                               clients  OK      RE     other  p50 s  p99 s  queue p99  min/max OK  Jain  RSS MB  threads")
for r in results:
    if "clients" in r:
        other = sum(v for k, v in r["codes"].items() if k not in ("OK", "RESOURCE_EXHAUSTED"))
        print(f"{r['scenario'][:38]:38} {r['clients']:7d}  {r['codes'].get('OK', 0):6d}  {r['codes'].get('RESOURCE_EXHAUSTED', 0):5d}  {other:5d}"
              f"  {r['p50_s']:5.2f}  {r['p99_s']:5.2f}  {r['queue_p99_s']:9.2f}  {r['min_ok']:4d}/{r['max_ok']:<5d}  {r['jain']:.3f}"
              f"  {r['rss_mb_max']:6d}  {r['threads_max']:7d}")
    else:
        print(r)
