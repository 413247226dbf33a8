#!/usr/bin/python3
"""Short load and fault check of hvr-server on loopback (the long version: tools/loadtest.py).

- 8 closed-loop clients beside 40 silent RenderLive streams: every client gets every frame (the streams
  hold no render slot; the queue serves clients in turn), server threads and RSS stay bounded, and the
  idle timeout closes the silent streams.
- Drain order on SIGTERM: health answers NOT_SERVING (the listener is still open), the render in flight
  finishes OK, a new render is UNAVAILABLE, the server exits 0.

Usage: test_reliability.py SRC BIN AVATAR"""
import os
import shutil
import signal
import sys
import threading
import time

src, bin_dir, avatar = sys.argv[1:4]
sys.path.insert(0, os.path.join(src, "tests", "service"))
from common import proc_status, service_test, start_server, stop, wait_for_log  # noqa: E402

work, avatars, check = service_test("hvr-rel-", avatar, src=src)
import grpc  # noqa: E402
import health_pb2  # noqa: E402
import health_pb2_grpc  # noqa: E402
from hvr.v1 import hvr_pb2, hvr_pb2_grpc  # noqa: E402


def request(size=16, sampling=hvr_pb2.SAMPLING_FAST):
    q = hvr_pb2.RenderRequest(avatar="synth")
    q.frame.pose.hand_pose.extend([0.05 * (i % 5) for i in range(45)])
    q.frame.pose.global_orient.extend([0.1, 1.5, 0.1])
    q.frame.size = size
    q.options.sampling = sampling
    return q


def render(stub, q, timeout=120):
    """(status code, bytes) of one Render."""
    try:
        data = b"".join(c.data for c in stub.Render(q, timeout=timeout))
        return grpc.StatusCode.OK, data
    except grpc.RpcError as e:
        return e.code(), b""


def health(addr):
    ch = grpc.insecure_channel(addr)
    try:
        return health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""), timeout=5).status
    except grpc.RpcError as e:
        return e.code()
    finally:
        ch.close()


# --- load beside silent streams ---------------------------------------------------------------
proc, addr, log = start_server(bin_dir, avatars, ["--max-concurrent", "1", "--max-streams", "16", "--max-threads", "48",
                                                  "--stream-idle-timeout", "3", "--queue-timeout", "60", "--quiet"])
try:
    base_threads = proc_status(proc.pid, "Threads")
    hold = threading.Event()

    def silent():
        hold.wait()
        return
        yield  # noqa: unreachable (a generator that never yields a pose)

    chans = [grpc.insecure_channel(addr) for _ in range(40)]
    silents = [hvr_pb2_grpc.HandRendererStub(c).RenderLive(silent()) for c in chans]
    time.sleep(1.0)
    peak_threads = proc_status(proc.pid, "Threads")
    clients, frames = 8, 4
    results = [[] for _ in range(clients)]
    lat = []

    def client(i):
        ch = grpc.insecure_channel(addr)
        stub = hvr_pb2_grpc.HandRendererStub(ch)
        for _ in range(frames):
            t = time.time()
            code, data = render(stub, request(16))
            lat.append(time.time() - t)
            results[i].append(code)
        ch.close()

    ts = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in ts:
        t.start()
    while any(t.is_alive() for t in ts):
        peak_threads = max(peak_threads, proc_status(proc.pid, "Threads"))
        time.sleep(0.1)
    for t in ts:
        t.join()
    ok = [sum(c == grpc.StatusCode.OK for c in r) for r in results]
    check(all(n == frames for n in ok), f"{clients} clients beside 40 silent streams: successes per client {ok} (all {frames})")
    lat.sort()
    print(f"     latency p50 {lat[len(lat) // 2]:.2f} s, max {lat[-1]:.2f} s; threads {base_threads} at start, peak {peak_threads}")
    check(peak_threads <= 48 + 16, f"server threads stay bounded by --max-threads (+ fixed pools): peak {peak_threads}")
    rss = proc_status(proc.pid, "VmRSS") // 1024
    check(rss < 1500, f"server RSS {rss} MB < 1500 MB")
    # The silent streams beyond --max-streams were refused; the others end at the idle timeout.
    time.sleep(4.0)
    codes = []
    for s in silents:
        try:
            next(s)
            codes.append("frame")
        except StopIteration:
            codes.append("OK")
        except grpc.RpcError as e:
            codes.append(e.code().name)
    n_exh = codes.count("RESOURCE_EXHAUSTED")
    check(n_exh == 40 - 16, f"silent streams beyond --max-streams 16 refused: {n_exh} of 40 RESOURCE_EXHAUSTED")
    check(all(c in ("RESOURCE_EXHAUSTED", "CANCELLED", "DEADLINE_EXCEEDED") for c in codes), f"every silent stream ended: {sorted(set(codes))}")
    hold.set()
    for c in chans:
        c.close()
    # SIGHUP storm while rendering: a SIGHUP during a reload used to kill the server (the signal reached
    # a thread that had not blocked it).
    storm_stub = hvr_pb2_grpc.HandRendererStub(grpc.insecure_channel(addr))
    storm_codes = []
    for i in range(20):
        os.kill(proc.pid, signal.SIGHUP)
        time.sleep(0.05)
        if i % 5 == 0:
            storm_codes.append(render(storm_stub, request(16))[0])
    time.sleep(0.5)
    check(proc.poll() is None and all(c == grpc.StatusCode.OK for c in storm_codes),
          f"20 SIGHUPs in 1 s while rendering: server alive ({proc.poll()}), renders {[c.name for c in storm_codes]}")
    time.sleep(0.5)
    after = proc_status(proc.pid, "Threads")
    check(after <= base_threads + 8, f"threads back near the start after the streams closed: {after} (start {base_threads})")
finally:
    stop(proc)

# --- drain order ---------------------------------------------------------------------------------
proc, addr, log = start_server(bin_dir, avatars, ["--drain-delay", "2", "--grace", "30", "--quiet", "--health-listen", "127.0.0.1:0"])
try:
    m = wait_for_log(proc, log, r"health port (\d+)", tries=100)
    health_addr = f"127.0.0.1:{m.group(1)}"
    check(health(health_addr) == health_pb2.HealthCheckResponse.SERVING, "plaintext health-only port SERVING")
    ch = grpc.insecure_channel(addr)
    stub = hvr_pb2_grpc.HandRendererStub(ch)
    check(health(addr) == health_pb2.HealthCheckResponse.SERVING, "health SERVING before the signal")
    inflight = {}

    def slow():
        inflight["r"] = render(stub, request(72, hvr_pb2.SAMPLING_REFERENCE))

    t = threading.Thread(target=slow)
    t.start()
    time.sleep(0.4)
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.3)
    h = health(addr)
    check(h == health_pb2.HealthCheckResponse.NOT_SERVING, f"health during the drain: {h} (NOT_SERVING, not connection refused)")
    h2 = health(health_addr)
    check(h2 == health_pb2.HealthCheckResponse.NOT_SERVING, f"health-only port during the drain: {h2}")
    code, _ = render(stub, request(16))
    check(code == grpc.StatusCode.UNAVAILABLE, f"a new render during the drain: {code}")
    t.join()
    code, data = inflight["r"]
    check(code == grpc.StatusCode.OK and len(data) > 0, f"the render in flight at SIGTERM finished: {code}, {len(data)} bytes")
    rc = proc.wait(timeout=40)
    check(rc == 0, f"server exit code after the drain: {rc}")
    log.seek(0)
    text = log.read()
    check("draining (health NOT_SERVING" in text and "stopped" in text, "drain logged")
finally:
    if proc.poll() is None:
        stop(proc)
shutil.rmtree(work, ignore_errors=True)
check.exit()
