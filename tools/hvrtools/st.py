"""Minimal safetensors reader/writer for hvr's tools (numpy only; no extra packages)."""
import hashlib
import json
import os
import struct

import numpy as np

_DT = {"F32": np.float32, "F64": np.float64, "F16": np.float16, "I64": np.int64, "I32": np.int32,
       "I16": np.int16, "I8": np.int8, "U8": np.uint8, "BOOL": np.bool_}
_NAME = {np.dtype(v): k for k, v in _DT.items()}


def read(path):
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    meta = header.pop("__metadata__", {})
    base = 8 + n
    out = {}
    for k, v in header.items():
        b, e = v["data_offsets"]
        out[k] = np.frombuffer(data[base + b:base + e], dtype=_DT[v["dtype"]]).reshape(v["shape"]).copy()
    return out, meta


DIGEST_KEY = "hvr.digest"


def _encoded(tensors):
    """(key, dtype name, shape, bytes) of every tensor in key order: Python's string order is the
    UTF-8 byte order hvr's digest and header use."""
    out = []
    for k in sorted(tensors):
        a = np.ascontiguousarray(tensors[k])
        out.append((k, _NAME[a.dtype], a.shape, a.tobytes()))
    return out


def _digest(encoded, meta):
    """hvr's integrity digest of a safetensors file (core/formats/safetensors.cpp, tensorFileDigest):
    SHA-256 over "hvr-digest-v1", every metadata entry but the digest (key, length, value; sorted by
    key), then every tensor (key, dtype, shape, byte length, bytes; sorted by key); strings with their
    terminating NUL, integers as little-endian u64."""
    h = hashlib.sha256()

    def s(text):
        h.update(text.encode("utf-8") + b"\0")

    def u64(v):
        h.update(struct.pack("<Q", v))

    s("hvr-digest-v1")
    for k in sorted(meta):
        if k == DIGEST_KEY:
            continue
        v = meta[k].encode("utf-8")
        s(k)
        u64(len(v))
        h.update(v)
    s("tensors")
    for k, dtype, shape, raw in encoded:
        s(k)
        s(dtype)
        u64(len(shape))
        for e in shape:
            u64(e)
        u64(len(raw))
        h.update(raw)
    return "sha256:" + h.hexdigest()


def write(path, tensors, meta=None):
    """Writes a safetensors file atomically (a temporary file beside it, then a rename), signed with
    hvr's digest (any digest in meta is replaced: a rewritten file's old one would be stale)."""
    encoded = _encoded(tensors)
    meta = {str(k): str(v) for k, v in (meta or {}).items()}
    meta[DIGEST_KEY] = _digest(encoded, meta)
    header, off = {}, 0
    for k, dtype, shape, raw in encoded:
        header[k] = {"dtype": dtype, "shape": list(shape), "data_offsets": [off, off + len(raw)]}
        off += len(raw)
    header["__metadata__"] = meta
    h = json.dumps(header).encode()
    h += b" " * ((8 - (len(h) + 8) % 8) % 8)
    tmp = "%s.tmp.%d" % (path, os.getpid())
    try:
        with open(tmp, "wb") as f:
            f.write(struct.pack("<Q", len(h)))
            f.write(h)
            for _, _, _, raw in encoded:
                f.write(raw)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
