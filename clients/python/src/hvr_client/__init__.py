"""Python client of hvr-server.

    from hvr_client import Client
    c = Client("127.0.0.1:50051")
    f = c.render("default_right", {"hand_pose": [0.0] * 45, "global_orient": [0, 0, 0]}, size=128)
    f.layers["rgba"]        # (128, 128, 4) float32; also albedo, illum, depth, normal (occupancy on request)
    f.header["render_ms"], f.attributes["hvr/camera"]

Poses and cameras are the JSON objects of docs/formats.md (dicts); edits are appearance objects
(light_scale, albedo_shift, albedo_target, albedo_clamp, shadow_bones). A failed call raises HvrError
with the gRPC status code name and the server's message."""
import grpc
from google.protobuf import json_format

from ._gen.hvr.v1 import hvr_pb2, hvr_pb2_grpc
from .exr import layers as _layers
from .exr import read_exr

__all__ = ["Client", "Frame", "HvrError", "read_exr", "hvr_pb2"]

_CODES = {c.value[0]: c.name for c in grpc.StatusCode}


class HvrError(Exception):
    """A failed call: .code is the gRPC status code name (e.g. 'INVALID_ARGUMENT'), .message the server's."""

    def __init__(self, code, message):
        super().__init__(f"{code}: {message}")
        self.code, self.message = code, message


class Frame:
    """One rendered frame: .header (dict of the FrameHeader), .layers (dict name -> numpy array),
    .attributes (the EXR's string attributes: hvr/pose, hvr/camera, hvr/edit, ...), .data (the bytes)."""

    def __init__(self, header, data):
        self.error = None  # RenderLive with a failed pose: the HvrError
        self.header = {f.name: (list(getattr(header, f.name)) if f.label == f.LABEL_REPEATED else getattr(header, f.name))
                       for f in header.DESCRIPTOR.fields}
        self.data = data
        self.layers, self.attributes = {}, {}
        if header.encoding == "ENCODING_EXR_NONE":
            channels, self.attributes = read_exr(data)
            self.layers = _layers(channels)

    def __repr__(self):
        return f"Frame({self.header.get('width')}x{self.header.get('height')}, layers={sorted(self.layers)})"


def _raise(e):
    raise HvrError(e.code().name, e.details()) from None


def _pose(p, out):
    """A pose object of docs/formats.md; as with `hvr render --server`, avatars take 45 flat-hand relative
    axis-angles (no PCA, convention "flat"), and betas are the avatar's own (ignored here)."""
    unknown = set(p) - {"hand_pose", "global_orient", "transl", "transl_origin", "betas", "convention", "pca", "side", "comment", "name"}
    if unknown:
        raise ValueError(f"pose: unknown field(s) {sorted(unknown)} (hand_pose, global_orient, transl, transl_origin, betas, convention, side)")
    if p.get("convention", "flat") != "flat":
        raise ValueError('pose: avatars take flat-hand relative poses ("convention": "flat")')
    if "pca" in p:
        raise ValueError("pose: avatars take 45 axis-angles ('hand_pose'), not PCA coefficients")
    out.hand_pose.extend(p.get("hand_pose", [0.0] * 45))
    out.global_orient.extend(p.get("global_orient", []))
    out.transl.extend(p.get("transl", []))
    if p.get("transl_origin", "mano") not in ("mano", "middle_mcp"):
        raise ValueError(f"pose: transl_origin is {p['transl_origin']!r}, expected 'mano' (smplx) or 'middle_mcp'")
    out.transl_origin = p.get("transl_origin", "mano")
    if p.get("side", "right") not in ("right", "left"):
        raise ValueError(f"pose: side is {p['side']!r}, expected 'right' or 'left'")
    out.side = p.get("side", "right")


def _camera(c, out):
    for k in ("fx", "fy", "cx", "cy"):
        setattr(out, k, float(c[k]))
    out.width, out.height = int(c["width"]), int(c["height"])
    if "R" in c:
        out.rotation.extend([float(v) for row in c["R"] for v in row])
    if "t" in c:
        out.translation.extend([float(v) for v in c["t"]])


def _edit(e, out):
    unknown = set(e) - {"light_scale", "albedo_shift", "albedo_target", "albedo_clamp", "shadow_bones", "name", "comment"}
    if unknown:
        raise ValueError(f"edit: unknown field(s) {sorted(unknown)}")
    if "light_scale" in e:
        out.light_scale = float(e["light_scale"])
    out.albedo_shift.extend(e.get("albedo_shift", []))
    out.albedo_target_mean.extend(e.get("albedo_target", []))
    out.albedo_clamp = bool(e.get("albedo_clamp", False))
    out.shadow_bones.extend(int(b) for b in e.get("shadow_bones", []))


class Client:
    """A connection to one hvr-server. token: bearer token; ca / cert / key: PEM bytes for TLS / mTLS."""

    def __init__(self, target, token=None, ca=None, cert=None, key=None, timeout=300.0):
        if ca or cert:
            creds = grpc.ssl_channel_credentials(root_certificates=ca, private_key=key, certificate_chain=cert)
            self._channel = grpc.secure_channel(target, creds)
        else:
            self._channel = grpc.insecure_channel(target)
        self._stub = hvr_pb2_grpc.HandRendererStub(self._channel)
        self._md = [("authorization", f"Bearer {token}")] if token else None
        self.timeout = timeout

    def close(self):
        self._channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *a):
        self.close()

    # Requests ----------------------------------------------------------------------------------
    def _options(self, sampling, precision, edit, appearance, layers, samples, seed, raw_encoding, half):
        o = hvr_pb2.RenderOptions()
        o.sampling = hvr_pb2.SAMPLING_FAST if sampling == "fast" else hvr_pb2.SAMPLING_REFERENCE
        if sampling not in ("fast", "reference"):
            raise ValueError(f"sampling is {sampling!r}, expected 'fast' or 'reference'")
        o.precision = {"auto": hvr_pb2.PRECISION_AUTO, "f32": hvr_pb2.PRECISION_F32, "bf16": hvr_pb2.PRECISION_BF16}[precision]
        o.samples, o.seed = samples, seed
        if appearance:
            o.appearance_id = appearance
        elif edit:
            _edit(edit, o.edit)
        enc = {None: hvr_pb2.ENCODING_EXR_NONE, "none": hvr_pb2.ENCODING_EXR_NONE, "piz": hvr_pb2.ENCODING_EXR_PIZ,
               "zip": hvr_pb2.ENCODING_EXR_ZIP, "dwaa": hvr_pb2.ENCODING_EXR_DWAA, "png": hvr_pb2.ENCODING_PNG}[raw_encoding]
        o.output.encoding = enc
        o.output.half = half
        for l in layers or []:
            o.output.layers.append(l)
        o.bone_occupancy = "occupancy" in (layers or [])
        return o

    def _frame(self, pose, camera, size, distance, out):
        _pose(pose, out.pose)
        if camera:
            _camera(camera, out.camera)
        out.size, out.distance = size, distance

    def _frames(self, chunks, errors_raise=True):
        """FrameChunks -> Frames, in stream order. A frame the server reports as failed (RenderLive: a bad
        or refused pose) raises HvrError, or with errors_raise=False comes as a Frame whose .error is set."""
        parts, header = [], None
        try:
            for c in chunks:
                if c.HasField("header"):
                    header, parts = c.header, []
                    if header.error_code:
                        err = HvrError(_CODES.get(header.error_code, str(header.error_code)), header.error_message)
                        if errors_raise:
                            raise err
                        f = Frame(header, b"")
                        f.error = err
                        yield f
                        continue
                parts.append(c.data)
                if c.last:
                    yield Frame(header, b"".join(parts))
        except grpc.RpcError as e:
            _raise(e)

    def render(self, avatar, pose, camera=None, size=256, distance=0.5, edit=None, appearance=None, layers=None,
               sampling="fast", precision="auto", samples=0, seed=0, encoding=None, half=False):
        """One frame. encoding None: uncompressed EXR decoded into .layers; 'piz', 'zip', 'dwaa', 'png':
        the bytes as the server encodes them (.data), not decoded."""
        q = hvr_pb2.RenderRequest(avatar=avatar)
        self._frame(pose, camera, size, distance, q.frame)
        q.options.CopyFrom(self._options(sampling, precision, edit, appearance, layers, samples, seed, encoding, half))
        try:
            return next(self._frames(self._stub.Render(q, timeout=self.timeout, metadata=self._md)))
        except StopIteration:
            raise HvrError("UNKNOWN", "the server sent no frame") from None

    def sequence(self, avatar, poses, camera=None, size=256, distance=0.5, framing="union", **kw):
        """A generator of Frames, one per pose (RenderSequence: one call, frames streamed as they finish).
        framing (without a camera): 'union' one camera holding every pose, 'first' the first pose's, 'each'
        every pose framed anew."""
        framings = {"union": hvr_pb2.FRAMING_UNION, "first": hvr_pb2.FRAMING_FIRST, "each": hvr_pb2.FRAMING_EACH}
        if framing not in framings:
            raise ValueError(f"framing is {framing!r}, expected 'union', 'first' or 'each'")
        q = hvr_pb2.RenderSequenceRequest(avatar=avatar, framing=framings[framing])
        for p in poses:
            self._frame(p, camera, size, distance, q.frames.add())
        q.options.CopyFrom(self._options(kw.pop("sampling", "fast"), kw.pop("precision", "auto"), kw.pop("edit", None),
                                         kw.pop("appearance", None), kw.pop("layers", None), kw.pop("samples", 0),
                                         kw.pop("seed", 0), kw.pop("encoding", None), kw.pop("half", False)))
        if kw:
            raise TypeError(f"sequence: unexpected arguments {sorted(kw)}")
        yield from self._frames(self._stub.RenderSequence(q, timeout=self.timeout, metadata=self._md))

    def live(self, avatar, poses, camera=None, size=128, distance=0.5, preview=2, **kw):
        """A generator of Frames for an iterable of poses (RenderLive: the newest pose wins; with preview N
        each new pose comes first at 1/N of the resolution, Frame.header['preview'] set)."""
        opts = self._options(kw.pop("sampling", "fast"), kw.pop("precision", "auto"), kw.pop("edit", None), kw.pop("appearance", None),
                             kw.pop("layers", None), kw.pop("samples", 0), kw.pop("seed", 0), kw.pop("encoding", None), kw.pop("half", False))
        if kw:
            raise TypeError(f"live: unexpected arguments {sorted(kw)}")

        def requests():
            for i, p in enumerate(poses):
                r = hvr_pb2.LiveRequest(pose_id=i)
                self._frame(p, camera, size, distance, r.render.frame)
                if i == 0:
                    r.render.avatar = avatar
                    r.render.options.CopyFrom(opts)
                    r.preview_scale = preview
                yield r

        yield from self._frames(self._stub.RenderLive(requests(), timeout=self.timeout, metadata=self._md), errors_raise=False)

    def mesh(self, avatar, pose, resolution=128, level=0.5, format="glb", colour=True, seed=0):
        """The posed avatar's occupancy surface (ExportMesh) as bytes: 'glb', 'ply' or 'obj'; returns
        (bytes, header dict: vertices, triangles, voxel_m, closed, ...)."""
        formats = {"glb": hvr_pb2.MESH_FORMAT_GLB, "ply": hvr_pb2.MESH_FORMAT_PLY, "obj": hvr_pb2.MESH_FORMAT_OBJ}
        if format not in formats:
            raise ValueError(f"format is {format!r}, expected 'glb', 'ply' or 'obj'")
        q = hvr_pb2.ExportMeshRequest(avatar=avatar, resolution=resolution, level=level, format=formats[format],
                                      no_colour=not colour, seed=seed)
        _pose(pose, q.pose)
        header, parts = None, []
        try:
            for c in self._stub.ExportMesh(q, timeout=self.timeout, metadata=self._md):
                if c.HasField("header"):
                    header = c.header
                parts.append(c.data)
        except grpc.RpcError as e:
            _raise(e)
        data = b"".join(parts)
        if header is None or len(data) != header.encoded_bytes:
            raise HvrError("DATA_LOSS", "the mesh stream ended early")
        return data, {f.name: v for f, v in header.ListFields()}

    # Avatars and appearances ---------------------------------------------------------------------
    def _call(self, fn, req):
        try:
            return fn(req, timeout=self.timeout, metadata=self._md)
        except grpc.RpcError as e:
            _raise(e)

    def avatars(self):
        """The served avatars as dicts (name, side, vertices, outputs, ...)."""
        r = self._call(self._stub.ListAvatars, hvr_pb2.ListAvatarsRequest())
        return [json_format.MessageToDict(a, preserving_proto_field_name=True) for a in r.avatars]

    def create_appearance(self, avatar, edit):
        e = hvr_pb2.Edit()
        _edit(edit, e)
        return self._call(self._stub.CreateAppearance, hvr_pb2.CreateAppearanceRequest(avatar=avatar, edit=e)).id

    def appearances(self, avatar=""):
        r = self._call(self._stub.ListAppearances, hvr_pb2.ListAppearancesRequest(avatar=avatar))
        return [json_format.MessageToDict(a, preserving_proto_field_name=True) for a in r.appearances]

    def get_appearance(self, id):
        return json_format.MessageToDict(self._call(self._stub.GetAppearance, hvr_pb2.GetAppearanceRequest(id=id)),
                                         preserving_proto_field_name=True)

    def delete_appearance(self, id):
        self._call(self._stub.DeleteAppearance, hvr_pb2.DeleteAppearanceRequest(id=id))
