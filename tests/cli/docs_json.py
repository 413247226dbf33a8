#!/usr/bin/python3
"""Every ```json block in README.md and docs/*.md parses as JSON (one document, or JSON lines where the
block is marked ```jsonl), so the examples users copy are valid. Usage: docs_json.py SOURCE_DIR"""
import glob
import json
import os
import re
import sys

src = sys.argv[1]
files = [os.path.join(src, "README.md")] + sorted(glob.glob(os.path.join(src, "docs", "*.md")))
bad, n = [], 0
for f in files:
    text = open(f, encoding="utf-8").read()
    for m in re.finditer(r"^```(json|jsonl)\n(.*?)^```", text, re.S | re.M):
        kind, body = m.group(1), m.group(2)
        line = text[: m.start()].count("\n") + 2
        docs = [body] if kind == "json" else [l for l in body.splitlines() if l.strip()]
        for d in docs:
            n += 1
            try:
                json.loads(d)
            except json.JSONDecodeError as e:
                bad.append(f"{os.path.relpath(f, src)}:{line}: {e}")
for b in bad:
    print("FAIL", b)
print(f"{n} JSON example(s) in {len(files)} file(s), {len(bad)} invalid")
sys.exit(1 if bad or n == 0 else 0)
