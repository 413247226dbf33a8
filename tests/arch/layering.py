#!/usr/bin/python3
"""The layering the CMake targets declare, checked on every #include (header-only includes too, which a
linker never sees):

- a file in core/<part>/ includes only core/<dep>/ headers of the parts its library links (the
  transitive closure of target_link_libraries in core/<part>/CMakeLists.txt) and kernels/;
- kernels/ includes nothing of core/, proto/, server/ or client/; core/ nothing of proto/, server/,
  client/; proto/ nothing of server/ or client/; server/ and client/ nothing of each other.

With --libs BUILD_DIR it checks the same layering on the built static libraries, where a wrong
dependency is a symbol, not an include (static libraries resolve nothing until the final link, and
hvr_core links every part, so the linker alone would accept it): every hvr symbol a library leaves
undefined must be defined (strongly: nm types T, D, B, R) in itself or in a library it may use - a
core part's link closure and hvr_kernels; hvr_api: core, kernels and hvr_proto; the server and
client libraries: all of those but not each other; hvr_kernels and hvr_proto: none of ours.

  layering.py SOURCE_DIR [--libs BUILD_DIR]      (exit 1 with one line per violation)
"""
import os
import re
import subprocess
import sys

args = [a for a in sys.argv[1:] if a != "--libs"]
root = args[0] if args else os.path.join(os.path.dirname(__file__), "..", "..")
build = args[1] if "--libs" in sys.argv[1:] and len(args) > 1 else None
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


def symbols(lib):
    """(strongly defined, undefined) mangled symbols of a static library, from nm -P."""
    out = subprocess.run(["nm", "-P", "-g", lib], capture_output=True, text=True, check=True).stdout
    defined, undefined = set(), set()
    for line in out.splitlines():
        f = line.split()
        if len(f) < 2 or f[0].endswith(":"):
            continue
        if f[1] == "U":
            undefined.add(f[0])
        elif f[1] in "TDBR":
            defined.add(f[0])
    return defined, undefined - defined


checked = 0
if build:
    libs = {f"core/{p}": os.path.join(build, "core", p, f"libhvr_{p}.a") for p in deps}
    libs.update({"kernels": os.path.join(build, "kernels", "libhvr_kernels.a"), "proto": os.path.join(build, "proto", "libhvr_proto.a"),
                 "api": os.path.join(build, "proto", "libhvr_api.a"), "server": os.path.join(build, "server", "libhvr_server_lib.a"),
                 "client": os.path.join(build, "client", "libhvr_client_lib.a")})
    missing = [p for p in libs.values() if not os.path.isfile(p)]
    if missing:
        sys.exit(f"layering.py: not built: {', '.join(missing)} (build first)")
    core = {f"core/{p}" for p in deps}
    may_use = {f"core/{p}": {f"core/{d}" for d in closure(p)} | {"kernels"} for p in deps}
    may_use.update({"kernels": set(), "proto": set(), "api": core | {"kernels", "proto"}, "server": core | {"kernels", "proto", "api"},
                    "client": core | {"kernels", "proto", "api"}})
    syms = {name: symbols(path) for name, path in libs.items()}
    owner = {}
    for name, (defined, _) in syms.items():
        for sym in defined:
            owner.setdefault(sym, name)
    for name, (_, undefined) in sorted(syms.items()):
        for sym in sorted(undefined):
            checked += 1
            where = owner.get(sym)
            if where and where != name and where not in may_use[name]:
                pretty = subprocess.run(["c++filt", sym], capture_output=True, text=True).stdout.strip() or sym
                bad.append(f"{os.path.relpath(libs[name], build)}: uses {pretty[:160]}, defined in {os.path.relpath(libs[where], build)}, "
                           f"a library it may not use")
for b in bad:
    print(b)
print(f"layering: {len(deps)} core parts, {len(bad)} violations" + (f" ({checked} undefined symbols of {len(syms)} libraries checked)" if build else ""))
sys.exit(1 if bad else 0)
