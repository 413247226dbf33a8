#!/usr/bin/python3
"""Batch jobs against two hvr-server processes on loopback: a job split across them and across 3
shards is complete with no duplicates; a job killed half-way resumes without re-rendering finished
frames; JOB_COMPLETION_INDEX/COUNT select shards for local rendering. Usage: test_batch.py BIN_DIR FIXTURE_AVATAR"""
import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
from common import service_test, start_server, stop  # noqa: E402

bin_dir, avatar = sys.argv[1], sys.argv[2]
hvr = os.path.join(bin_dir, "client", "hvr")
work, avatars, check = service_test("hvr-batch-", avatar)
servers = [start_server(bin_dir, avatars, ["--quiet"]) for _ in range(2)]


def manifest_lines(out):
    lines = []
    for f in glob.glob(os.path.join(out, "manifest-*.jsonl")):
        for line in open(f):
            try:
                lines.append(json.loads(line))
            except json.JSONDecodeError:
                pass
    return lines


try:
    poses = [{"hand_pose": [0.1 * ((i + k) % 4) for k in range(45)], "global_orient": [0.1, 1.5, 0.1]} for i in range(4)]
    job = {"avatar": "synth", "servers": [s[1] for s in servers], "poses": poses,
           "appearances": [{}, {"light_scale": 1.5}], "size": 20, "sampling": "fast", "output_dir": "out1"}
    jpath = os.path.join(work, "job.json")
    json.dump(job, open(jpath, "w"))
    procs = [subprocess.Popen([hvr, "batch", jpath, "--shard", f"{i}/3", "--quiet"]) for i in range(3)]
    codes = [p.wait() for p in procs]
    check(codes == [0, 0, 0], f"3 shards exit 0 ({codes})")
    out1 = os.path.join(work, "out1")
    files = sorted(os.path.basename(f) for f in glob.glob(os.path.join(out1, "frame_*.exr")))
    check(files == [f"frame_{i:06d}.exr" for i in range(8)], f"all 8 frames present ({len(files)})")
    lines = manifest_lines(out1)
    frames = [l["frame"] for l in lines]
    check(sorted(frames) == list(range(8)), f"each frame rendered exactly once across shards ({sorted(frames)})")
    check({l["shard"] for l in lines} == {0, 1, 2}, "every shard contributed")
    # Kill half-way, then resume.
    job["output_dir"] = "out2"
    json.dump(job, open(jpath, "w"))
    out2 = os.path.join(work, "out2")
    p = subprocess.Popen([hvr, "batch", jpath, "--quiet"])
    while len(manifest_lines(out2)) < 3 and p.poll() is None:
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    before = {os.path.basename(f): os.stat(f).st_mtime_ns for f in glob.glob(os.path.join(out2, "frame_*.exr"))}
    done_before = len(manifest_lines(out2))
    check(0 < done_before < 8, f"the killed run completed {done_before} of 8 frames")
    r = subprocess.run([hvr, "batch", jpath], capture_output=True, text=True)
    check(r.returncode == 0, "the rerun exits 0")
    check(f"{done_before} already complete" in r.stderr or f"{len(before)} already complete" in r.stderr, "the rerun reports the finished frames: " + r.stderr.splitlines()[0])
    after = {os.path.basename(f): os.stat(f).st_mtime_ns for f in glob.glob(os.path.join(out2, "frame_*.exr"))}
    check(len(after) == 8, "the resumed job is complete")
    lines = manifest_lines(out2)
    check(sorted(l["frame"] for l in lines) == list(range(8)), "no frame rendered twice (manifest)")
    completed = {l["file"] for l in lines[:done_before]}
    check(all(after[f] == before[f] for f in completed if f in before), "finished frames were not re-rendered")
    # Local rendering, shards from the Kubernetes Indexed Job variables.
    local = {"avatar": os.path.join(avatars, "synth.avatar.safetensors"), "poses": poses[:3], "size": 16, "sampling": "fast", "output_dir": "out3"}
    lpath = os.path.join(work, "local.json")
    json.dump(local, open(lpath, "w"))
    for i in range(2):
        env = dict(os.environ, JOB_COMPLETION_INDEX=str(i), JOB_COMPLETION_COUNT="2")
        subprocess.run([hvr, "batch", lpath, "--quiet"], env=env, check=True)
    bad = dict(local, appearances=[{"shadow_bones": [40]}], output_dir="out_bad")
    json.dump(bad, open(os.path.join(work, "bad.json"), "w"))
    r = subprocess.run([hvr, "batch", os.path.join(work, "bad.json"), "--quiet"], capture_output=True, text=True)
    check(r.returncode != 0 and "shadow_bones has 40, allowed 0 .. 15" in r.stderr, "a local job validates edits like the server: " + r.stderr.strip()[-120:])
    lines = manifest_lines(os.path.join(work, "out3"))
    check(sorted(l["frame"] for l in lines) == [0, 1, 2], "JOB_COMPLETION_INDEX/COUNT shards cover the job once")
    # The same job rendered locally and on the servers decodes to the same pixels, frame by frame: one
    # automatic framing for the whole job (the union of its poses, whatever the shard), so every frame
    # has the same camera.
    def camera_of(path):
        r = subprocess.run([hvr, "info", path], capture_output=True, text=True)
        cams = [l for l in r.stdout.splitlines() if l.strip().startswith("hvr/camera")]
        return cams[0] if cams else r.stdout
    job2 = dict(local, poses=poses, appearances=job["appearances"], size=20, output_dir="out4")
    json.dump(job2, open(lpath, "w"))
    subprocess.run([hvr, "batch", lpath, "--quiet"], check=True)
    same = []
    for i in range(8):
        d = subprocess.run(["idiff", "-fail", "0", "-warn", "0", os.path.join(out1, f"frame_{i:06d}.exr"), os.path.join(work, "out4", f"frame_{i:06d}.exr")],
                           capture_output=True, text=True)
        same.append(d.returncode == 0)
    check(all(same), f"remote (3 shards on 2 servers) and local renders of the job are identical frame by frame (idiff): {same}")
    cams = {camera_of(os.path.join(out1, f"frame_{i:06d}.exr")) for i in range(8)}
    check(len(cams) == 1 and "fx" in next(iter(cams)), f"the job's frames share one camera (union framing across shards): {cams}")
    # "framing": "each" frames every pose anew: frame 2 (pose 1) as a job of pose 1 alone.
    job3 = dict(job, framing="each", output_dir="out7")
    json.dump(job3, open(jpath, "w"))
    subprocess.run([hvr, "batch", jpath, "--quiet"], check=True)
    job4 = dict(local, poses=[poses[1]], size=20, output_dir="out8")
    json.dump(job4, open(lpath, "w"))
    subprocess.run([hvr, "batch", lpath, "--quiet"], check=True)
    d = subprocess.run(["idiff", "-fail", "0", "-warn", "0", os.path.join(work, "out7", "frame_000002.exr"), os.path.join(work, "out8", "frame_000000.exr")],
                       capture_output=True, text=True)
    check(d.returncode == 0, "framing each: frame 2 is pose 1's own framing (idiff): " + d.stdout.strip().splitlines()[-1])
    check(camera_of(os.path.join(work, "out7", "frame_000000.exr")) != camera_of(os.path.join(work, "out7", "frame_000002.exr")),
          "framing each: poses get their own cameras")
    # InterHand2.6M input (synthetic JSON in that schema, the synthetic MANO-shaped pickle imported).
    mano_pkl = sys.argv[3] if len(sys.argv) > 3 else ""
    if mano_pkl:
        mano = os.path.join(work, "mano_right.hand.safetensors")
        subprocess.run([hvr, "import", "mano", mano_pkl, "-o", mano], check=True, capture_output=True)
        ann = os.path.join(work, "annotations")
        os.makedirs(ann)
        images, annots, j3d, mp = [], [], {"0": {}}, {"0": {}}
        for i in range(3):
            images.append({"id": i, "file_name": f"Capture0/ROM03_RT_No_Occlusion/cam400262/image{1000 + i}.jpg", "width": 334, "height": 512,
                           "capture": 0, "camera": "400262", "frame_idx": 1000 + i})
            annots.append({"image_id": i, "bbox": [120, 180, 100, 110], "hand_type": "right", "joint_valid": [1] * 42})
            wc = [[0, 0, 0]] * 42
            wc[20] = [5.0 * i, 0.0, 0.0]
            j3d["0"][str(1000 + i)] = {"world_coord": wc}
            mp["0"][str(1000 + i)] = {"right": {"pose": [0.05 * ((k + i) % 7) for k in range(48)], "shape": [0.0] * 10, "trans": [0, 0, 0]}, "left": None}
        # A left hand: image 0's world mirrored (x -> -x: the same camera, bbox and principal point mirrored).
        images.append(dict(images[0], id=3, file_name="Capture0/ROM03_RT_No_Occlusion/cam400262/image1003.jpg", frame_idx=1003))
        annots.append({"image_id": 3, "bbox": [334 - 120 - 100, 180, 100, 110], "hand_type": "left", "joint_valid": [1] * 42})
        j3d["0"]["1003"] = {"world_coord": [[0, 0, 0]] * 42}
        right0 = mp["0"]["1000"]["right"]["pose"]
        mp["0"]["1003"] = {"right": None, "left": {"pose": [v if k % 3 == 0 else -v for k, v in enumerate(right0)], "shape": [0.0] * 10, "trans": [0, 0, 0]}}
        cams = {"0": {"campos": {"400262": [0, 0, -600]}, "camrot": {"400262": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]},
                      "focal": {"400262": [1000, 1000]}, "princpt": {"400262": [167, 256]}}}
        for name, obj in (("data", {"images": images, "annotations": annots}), ("camera", cams), ("joint_3d", j3d), ("MANO_NeuralAnnot", mp)):
            json.dump(obj, open(os.path.join(ann, f"InterHand2.6M_test_{name}.json"), "w"))
        ihjob = {"avatar": "synth", "servers": [servers[0][1]], "interhand": {"annotations": "annotations", "mano": mano, "subject": "Capture0/ROM03"},
                 "size": 24, "output_dir": "out5"}
        json.dump(ihjob, open(lpath, "w"))
        r = subprocess.run([hvr, "batch", lpath, "--quiet"], capture_output=True, text=True)
        check(r.returncode == 0, "InterHand batch job exits 0 " + r.stderr[-300:])
        lines = manifest_lines(os.path.join(work, "out5"))
        check(sorted(l.get("source", "") for l in lines) == [im["file_name"] for im in images], "one frame per InterHand annotation, named in the manifest")
        sides = {l["source"]: l.get("side") for l in lines}
        check(sides[images[3]["file_name"]] == "left" and sides[images[0]["file_name"]] == "right", "the left annotation renders a left hand: " + str(sides))
        # Rendered from the right avatar in the mirrored world and flipped back: the left frame is image 0's
        # frame mirrored, shifted by the reference crop's half-pixel asymmetry (K(0,2) -> size - K(0,2), one
        # pixel from a mirror): with reference sampling (per-ray, no image-space decisions) left column
        # 23 - x holds the rays of right column x + 1.
        import numpy as np
        ihjob = dict(ihjob, sampling="reference", output_dir="out6")
        json.dump(ihjob, open(lpath, "w"))
        r = subprocess.run([hvr, "batch", lpath, "--quiet"], capture_output=True, text=True)
        check(r.returncode == 0, "InterHand batch job (reference sampling) exits 0 " + r.stderr[-300:])
        lines = manifest_lines(os.path.join(work, "out6"))
        byfile = {l["source"]: l["file"] for l in lines}
        def rgb(name):  # R, G, B (the first three channels) of oiiotool's pixel dump
            r = subprocess.run(["oiiotool", "--dumpdata", os.path.join(work, "out6", name)], capture_output=True, text=True)
            a = np.zeros((24, 24, 3), dtype=np.float64)
            for line in r.stdout.splitlines():
                if line.strip().startswith("Pixel ("):
                    xy, vals = line.split(":", 1)
                    x, y = (int(v) for v in xy.strip()[len("Pixel ("):-1].split(","))
                    a[y, x] = [float(v) for v in vals.split()[:3]]
            return a
        a0, a3 = rgb(byfile[images[0]["file_name"]]), rgb(byfile[images[3]["file_name"]])
        # (The random test avatar's field amplifies the last bits of the mirrored root's axis-angle round
        # trip, so pixels agree to ~1e-4, not bit for bit; the renderer's own mirroring is bit-exact, test
        # FastSampling.LeftHandIsTheMirrorImageOfTheRightHand.) Compared with the frame not flipped back:
        mirrored = np.abs(a3[:, ::-1][:, :23] - a0[:, 1:]).mean()
        unflipped = np.abs(a3[:, :23] - a0[:, 1:]).mean()
        check(a0.max() > 0.05 and mirrored < 3e-4 and unflipped > 10 * mirrored,
              f"the left frame is image 0's mirrored (rgb up to {a0.max():.3f}; mean difference {mirrored:.1e}, not flipped back {unflipped:.1e})")
finally:
    for p, _, _ in servers:
        stop(p)
    shutil.rmtree(work, ignore_errors=True)
check.exit()
