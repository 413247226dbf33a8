"""Uncompressed scanline OpenEXR (what hvr-server writes for ENCODING_EXR_NONE) -> numpy arrays.

Only what the client asks the server for is read: single-part scanline files without compression,
HALF / FLOAT / UINT channels. Anything else is refused with a ValueError naming what was found."""
import struct

import numpy as np

_MAGIC = 20000630
_TYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}


def _cstr(buf, pos):
    end = buf.index(b"\0", pos)
    return buf[pos:end].decode("latin-1"), end + 1


def read_exr(data):
    """(channels: dict name -> (H, W) array, attributes: dict name -> str for string attributes)."""
    buf = bytes(data)
    if len(buf) < 8 or struct.unpack_from("<i", buf, 0)[0] != _MAGIC:
        raise ValueError("not an OpenEXR file")
    flags = struct.unpack_from("<I", buf, 4)[0]
    if flags & 0x1200:  # tiled or multi-part
        raise ValueError("only single-part scanline EXR is supported")
    pos, chans, attrs, window, compression = 8, [], {}, None, None
    while True:
        name, pos = _cstr(buf, pos)
        if not name:
            break
        typ, pos = _cstr(buf, pos)
        size = struct.unpack_from("<i", buf, pos)[0]
        pos += 4
        value = buf[pos:pos + size]
        pos += size
        if name == "channels":
            p = 0
            while value[p] != 0:
                cname, p = _cstr(value, p)
                ptype, _, _, xs, ys = struct.unpack_from("<iB3sii", value, p)
                p += 16
                if (xs, ys) != (1, 1):
                    raise ValueError(f"channel {cname}: subsampled channels are not supported")
                chans.append((cname, _TYPES[ptype]))
        elif name == "dataWindow":
            window = struct.unpack_from("<iiii", value, 0)
        elif name == "compression":
            compression = value[0]
        elif typ == "string":
            attrs[name] = value.decode("utf-8", "replace")
    if window is None:
        raise ValueError("EXR without a dataWindow")
    if compression != 0:
        raise ValueError(f"EXR compression {compression}: ask the server for encoding 'none'")
    x0, y0, x1, y1 = window
    w, h = x1 - x0 + 1, y1 - y0 + 1
    offsets = struct.unpack_from(f"<{h}Q", buf, pos)
    out = {c: np.empty((h, w), dt) for c, dt in chans}
    for off in offsets:
        y, n = struct.unpack_from("<ii", buf, off)
        p = off + 8
        row = y - y0
        for c, dt in chans:
            k = w * dt.itemsize
            out[c][row] = np.frombuffer(buf, dt, w, p)
            p += k
    return out, attrs


def layers(channels):
    """Channels grouped into hvr's layers: rgba (H,W,4), albedo (H,W,3), illum (H,W), depth (H,W),
    normal (H,W,3), occupancy (H,W,16); float32 throughout."""
    f = lambda n: channels[n].astype(np.float32)  # noqa: E731
    out = {}
    if all(c in channels for c in "RGBA"):
        out["rgba"] = np.stack([f(c) for c in "RGBA"], -1)
    if all(f"albedo.{c}" in channels for c in "RGB"):
        out["albedo"] = np.stack([f(f"albedo.{c}") for c in "RGB"], -1)
    if "illum.Y" in channels:
        out["illum"] = f("illum.Y")
    if "Z" in channels:
        out["depth"] = f("Z")
    if all(f"N.{c}" in channels for c in "XYZ"):
        out["normal"] = np.stack([f(f"N.{c}") for c in "XYZ"], -1)
    occ = [f"occ.b{k:02d}" for k in range(16)]
    if all(c in channels for c in occ):
        out["occupancy"] = np.stack([f(c) for c in occ], -1)
    return out
