#!/usr/bin/python3
"""The layering the CMake targets declare, checked on every #include (header-only includes too, which a
linker never sees):

- a file in core/<part>/ includes only core/<dep>/ headers of the parts its library links (the
  transitive closure of target_link_libraries in core/<part>/CMakeLists.txt) and kernels/;
- kernels/ includes nothing of core/, proto/, server/ or client/; core/ nothing of proto/, server/,
  client/; proto/ nothing of server/ or client/; server/ and client/ nothing of each other.

  layering.py SOURCE_DIR      (exit 1 with one line per violation)
"""
import os
import re
import sys

root = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "..")
include = re.compile(r'^\s*#\s*include\s+"([a-z_]+)/([^"]+)"', re.M)
link = re.compile(r"target_link_libraries\(hvr_(\w+)([^)]*)\)", re.S)

# core parts and their direct dependencies from the CMake files.
deps = {}
for part in sorted(os.listdir(os.path.join(root, "core"))):
    cm = os.path.join(root, "core", part, "CMakeLists.txt")
    if not os.path.isfile(cm):
        continue
    text = open(cm).read()
    deps[part] = set()
    for name, args in link.findall(text):
        if name == part:
            deps[part] |= {d for d in re.findall(r"\bhvr_(\w+)", args) if d != "kernels"}
if not deps:
    sys.exit(f"layering.py: no core/<part>/CMakeLists.txt under {root}")


def closure(p, seen=None):
    seen = set() if seen is None else seen
    for d in deps.get(p, ()):
        if d not in seen:
            seen.add(d)
            closure(d, seen)
    return seen


above = {"kernels": {"core", "proto", "server", "client"}, "core": {"proto", "server", "client"}, "proto": {"server", "client"},
         "server": {"client"}, "client": {"server"}}
bad = []
for top in ("kernels", "core", "proto", "server", "client"):
    for dirpath, _, files in os.walk(os.path.join(root, top)):
        for fn in files:
            if not fn.endswith((".h", ".cpp")):
                continue
            path = os.path.join(dirpath, fn)
            rel = os.path.relpath(path, root)
            text = open(path, encoding="utf-8", errors="replace").read()
            part = rel.split(os.sep)[1] if top == "core" and rel.count(os.sep) >= 2 else None
            allowed = ({part} | closure(part)) if part else None
            for first, rest in include.findall(text):
                if first in above[top]:
                    bad.append(f"{rel}: includes {first}/{rest}, a layer above {top}/")
                elif top == "core" and first == "core":
                    if part is None:
                        bad.append(f"{rel}: a file directly in core/ (every core file belongs to a part)")
                        continue
                    dep = rest.split("/")[0]
                    if dep not in deps:
                        bad.append(f"{rel}: includes core/{rest}, which is in no core part")
                    elif dep not in allowed:
                        bad.append(f"{rel}: includes core/{rest}, but hvr_{part} does not link hvr_{dep} "
                                   f"(it links {', '.join(sorted(closure(part))) or 'no core part'})")
for b in bad:
    print(b)
print(f"layering: {len(deps)} core parts, {len(bad)} violations")
sys.exit(1 if bad else 0)
