#!/usr/bin/python3
"""Cross-language test: a Python gRPC client (Debian python3-grpcio; stubs generated here with protoc
and grpc_python_plugin) checks health, lists avatars, renders a frame over loopback TCP and finds the
EXR equal (idiff) to the same render done in-process by `hvr render`. Usage: test_python_client.py SRC BIN AVATAR"""
import json
import os
import shutil
import subprocess
import sys

src, bin_dir, avatar = sys.argv[1:4]
sys.path.insert(0, os.path.join(src, "tests", "service"))
from common import service_test, start_server, stop  # noqa: E402

work, avatars, check = service_test("hvr-py-", avatar, src=src)
import grpc  # noqa: E402
import health_pb2  # noqa: E402
import health_pb2_grpc  # noqa: E402
from hvr.v1 import hvr_pb2, hvr_pb2_grpc  # noqa: E402

proc, addr, log = start_server(bin_dir, avatars)


try:
    ch = grpc.insecure_channel(addr)
    h = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
    check(h.status == health_pb2.HealthCheckResponse.SERVING, f"health: {h.status}")
    stub = hvr_pb2_grpc.HandRendererStub(ch)
    names = [a.name for a in stub.ListAvatars(hvr_pb2.ListAvatarsRequest(), timeout=30).avatars]
    check(names == ["synth"], f"ListAvatars: {names}")
    ls = subprocess.run([os.path.join(bin_dir, "client", "hvr"), "avatars", "--server", addr], capture_output=True, text=True)
    check(ls.returncode == 0 and "1 avatar(s) served" in ls.stdout and "\n  synth " in ls.stdout, f"hvr avatars --server: {ls.stdout.strip()!r}")
    log.seek(0)
    check("from " + avatars + ": synth" in log.read(), "the server logs the names it serves at start-up")
    pose = [0.05 * (i % 5) for i in range(45)]
    req = hvr_pb2.RenderRequest(avatar="synth", frame=hvr_pb2.Frame(pose=hvr_pb2.Pose(hand_pose=pose, global_orient=[0.1, 1.5, 0.1]), size=24),
                                options=hvr_pb2.RenderOptions(seed=3))
    data, header = b"", None
    for c in stub.Render(req, timeout=120):
        if c.HasField("header"):
            header = c.header
        assert c.offset == len(data)
        data += c.data
    check(header is not None and len(data) == header.encoded_bytes, f"Render: {len(data)} bytes, header {header.width}x{header.height}")
    remote = os.path.join(work, "remote.exr")
    open(remote, "wb").write(data)
    try:
        stub.Render(hvr_pb2.RenderRequest(avatar="nobody", frame=req.frame), timeout=10).next()
        check(False, "unknown avatar must fail")
    except grpc.RpcError as e:
        check(e.code() == grpc.StatusCode.NOT_FOUND and "nobody" in e.details(), f"NOT_FOUND: {e.details()}")
    pose_file = os.path.join(work, "pose.json")
    json.dump({"hand_pose": pose, "global_orient": [0.1, 1.5, 0.1]}, open(pose_file, "w"))
    local = os.path.join(work, "local.exr")
    subprocess.run([os.path.join(bin_dir, "client", "hvr"), "render", "--avatar", os.path.join(avatars, "synth.avatar.safetensors"),
                    "--pose", pose_file, "--size", "24", "--seed", "3", "--sampling", "reference", "--out", local], check=True, capture_output=True)
    d = subprocess.run(["idiff", "-fail", "0", "-warn", "0", remote, local], capture_output=True, text=True)
    check(d.returncode == 0, "remote EXR equals the in-process render: " + d.stdout.strip().splitlines()[-1])
    # hvr sequence / live take the render's look and output flags: an inline edit, layers, PNG previews.
    hvr = os.path.join(bin_dir, "client", "hvr")
    poses2 = os.path.join(work, "poses.jsonl")
    with open(poses2, "w") as f:
        f.write(json.dumps({"hand_pose": pose, "global_orient": [0.1, 1.5, 0.1]}) + "\n" + json.dumps({"hand_pose": pose}) + "\n")
    seqdir = os.path.join(work, "seq")
    r = subprocess.run([hvr, "sequence", "--server", addr, "--avatar", "synth", "--poses", poses2, "--size", "16", "--sampling", "reference",
                        "--light-scale", "2", "--layers", "rgba", "illum", "--png-previews", "--out-dir", seqdir], capture_output=True, text=True)
    files = sorted(os.listdir(seqdir)) if os.path.isdir(seqdir) else []
    chans = subprocess.run(["oiiotool", "--info", "-v", os.path.join(seqdir, "frame_000000.exr")], capture_output=True, text=True).stdout
    check(r.returncode == 0 and files == ["frame_000000.exr", "frame_000000.png", "frame_000001.exr", "frame_000001.png"]
          and "channel list: R, G, B, A, illum.Y" in chans.replace(" (float)", "").replace(" (half)", "") and '"light_scale":2' in chans.replace(" ", ""),
          f"hvr sequence --light-scale 2 --layers rgba illum --png-previews: {files}, {r.stderr.strip()[-200:]}")
    livedir = os.path.join(work, "live")
    r = subprocess.run([hvr, "live", "--server", addr, "--avatar", "synth", "--size", "16", "--preview", "0", "--encoding", "png", "--out-dir", livedir],
                       input=open(poses2).read(), capture_output=True, text=True)
    files = sorted(os.listdir(livedir)) if os.path.isdir(livedir) else []
    check(r.returncode == 0 and files and all(f.endswith(".png") for f in files) and open(os.path.join(livedir, files[0]), "rb").read(4) == b"\x89PNG",
          f"hvr live --encoding png writes .png files: {files}")
    r = subprocess.run([hvr, "live", "--server", addr, "--avatar", "synth", "--appearance", "x", "--shadow-bones", "13"], input="", capture_output=True, text=True)
    check(r.returncode != 0 and "--shadow-bones conflicts with --appearance" in r.stderr, "hvr live: an inline edit with --appearance is refused")
    # SIGTERM: in-flight renders finish within the grace period, then the server exits 0.
    import signal
    import threading
    import time
    big = hvr_pb2.RenderRequest(avatar="synth", frame=hvr_pb2.Frame(pose=hvr_pb2.Pose(hand_pose=pose), size=64), options=hvr_pb2.RenderOptions(seed=1))
    result = {}

    def run():
        try:
            result["bytes"] = sum(len(c.data) for c in stub.Render(big, timeout=120))
        except grpc.RpcError as e:
            result["error"] = e.code()

    t = threading.Thread(target=run)
    t.start()
    for _ in range(200):
        log.seek(0)
        time.sleep(0.05)
        if "rpc=Render" in log.read() or result:
            pass
        if t.is_alive() and _ > 10:
            break
    proc.send_signal(signal.SIGTERM)
    t.join(timeout=120)
    code = proc.wait(timeout=120)
    check(result.get("bytes", 0) > 0, f"the in-flight render finished after SIGTERM ({result})")
    check(code == 0, f"hvr-server exited with {code} after draining")
finally:
    stop(proc)
    shutil.rmtree(work, ignore_errors=True)
check.exit()
