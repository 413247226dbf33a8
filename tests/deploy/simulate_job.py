#!/usr/bin/python3
"""Local simulation of the Kubernetes batch Job: the rendered Indexed Job (small overlay) gives the pod
command and JOB_COMPLETION_COUNT; N processes, each with its JOB_COMPLETION_INDEX like the pods, run it
against two hvr-server processes on loopback. The union of their outputs must equal a single-process
run (same files, same bytes), with no frame rendered twice. Usage: simulate_job.py REPO BIN AVATAR"""
import glob
import json
import os
import shutil
import subprocess
import sys

import yaml

repo, bin_dir, avatar = sys.argv[1:4]
sys.path.insert(0, os.path.join(repo, "tests", "service"))
from common import service_test, start_server, stop  # noqa: E402

docs = [d for d in yaml.safe_load_all(subprocess.run(["kubectl", "kustomize", os.path.join(repo, "deploy/k8s/overlays/small")],
                                                     check=True, capture_output=True, text=True).stdout) if d]
job = next(d for d in docs if d["kind"] == "Job")
n = job["spec"]["completions"]
c = job["spec"]["template"]["spec"]["containers"][0]
env = {e["name"]: e["value"] for e in c.get("env", []) if "value" in e}
cmd = [os.path.join(bin_dir, "client", "hvr") if a == "/usr/local/bin/hvr" else a for a in c["command"]]
work, avatars, check = service_test("hvr-k8s-", avatar, name="default")
servers = [start_server(bin_dir, avatars, ["--quiet"]) for _ in range(2)]


try:
    spec = json.load(open(os.path.join(repo, "deploy/k8s/base/batch/job.json")))
    spec["servers"] = [s[1] for s in servers]
    spec["poses_file"] = os.path.join(repo, "deploy/k8s/base/batch/poses.jsonl")
    spec["size"] = 24
    for name in ("sharded", "single"):
        spec["output_dir"] = os.path.join(work, name)
        json.dump(spec, open(os.path.join(work, name + ".json"), "w"))
    jobfile = os.path.join(work, "sharded.json")
    pod_cmd = [jobfile if a == "/job/job.json" else a for a in cmd]
    procs = [subprocess.Popen(pod_cmd, env=dict(os.environ, JOB_COMPLETION_INDEX=str(i), **env)) for i in range(n)]
    codes = [p.wait() for p in procs]
    check(codes == [0] * n, f"{n} pods (JOB_COMPLETION_INDEX 0..{n - 1}, JOB_COMPLETION_COUNT={env['JOB_COMPLETION_COUNT']}) exit 0")
    subprocess.run([os.path.join(bin_dir, "client", "hvr"), "batch", os.path.join(work, "single.json"), "--quiet"], check=True)
    a = {os.path.basename(f): open(f, "rb").read() for f in glob.glob(os.path.join(work, "sharded", "frame_*.exr"))}
    b = {os.path.basename(f): open(f, "rb").read() for f in glob.glob(os.path.join(work, "single", "frame_*.exr"))}
    check(sorted(a) == sorted(b) and len(a) == 4, f"the shards' union has the single run's {len(b)} frames")
    check(all(a[k] == b[k] for k in b if k in a), "and the same bytes")
    frames = []
    for m in glob.glob(os.path.join(work, "sharded", "manifest-*.jsonl")):
        frames += [json.loads(l)["frame"] for l in open(m)]
    check(sorted(frames) == sorted(set(frames)) and len(frames) == len(b), f"no frame rendered twice ({sorted(frames)})")
    check(len(glob.glob(os.path.join(work, "sharded", "manifest-*-of-2.jsonl"))) == n, "one manifest per shard")
finally:
    for p, _, _ in servers:
        stop(p)
    shutil.rmtree(work, ignore_errors=True)
check.exit()
