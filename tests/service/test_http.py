#!/usr/bin/python3
"""The HTTP side port of hvr-server (--http): /healthz, /readyz (503 while draining), and /metrics in
the Prometheus text format whose counters follow the calls made (one OK render, one NOT_FOUND, the
samples the render reported, the avatars served); the viewer page at / and its endpoints: POST
/v1/render gives the bytes gRPC's Render gives for the same request (a PNG of one layer), its errors
carry the service's code and message with the HTTP status they map to, and its calls are the
service's (counted in /metrics); GET /v1/avatars.

Usage: test_http.py SRC BIN AVATAR"""
import os
import re
import shutil
import signal
import sys
import time
import json
import urllib.error
import urllib.request

from google.protobuf import json_format

src, bin_dir, avatar = sys.argv[1:4]
sys.path.insert(0, os.path.join(src, "tests", "service"))
from common import service_test, start_server, stop, wait_for_log  # noqa: E402

work, avatars, check = service_test("hvr-http-", avatar, src=src)
import grpc  # noqa: E402
from hvr.v1 import hvr_pb2, hvr_pb2_grpc  # noqa: E402


def get(port, path):
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


def post(port, path, body):
    q = urllib.request.Request(f"http://127.0.0.1:{port}{path}", data=body if isinstance(body, bytes) else json.dumps(body).encode(),
                               method="POST", headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(q, timeout=120) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def metric(text, name):
    m = re.search(r"^" + re.escape(name) + r" ([0-9.e+-]+)$", text, re.M)
    return float(m.group(1)) if m else None


p, addr, log = start_server(bin_dir, avatars, ["--http", "127.0.0.1:0", "--drain-delay", "2"])
try:
    m = wait_for_log(p, log, r"http port (\d+)", tries=100)
    check(m is not None, "the server prints its HTTP port")
    port = int(m.group(1))
    check(get(port, "/healthz") == (200, "ok\n"), "/healthz answers 200")
    check(get(port, "/readyz")[0] == 200, "/readyz answers 200 while serving")
    check(get(port, "/nothing")[0] == 404, "other paths are 404")
    stub = hvr_pb2_grpc.HandRendererStub(grpc.insecure_channel(addr))
    q = hvr_pb2.RenderRequest(avatar="synth")
    q.frame.pose.hand_pose.extend([0.05 * (i % 5) for i in range(45)])
    q.frame.size = 16
    q.options.sampling = hvr_pb2.SAMPLING_FAST
    header = next(c for c in stub.Render(q, timeout=120) if c.HasField("header")).header
    bad = hvr_pb2.RenderRequest(avatar="nope")
    bad.frame.size = 16
    try:
        list(stub.Render(bad, timeout=30))
    except grpc.RpcError as e:
        check(e.code() == grpc.StatusCode.NOT_FOUND, "the unknown avatar is NOT_FOUND")
    stub.ListAvatars(hvr_pb2.ListAvatarsRequest(), timeout=30)
    status, text = get(port, "/metrics")
    check(status == 200, "/metrics answers 200")
    check(metric(text, 'hvr_calls_total{rpc="Render",code="OK"}') == 1, "one OK Render counted")
    check(metric(text, 'hvr_calls_total{rpc="Render",code="NOT_FOUND"}') == 1, "one NOT_FOUND Render counted")
    check(metric(text, 'hvr_calls_total{rpc="ListAvatars",code="OK"}') == 1, "unary calls counted too")
    check(metric(text, "hvr_render_seconds_count") == 1, "one frame in the render histogram")
    check(metric(text, 'hvr_render_seconds_bucket{le="+Inf"}') == 1, "the +Inf bucket holds every frame")
    check(0 < metric(text, "hvr_render_seconds_sum") <= header.render_ms / 1000 + 1e-3, "render seconds as the header reports them")
    check(metric(text, "hvr_samples_total") == header.samples, f"samples as the header reports them ({header.samples})")
    check(metric(text, "hvr_avatars") == 1 and metric(text, "hvr_ready") == 1 and metric(text, "hvr_frames_in_flight") == 0, "gauges")
    check("# TYPE hvr_render_seconds histogram" in text, "typed for Prometheus")
    # The viewer and its endpoints.
    status, text = get(port, "/")
    check(status == 200 and "<title>hvr viewer</title>" in text and "v1/render" in text, "/ serves the viewer page")
    status, text = get(port, "/v1/avatars")
    check(status == 200 and [a["name"] for a in json.loads(text)["avatars"]] == ["synth"], f"/v1/avatars lists the served avatar ({text[:80]})")
    q.options.output.encoding = hvr_pb2.ENCODING_PNG
    q.options.output.layers.append("depth")
    want = b"".join(c.data for c in stub.Render(q, timeout=120))
    status, headers, body = post(port, "/v1/render", json_format.MessageToDict(q))
    check(status == 200 and headers.get("Content-Type") == "image/png", f"POST /v1/render answers a PNG ({status} {headers.get('Content-Type')})")
    check(body == want, f"the same bytes as gRPC Render of the same request ({len(body)} vs {len(want)} bytes)")
    check(int(headers.get("x-hvr-samples", -1)) == header.samples and float(headers.get("x-hvr-render-ms", 0)) > 0, "render figures in the headers")
    bad_cases = [
        ({"avatar": "nope", "frame": {"size": 16}}, 404, "NOT_FOUND", "nope"),
        ({"avatar": "synth", "sampeling": 1}, 400, "INVALID_ARGUMENT", "sampeling"),
        (dict(json_format.MessageToDict(q), options={"output": {"encoding": "ENCODING_PNG", "layers": ["occupancy"]}}), 400, "INVALID_ARGUMENT",
         "occupancy"),
        (dict(json_format.MessageToDict(q), options={"output": {"encoding": "ENCODING_PNG", "layers": ["rgba", "depth"]}}), 400,
         "INVALID_ARGUMENT", "one"),
    ]
    for req, code, name, word in bad_cases:
        status, headers, body = post(port, "/v1/render", req)
        e = json.loads(body) if headers.get("Content-Type") == "application/json" else {}
        check(status == code and e.get("code") == name and word in e.get("message", ""), f"{word}: {status} {e}")
    status, _, _ = post(port, "/v1/render", b"{" + b" " * (70 << 10) + b"}")
    check(status == 413, f"a body over 64 KiB is refused ({status})")
    text = get(port, "/metrics")[1]
    check(metric(text, 'hvr_calls_total{rpc="Render",code="OK"}') == 3, "the viewer's render is a Render call of the service (counted)")
    p.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    check(get(port, "/readyz")[0] == 503, "/readyz answers 503 while draining")
    check(metric(get(port, "/metrics")[1], "hvr_ready") == 0, "hvr_ready 0 while draining")
    check(p.wait(timeout=60) == 0, "the server exits 0 after the drain")
finally:
    if p.poll() is None:
        stop(p)
shutil.rmtree(work, ignore_errors=True)
check.exit()
