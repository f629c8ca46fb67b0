"""Canonical frame schema: the single source of truth for what one processed frame is.

Every preprocessor yields :class:`Frame` objects together with one :class:`SceneMeta` per scene;
the shard writer and every reader go through :func:`encode_frame` / :func:`decode_frame` in this
module and nowhere else.

Conventions (these hold for every dataset after preprocessing):

* **Image** ``rgb``: ``(H, W, 3) uint8``, RGB channel order (not OpenCV's BGR).
* **Depth** ``depth_m``: ``(H, W) float32`` planar z-depth (the z coordinate of the surface point
  in camera coordinates, *not* the distance along the ray). Metres for metric datasets, the
  dataset's own arbitrary unit otherwise (``SceneMeta.is_metric`` says which).
  ``0`` marks an invalid pixel, :data:`SKY_DEPTH` (``-1``) marks sky (a ray to infinity).
  ``None`` for camera-only data.
* **Intrinsics** ``K``: ``(3, 3) float64`` pinhole matrix in pixels, zero skew, OpenCV convention:
  integer pixel index ``u`` has its centre at ``x = (u - cx) * z / fx`` (likewise ``v``, ``cy``,
  ``fy``); the top-left pixel's centre is ``(0, 0)``, so the image spans ``[-0.5, W - 0.5]``.
  COLMAP-style ``+0.5`` intrinsics must be converted by the preprocessor.
* **Pose** ``cam_to_world``: ``(4, 4) float64`` rigid transform mapping camera coordinates to world
  coordinates, OpenCV camera axes (x right, y down, z forward), rotation orthonormal with det +1.
  World units equal depth units. Single-view datasets store the identity.
* **Masks**: optional ``(H, W) bool`` arrays: ``sky_mask`` (True = sky), ``dynamic_mask``
  (True = moving or foreground object), ``valid_mask`` (True = depth trustworthy; when present,
  the reader does *not* zero depth outside it: the mask is kept as data).

On-disk encoding of one frame (the members of one webdataset sample, key ``<scene key>-<frame>``):

============  ===========================================================================
member        content
============  ===========================================================================
``rgb.jpg``   JPEG, quality :data:`JPEG_QUALITY`, RGB
``depth.npy.zst`` a float16 ``.npy`` file compressed as one standard zstd frame (level 3, with the
              frame's content checksum):
              ``np.load(io.BytesIO(zstandard.decompress(b)))`` or ``zstd -d`` reads it.
              Chosen by measurement (README, ``python -m bench.shards``): relative error
              <= 2**-11 = 4.9e-4, 0 and -1 exact, range 6e-5 .. 65504 m; on real depth
              (TartanAir, Kinect) 0.3-0.4 bytes/pixel instead of 2.0 for raw float16, and
              decoding at 1200-1600 frames/s at 512x384 on one core (log-quantised 16-bit PNG
              and zlib'd float16 are slower to decode; raw float16 is 5-6x larger).
``sky.png``   8-bit PNG, 255 = True (likewise ``dynamic.png``, ``valid.png``)
``meta.json`` UTF-8 JSON: K, cam_to_world, frame index, timestamp and the scene's fields
============  ===========================================================================
"""
from __future__ import annotations

import functools
import io
import json
import logging
import math
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import zstandard

from cut3r_data import imageio

logger = logging.getLogger(__name__)

__all__ = [
    "SCHEMA_VERSION",
    "SKY_DEPTH",
    "DEPTH_SOURCES",
    "MEMBERS",
    "DEPTH_MEMBER",
    "decode_depth",
    "decode_rgb",
    "MAX_META_BYTES",
    "Frame",
    "SceneMeta",
    "SchemaError",
    "encode_frame",
    "decode_frame",
    "decode_member",
    "validate_frame",
    "sample_key",
]

#: Bumped on any change to fields, units or encodings. Readers refuse other major versions.
SCHEMA_VERSION = 1
#: Depth value marking sky (a ray that hits nothing). Distinct from 0 (invalid).
SKY_DEPTH = -1.0
#: Largest max |R R^T - I| of a stored pose's rotation (float64 storage; the preprocessors'
#: input tolerance is ``preprocess.formats.poses.RIGID_TOL``, and they re-orthonormalise).
POSE_ORTHO_TOL = 1e-5
#: Where the depth of a scene comes from.
DEPTH_SOURCES = ("sensor", "lidar", "mvs", "render", "disparity", "none")
#: JPEG quality of the stored RGB (>= 90 by design).
JPEG_QUALITY = 95
#: Largest encodable depth value (float16 max); a preprocessor must clip or invalidate beyond it.
MAX_DEPTH = 65504.0
#: Bound on the size of one JSON metadata member: a reader refuses larger ones.
MAX_META_BYTES = 64 * 1024
#: Member suffixes in their fixed order inside a sample. The index has one column group per name.
MEMBERS = ("rgb.jpg", "depth.npy.zst", "sky.png", "dynamic.png", "valid.png", "meta.json")
#: The depth member's suffix.
DEPTH_MEMBER = "depth.npy.zst"
#: zstd level for depth: level 3 is where size stops improving much while encoding stays fast.
DEPTH_ZSTD_LEVEL = 3
#: Bound on a decompressed depth member (a 8192 x 8192 float16 map plus the .npy header).
MAX_DEPTH_BYTES = 8192 * 8192 * 2 + 4096
_MASK_MEMBERS = {"sky_mask": "sky.png", "dynamic_mask": "dynamic.png", "valid_mask": "valid.png"}


class SchemaError(ValueError):
    """A frame or scene violates the canonical schema (the message says which field and why)."""


@dataclass(frozen=True, kw_only=True)
class SceneMeta:
    """Per-scene facts, identical for every frame of the scene.

    Attributes:
        slug: dataset slug (a key of ``cut3r_data.registry.REGISTRY``).
        split: ``"train"``, ``"val"``, ``"test"``... as the dataset defines them.
        scene_id: the dataset's own scene / sequence identifier.
        subsequence: camera id, difficulty or stream name inside a scene ("" when none); a
            scene plus sub-sequence is one ordered stream of frames.
        is_metric: depth and translations are in metres.
        is_dynamic: the scene contains moving content.
        is_video: frame order is meaningful (temporal), not an unordered photo collection.
        camera_only: no depth (frames carry ``depth_m=None``).
        single_view: frames are independent images (no meaningful relative poses).
        depth_source: one of :data:`DEPTH_SOURCES`.
        provenance: raw files read, transforms applied, package version (JSON-serialisable).
    """

    slug: str
    split: str
    scene_id: str
    subsequence: str = ""
    is_metric: bool
    is_dynamic: bool
    is_video: bool
    camera_only: bool = False
    single_view: bool = False
    depth_source: str
    provenance: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("slug", "split", "scene_id"):
            if not getattr(self, name):
                raise SchemaError(f"SceneMeta.{name} must be a non-empty string")
        if self.depth_source not in DEPTH_SOURCES:
            raise SchemaError(
                f"SceneMeta.depth_source={self.depth_source!r} is not one of {DEPTH_SOURCES}"
            )
        if self.camera_only != (self.depth_source == "none"):
            raise SchemaError("camera_only scenes must have depth_source='none' and vice versa")

    @property
    def uid(self) -> str:
        """Unique scene handle inside a dataset: ``split/scene_id[/subsequence]``."""
        parts = [self.split, self.scene_id] + ([self.subsequence] if self.subsequence else [])
        return "/".join(parts)

    def flags(self) -> dict[str, bool]:
        """The boolean flags as a dict (the order is the schema's)."""
        return {
            "is_metric": self.is_metric,
            "is_dynamic": self.is_dynamic,
            "is_video": self.is_video,
            "camera_only": self.camera_only,
            "single_view": self.single_view,
        }

    def to_json_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["provenance"] = dict(self.provenance)
        return d


@dataclass(frozen=True, kw_only=True, eq=False)
class Frame:
    """One frame in the canonical schema (see the module docstring for every convention).

    Attributes:
        rgb: (H, W, 3) uint8 RGB.
        depth_m: (H, W) float32 planar depth, 0 = invalid, -1 = sky; None when camera-only.
        K: (3, 3) float64 intrinsics in pixels, OpenCV pixel-centre convention.
        cam_to_world: (4, 4) float64 camera-to-world, OpenCV camera axes.
        frame_index: the frame's index in the dataset's own numbering (ordering key).
        timestamp: seconds, or None when the dataset has no time stamps.
        sky_mask, dynamic_mask, valid_mask: optional (H, W) bool masks.
        source: raw file(s) this frame was read from (for error messages and provenance).
    """

    rgb: np.ndarray
    depth_m: np.ndarray | None
    K: np.ndarray
    cam_to_world: np.ndarray
    frame_index: int
    timestamp: float | None = None
    sky_mask: np.ndarray | None = None
    dynamic_mask: np.ndarray | None = None
    valid_mask: np.ndarray | None = None
    source: str = ""

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.rgb.shape[0]), int(self.rgb.shape[1])


def _where(frame: Frame) -> str:
    return f" (frame {frame.frame_index}" + (f", {frame.source}" if frame.source else "") + ")"


def validate_frame(frame: Frame, *, camera_only: bool = False) -> None:
    """Check one frame against the schema.

    Raises:
        SchemaError: naming the field, the problem and the frame's source.
    """
    w = _where(frame)
    rgb = frame.rgb
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise SchemaError(f"rgb must be (H, W, 3) uint8, got {getattr(rgb, 'shape', None)} "
                          f"{getattr(rgb, 'dtype', type(rgb))}{w}")
    h, wd = rgb.shape[:2]
    if h < 1 or wd < 1:
        raise SchemaError(f"rgb is empty{w}")
    K = np.asarray(frame.K)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise SchemaError(f"K must be a finite 3x3 matrix{w}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SchemaError(f"K has non-positive focal length fx={K[0, 0]}, fy={K[1, 1]}{w}")
    if K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise SchemaError(f"K must be [[fx,0,cx],[0,fy,cy],[0,0,1]] (zero skew), got {K.tolist()}{w}")
    T = np.asarray(frame.cam_to_world)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SchemaError(f"cam_to_world must be a finite 4x4 matrix{w}")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise SchemaError(f"cam_to_world last row must be [0, 0, 0, 1], got {T[3].tolist()}{w}")
    R = T[:3, :3]
    ortho_err = float(np.abs(R @ R.T - np.eye(3)).max())
    if ortho_err > POSE_ORTHO_TOL:
        raise SchemaError(f"cam_to_world rotation is not orthonormal (max |RR^T - I| = "
                          f"{ortho_err:.2e}){w}")
    det = float(np.linalg.det(R))
    if det < 0:
        raise SchemaError(f"cam_to_world rotation has det {det:+.4f} (a reflection: check the "
                          f"axis convention){w}")
    if camera_only:
        if frame.depth_m is not None:
            raise SchemaError(f"camera-only scene has depth{w}")
    else:
        d = frame.depth_m
        if not isinstance(d, np.ndarray) or d.dtype != np.float32 or d.shape != (h, wd):
            raise SchemaError(f"depth_m must be ({h}, {wd}) float32 like rgb, got "
                              f"{getattr(d, 'shape', None)} {getattr(d, 'dtype', type(d))}{w}")
        if not np.all(np.isfinite(d)):
            raise SchemaError(f"depth_m has {int(np.sum(~np.isfinite(d)))} non-finite values "
                              f"(write 0 for invalid, {SKY_DEPTH} for sky){w}")
        bad = (d < 0) & (d != SKY_DEPTH)
        if bad.any():
            raise SchemaError(f"depth_m has {int(bad.sum())} negative values other than the sky "
                              f"marker {SKY_DEPTH}{w}")
        if d.max(initial=0) > MAX_DEPTH:
            raise SchemaError(f"depth_m max {d.max():.1f} exceeds the encodable {MAX_DEPTH}{w}")
    for name in _MASK_MEMBERS:
        m = getattr(frame, name)
        if m is not None and (not isinstance(m, np.ndarray) or m.dtype != np.bool_ or m.shape != (h, wd)):
            raise SchemaError(f"{name} must be ({h}, {wd}) bool, got {getattr(m, 'shape', None)} "
                              f"{getattr(m, 'dtype', type(m))}{w}")


_KEY_SAFE = re.compile(r"[^A-Za-z0-9_-]")


def sample_key(scene_uid: str, frame_index: int) -> str:
    """Webdataset sample key of a frame: no dots or slashes (webdataset splits keys at the first
    dot of the basename), unique per (scene, frame)."""
    if frame_index < 0:
        raise SchemaError(f"frame_index must be >= 0, got {frame_index}")
    safe = _KEY_SAFE.sub("-", scene_uid)
    if safe != scene_uid.replace("/", "-"):
        # Sanitising lost information: append a short digest so distinct scenes stay distinct.
        import hashlib

        safe += "-" + hashlib.sha1(scene_uid.encode()).hexdigest()[:8]
    return f"{safe}-{frame_index:06d}"


def _png(mask: np.ndarray) -> bytes:
    return imageio.encode_png(mask.astype(np.uint8) * 255)


def _npy_f16_zst(depth: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, depth.astype(np.float16), allow_pickle=False)
    # The frame carries its own checksum too, so `zstd -t` or any zstd reader detects corruption.
    return zstandard.ZstdCompressor(level=DEPTH_ZSTD_LEVEL, write_content_size=True,
                                    write_checksum=True).compress(buf.getvalue())


def _json_float(x: float) -> float:
    # repr of a Python float round-trips exactly; -0.0 is normalised so bytes are stable.
    return float(x) + 0.0


def encode_frame(frame: Frame, scene: SceneMeta) -> list[tuple[str, bytes]]:
    """Encode one frame into (member suffix, bytes) pairs in :data:`MEMBERS` order.

    Raises:
        SchemaError: if the frame violates the schema.
    """
    validate_frame(frame, camera_only=scene.camera_only)
    out: list[tuple[str, bytes]] = [("rgb.jpg", imageio.encode_jpeg(frame.rgb, JPEG_QUALITY))]
    if frame.depth_m is not None:
        out.append((DEPTH_MEMBER, _npy_f16_zst(frame.depth_m)))
    for attr, member in _MASK_MEMBERS.items():
        m = getattr(frame, attr)
        if m is not None:
            out.append((member, _png(m)))
    h, w = frame.hw
    meta = {
        "schema_version": SCHEMA_VERSION,
        "frame_index": int(frame.frame_index),
        "timestamp": None if frame.timestamp is None else _json_float(frame.timestamp),
        "height": h,
        "width": w,
        "K": [[_json_float(v) for v in row] for row in np.asarray(frame.K, np.float64)],
        "cam_to_world": [[_json_float(v) for v in row]
                         for row in np.asarray(frame.cam_to_world, np.float64)],
        "source": frame.source,
        "scene": scene.to_json_dict(),
    }
    out.append(("meta.json", json.dumps(meta, sort_keys=True, separators=(",", ":")).encode()))
    order = {m: i for i, m in enumerate(MEMBERS)}
    out.sort(key=lambda kv: order[kv[0]])
    return out


@functools.lru_cache(maxsize=64)
def _npy_header(prefix: bytes) -> tuple[int, np.dtype, tuple[int, ...], bool]:
    """(data offset, dtype, shape, fortran_order) of an ``.npy`` header, parsed by numpy's own
    ``read_array_header_*`` and cached: every depth member of a dataset has the same header, and
    parsing it (a ``literal_eval``) costs more than the rest of the decode."""
    fp = io.BytesIO(prefix)
    version = np.lib.format.read_magic(fp)
    reader = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
    if version not in reader:
        raise ValueError(f"unsupported .npy version {version}")
    shape, fortran, dtype = reader[version](fp)
    return fp.tell(), dtype, tuple(shape), bool(fortran)


def decode_rgb(data: bytes, reduce: int = 1) -> np.ndarray:
    """The (H, W, 3) uint8 RGB of an ``rgb.jpg`` member; ``reduce`` = 2, 4, 8 decodes it at that
    fraction with libjpeg's DCT scaling (:func:`cut3r_data.imageio.decode_rgb`).

    Raises:
        SchemaError: the bytes do not decode.
    """
    try:
        return imageio.decode_rgb(data, reduce)
    except imageio.ImageDecodeError as exc:
        raise SchemaError(f"rgb.jpg: {exc}") from exc


def decode_depth(data: bytes) -> np.ndarray:
    """The float16 (H, W) C-order array of a ``depth.npy.zst`` member, read-only and without a copy
    (a Fortran-order file is copied once).

    Raises:
        SchemaError: the bytes do not decode, or the array is not 2-D float16.
    """
    try:
        size = zstandard.frame_content_size(data)
    except zstandard.ZstdError as exc:
        raise SchemaError(f"{DEPTH_MEMBER} does not decode: {exc}") from exc
    if size < 0 or size > MAX_DEPTH_BYTES:
        raise SchemaError(f"{DEPTH_MEMBER} declares {size} bytes (unknown or above the "
                          f"{MAX_DEPTH_BYTES} bound)")
    try:
        raw = zstandard.ZstdDecompressor().decompress(data)
        if raw[:6] != b"\x93NUMPY" or len(raw) < 12:
            raise ValueError("not an .npy file")
        hlen = int.from_bytes(raw[8:10], "little") + 10 if raw[6] == 1 else int.from_bytes(raw[8:12], "little") + 12
        offset, dtype, shape, fortran = _npy_header(bytes(raw[:hlen]))
    except (ValueError, OSError, EOFError, zstandard.ZstdError) as exc:
        raise SchemaError(f"{DEPTH_MEMBER} does not decode: {exc}") from exc
    if dtype != np.float16 or len(shape) != 2:
        raise SchemaError(f"{DEPTH_MEMBER} must be 2-D float16, got {dtype} {shape}")
    count = shape[0] * shape[1]
    if len(raw) != offset + 2 * count:
        raise SchemaError(f"{DEPTH_MEMBER} does not decode: {len(raw) - offset} data bytes for a {shape} "
                          f"float16 array")
    arr = np.frombuffer(raw, np.float16, count=count, offset=offset)
    if fortran:  # a column-major file (np.save of a transposed array): one C-order copy
        return np.ascontiguousarray(arr.reshape(shape[::-1]).T)
    return arr.reshape(shape)


def decode_member(suffix: str, data: bytes) -> Any:
    """Decode one member's bytes (see the module docstring for each encoding).

    Raises:
        SchemaError: for an unknown member, an oversized JSON member or undecodable bytes.
    """
    if suffix == "rgb.jpg":
        return decode_rgb(data)
    if suffix == DEPTH_MEMBER:
        return decode_depth(data).astype(np.float32)
    if suffix in _MASK_MEMBERS.values():
        try:
            return imageio.decode_gray(data) > 127
        except imageio.ImageDecodeError as exc:
            raise SchemaError(f"{suffix}: {exc}") from exc
    if suffix == "meta.json":
        if len(data) > MAX_META_BYTES:
            raise SchemaError(f"meta.json is {len(data)} bytes, above the {MAX_META_BYTES} bound")
        try:
            meta = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SchemaError(f"meta.json does not parse: {exc}") from exc
        if not isinstance(meta, dict) or meta.get("schema_version") != SCHEMA_VERSION:
            raise SchemaError(f"meta.json has schema_version "
                              f"{meta.get('schema_version') if isinstance(meta, dict) else None}, "
                              f"this reader understands {SCHEMA_VERSION}")
        return meta
    raise SchemaError(f"unknown member suffix {suffix!r}; known: {MEMBERS}")


def decode_frame(members: Mapping[str, bytes]) -> tuple[Frame, SceneMeta]:
    """Inverse of :func:`encode_frame`: (member suffix -> bytes) to a frame and its scene.

    Raises:
        SchemaError: on unknown or missing members or undecodable data.
    """
    unknown = set(members) - set(MEMBERS)
    if unknown:
        raise SchemaError(f"unknown members {sorted(unknown)}; known: {MEMBERS}")
    for required in ("rgb.jpg", "meta.json"):
        if required not in members:
            raise SchemaError(f"sample lacks its {required} member")
    meta = decode_member("meta.json", members["meta.json"])
    s = dict(meta["scene"])
    scene = SceneMeta(**s)
    rgb = decode_member("rgb.jpg", members["rgb.jpg"])
    depth = decode_member(DEPTH_MEMBER, members[DEPTH_MEMBER]) if DEPTH_MEMBER in members else None
    if depth is None and not scene.camera_only:
        raise SchemaError(f"sample lacks its {DEPTH_MEMBER} member (the scene is not camera-only)")
    masks = {a: decode_member(m, members[m]) for a, m in _MASK_MEMBERS.items() if m in members}
    frame = Frame(
        rgb=rgb,
        depth_m=depth,
        K=np.array(meta["K"], np.float64),
        cam_to_world=np.array(meta["cam_to_world"], np.float64),
        frame_index=int(meta["frame_index"]),
        timestamp=meta["timestamp"],
        source=meta.get("source", ""),
        **masks,
    )
    for name, arr in (("depth_m", depth), *masks.items()):
        if arr is not None and arr.shape != rgb.shape[:2]:
            raise SchemaError(f"{name} is {arr.shape[:2]} but rgb is {rgb.shape[:2]}")
    return frame, scene


def frames_equal(a: Frame, b: Frame) -> bool:
    """Exact equality of every array and field (used by tests and resume checks)."""

    def eq(x: Any, y: Any) -> bool:
        if x is None or y is None:
            return x is None and y is None
        if isinstance(x, np.ndarray):
            return x.shape == np.shape(y) and bool(np.array_equal(x, y))
        if isinstance(x, float) and isinstance(y, float) and math.isnan(x):
            return math.isnan(y)
        return x == y

    names = ("rgb", "depth_m", "K", "cam_to_world", "frame_index", "timestamp", "sky_mask",
             "dynamic_mask", "valid_mask", "source")
    return all(eq(getattr(a, n), getattr(b, n)) for n in names)
