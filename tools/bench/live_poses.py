#!/usr/bin/env python3
"""Write N pose JSON lines (hvr live's stdin format) that open and close the demo hand smoothly:
the demo pose's finger flexion scaled by 0.3..1.3 over one cycle, the wrist turning by +-0.3 rad.
Usage: tools/bench/live_poses.py [N=100] > poses.jsonl"""
import json
import math
import os
import sys

n = int(sys.argv[1]) if len(sys.argv) > 1 else 100
here = os.path.dirname(os.path.abspath(__file__))
with open(os.path.join(here, "..", "..", "assets", "poses", "demo.pose.json")) as f:
    demo = json.load(f)
for i in range(n):
    ph = 2 * math.pi * i / n
    s = 0.8 + 0.5 * math.sin(ph)
    p = dict(demo)
    p.pop("comment", None)
    p["hand_pose"] = [v * s for v in demo["hand_pose"]]
    g = list(demo["global_orient"])
    g[1] += 0.3 * math.sin(2 * ph)
    p["global_orient"] = g
    print(json.dumps(p, separators=(",", ":")))
