"""Random-access reading of a processed dataset: the public, stable read API.

    >>> ds = cut3r_data.open_processed("/data/cut3r/scannet")      # or "s3://bucket/cut3r/scannet"
    >>> scene = ds.scene_ids()[0]
    >>> f = ds.read_frame(scene, 0)          # f.rgb, f.depth_m, f.K, f.cam_to_world, f.is_metric ...

A frame read costs one ranged read per requested member at the offsets the index records: no scan
of the tar, no read of neighbouring samples. K, pose and flags come from the index (already in
memory), so by default the JSON member is not read at all. Local paths use unbuffered file objects;
any other URL goes through fsspec (``s3://``, ``gs://``, ``http(s)://`` with range requests,
``memory://``) with caching off, so bytes read equal bytes requested.

Every member read is checked against the CRC32 the index stores for it: a corrupted byte raises
:class:`CorruptMemberError` (naming shard, sample key and member) instead of returning damaged
pixels or depth. The index and scenes tables are read whole with Parquet page checksums verified,
so a truncated or byte-flipped table raises :class:`IndexUnreadableError`.
"""
from __future__ import annotations

import io
import json
import logging
import os
import zlib
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import pyarrow.parquet as pq

from cut3r_data.store import schema
from cut3r_data.store.schema import Frame, SceneMeta
from cut3r_data.store.shards import INDEX_NAME, SCENES_NAME, checksums_name, member_column

logger = logging.getLogger(__name__)

__all__ = ["open_processed", "ProcessedDataset", "DatasetFrame", "DatasetNotReadyError",
           "CorruptMemberError", "IndexUnreadableError", "read_table_checked", "load_checksums"]

#: Members a default read_frame fetches (meta.json is redundant with the index).
DEFAULT_MEMBERS = ("rgb.jpg", schema.DEPTH_MEMBER, "sky.png", "dynamic.png", "valid.png")
_MAX_OPEN_FILES = 64


class DatasetNotReadyError(FileNotFoundError):
    """The folder has no index: preprocessing did not finish (or this is not a dataset folder)."""


class IndexUnreadableError(ValueError):
    """``index.parquet`` or ``scenes.parquet`` exists but does not parse (truncated or corrupt)."""


class CorruptMemberError(OSError):
    """A member's bytes do not match the CRC32 the index recorded for them.

    Attributes:
        shard: the shard file.
        key: the sample key (``<scene>-<frame index>``).
        member: the member suffix (``rgb.jpg``, ``depth.npy.zst``, ...).
    """

    def __init__(self, shard: str, key: str, member: str, expected: int, got: int) -> None:
        self.shard, self.key, self.member = shard, key, member
        super().__init__(f"{shard}: member {key}.{member} fails its checksum (CRC32 {got:08x}, the "
                         f"index says {expected:08x}): the shard is corrupted; run `python -m "
                         f"cut3r_data.verify` on the dataset and re-run the preprocessor for this scene")
        self._args = (shard, key, member, expected, got)

    def __reduce__(self):  # picklable although __init__ takes more than a message
        return (type(self), self._args)


def _read_bytes(path: str, fs: Any = None) -> bytes:
    """The whole file, through ``fs`` (fsspec) when given; raises FileNotFoundError."""
    with (fs.open(path, "rb") if fs is not None else open(path, "rb")) as f:
        return f.read()


def load_checksums(folder: str, name: str, fs: Any = None) -> dict[str, str] | None:
    """The ``{file name: sha256}`` map a writer stored next to its tables (None when absent:
    datasets written before checksums existed)."""
    p = f"{folder.rstrip('/')}/{name}"
    try:
        raw = _read_bytes(p, fs)
    except FileNotFoundError:
        return None
    try:
        sums = json.loads(raw.decode("utf-8"))
        if not (isinstance(sums, dict) and all(isinstance(v, str) for v in sums.values())):
            raise ValueError("not a {name: sha256} object")
    except ValueError as exc:
        raise IndexUnreadableError(f"{p} is corrupt ({exc}); restore it from a copy of the dataset, or "
                                   f"delete the dataset folder and re-run the preprocessor") from None
    return sums


def read_table_checked(path: str, fs: Any = None, *, sums: dict[str, str] | None = None):
    """Read a whole Parquet table, verifying its sha256 (when ``sums`` lists it) and page checksums.

    Raises:
        FileNotFoundError: the file does not exist.
        IndexUnreadableError: it exists but is truncated or corrupt (one sentence with the fix).
    """
    import hashlib

    import pyarrow as pa

    raw = _read_bytes(path, fs)
    name = path.rstrip("/").rsplit("/", 1)[-1]
    want = (sums or {}).get(name)
    if want is not None and hashlib.sha256(raw).hexdigest() != want:
        raise IndexUnreadableError(
            f"{path} is corrupt (its sha256 differs from the one recorded when it was written); restore "
            f"it from a copy of the dataset, or delete the dataset folder and re-run the preprocessor")
    try:
        # use_threads=False: the tables are small, and Arrow's parquet worker threads can abort the
        # process at interpreter exit (SIGABRT, "terminate called without an active exception",
        # github.com/apache/arrow/issues/34314; seen once in `python -m cut3r_data.mix` here).
        return pq.read_table(io.BytesIO(raw), page_checksum_verification=True, use_threads=False)
    except (pa.ArrowException, OSError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise IndexUnreadableError(
            f"{path} is truncated or corrupt ({first[:160]}); restore it from a copy of the dataset, "
            f"or delete the dataset folder and re-run the preprocessor") from None


@dataclass(frozen=True, kw_only=True, eq=False)
class DatasetFrame(Frame):
    """A :class:`~cut3r_data.store.schema.Frame` read from a dataset, with its scene and flags."""

    scene: SceneMeta
    position: int

    @property
    def is_metric(self) -> bool:
        return self.scene.is_metric

    @property
    def is_dynamic(self) -> bool:
        return self.scene.is_dynamic

    @property
    def is_video(self) -> bool:
        return self.scene.is_video

    @property
    def camera_only(self) -> bool:
        return self.scene.camera_only

    @property
    def single_view(self) -> bool:
        return self.scene.single_view


def _is_url(path: str) -> bool:
    return "://" in path and not path.startswith("file://")


class ProcessedDataset:
    """A processed dataset folder opened for random access (see :func:`open_processed`).

    Args:
        path: ``<root>/<slug>`` as a local path or fsspec URL.
        opener: optional ``callable(path) -> binary file object`` used for every shard read
            (tests wrap it to count bytes; users can plug in their own IO).
    """

    def __init__(self, path: str | os.PathLike[str], *,
                 opener: Callable[[str], IO[bytes]] | None = None) -> None:
        self.path = str(path).rstrip("/")
        self._fs = None
        if _is_url(self.path):
            import fsspec

            self._fs, _ = fsspec.core.url_to_fs(self.path)
        self._opener = opener
        self._files: OrderedDict[str, IO[bytes]] = OrderedDict()
        self._pid = os.getpid()
        self._sums = load_checksums(self.path, checksums_name(INDEX_NAME), self._fs)
        index = self._read_table(INDEX_NAME)
        scenes = self._read_table(SCENES_NAME)
        meta = index.schema.metadata or {}
        version = meta.get(b"schema_version", b"?").decode()
        if version != str(schema.SCHEMA_VERSION):
            raise schema.SchemaError(
                f"{self.path}: written with schema version {version}, this package reads "
                f"{schema.SCHEMA_VERSION}; re-run the preprocessor with this version")
        self.slug = meta.get(b"slug", b"").decode()
        self.index = index
        self._shard = index.column("shard").to_pylist()
        self._K = index.column("K").combine_chunks().flatten().to_numpy().reshape(-1, 3, 3)
        self._T = index.column("cam_to_world").combine_chunks().flatten().to_numpy().reshape(-1, 4, 4)
        self._frame_index = index.column("frame_index").to_numpy()
        self._wh = np.stack([index.column("width").to_numpy(), index.column("height").to_numpy()], 1)
        self._timestamp = index.column("timestamp").to_numpy(zero_copy_only=False)
        self._source = index.column("source").to_pylist()
        self._loc = {m: (index.column(f"{member_column(m)}_offset").to_numpy(),
                         index.column(f"{member_column(m)}_size").to_numpy(),
                         index.column(f"{member_column(m)}_crc32").to_numpy())
                     for m in schema.MEMBERS}
        self._key = index.column("key").to_pylist()
        self.scenes = scenes
        self._scene_rows: dict[str, tuple[int, int]] = {}
        self._scene_meta: dict[str, SceneMeta] = {}
        self._scene_pos: dict[str, int] = {}
        for pos, r in enumerate(scenes.to_pylist()):
            self._scene_pos[r["scene"]] = pos
            self._scene_rows[r["scene"]] = (r["first_row"], r["num_frames"])
            self._scene_meta[r["scene"]] = SceneMeta(
                slug=r["slug"], split=r["split"], scene_id=r["scene_id"],
                subsequence=r["subsequence"], is_metric=r["is_metric"],
                is_dynamic=r["is_dynamic"], is_video=r["is_video"],
                camera_only=r["camera_only"], single_view=r["single_view"],
                depth_source=r["depth_source"], provenance=json.loads(r["provenance"]))

    # -- IO -----------------------------------------------------------------------------------
    def _join(self, rel: str) -> str:
        return f"{self.path}/{rel}"

    def _read_table(self, name: str):
        p = self._join(name)
        try:
            return read_table_checked(p, self._fs, sums=self._sums)
        except FileNotFoundError:
            raise DatasetNotReadyError(
                f"{p} does not exist: {self.path} is not a finished processed dataset. Run (or "
                f"resume) `python -m preprocess.<slug> --raw RAW --out ROOT`; a sliced run needs "
                f"`python -m cut3r_data.merge {self.path}`.") from None

    def _file(self, rel: str) -> IO[bytes]:
        if os.getpid() != self._pid:  # forked into a loader worker: never share descriptors
            self._files.clear()
            self._pid = os.getpid()
        f = self._files.get(rel)
        if f is None:
            p = self._join(rel)
            if self._opener is not None:
                f = self._opener(p)
            else:
                f = open(p, "rb", buffering=0)
            self._files[rel] = f
            if len(self._files) > _MAX_OPEN_FILES:
                self._files.popitem(last=False)[1].close()
        else:
            self._files.move_to_end(rel)
        return f

    def read_member(self, row: int, suffix: str, *, check: bool = True) -> bytes | None:
        """Raw bytes of one member of index row ``row``, or None when the frame lacks it.

        Args:
            check: compare the bytes with the CRC32 the index stores (the default; ``False`` only
                for measuring its cost).

        Raises:
            CorruptMemberError: the bytes do not match the index's CRC32.
            OSError: the shard is shorter than the index says.
        """
        offsets, sizes, crcs = self._loc[suffix]
        off, size = int(offsets[row]), int(sizes[row])
        if off < 0:
            return None
        if self._fs is not None and self._opener is None:
            # One exact HTTP range / object-store ranged GET per member.
            data = self._fs.cat_file(self._join(self._shard[row]), start=off, end=off + size)
        else:
            f = self._file(self._shard[row])
            f.seek(off)
            data = f.read(size)
        if len(data) != size:
            raise OSError(f"{self._join(self._shard[row])}: short read at {off} ({len(data)} of "
                          f"{size} bytes); the shard is truncated: run `python -m "
                          f"cut3r_data.verify {self.path}`")
        if check:
            got = zlib.crc32(data)
            if got != int(crcs[row]):
                raise CorruptMemberError(self._join(self._shard[row]), self._key[row], suffix,
                                         int(crcs[row]), got)
        return data

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()

    # -- public API ---------------------------------------------------------------------------
    def scene_ids(self) -> list[str]:
        """Scene handles (``split/scene_id[/subsequence]``) in stored order."""
        return list(self._scene_rows)

    def scene(self, scene_id: str) -> SceneMeta:
        return self._scene_meta[self._check(scene_id)]

    def _check(self, scene_id: str) -> str:
        if scene_id not in self._scene_rows:
            raise KeyError(f"{self.path} has no scene {scene_id!r} (see scene_ids())")
        return scene_id

    def num_frames(self, scene_id: str) -> int:
        return self._scene_rows[self._check(scene_id)][1]

    def row_of(self, scene_id: str, i: int) -> int:
        first, n = self._scene_rows[self._check(scene_id)]
        if not 0 <= i < n:
            raise IndexError(f"scene {scene_id!r} has {n} frames, asked for {i}")
        return first + i

    def read_frame(self, scene_id: str, i: int,
                   members: Sequence[str] = DEFAULT_MEMBERS, *, check: bool = True,
                   depth_float16: bool = False, rgb_reduce: int = 1) -> DatasetFrame:
        """Decode frame ``i`` (0-based position) of a scene.

        Args:
            scene_id: a handle from :meth:`scene_ids`.
            i: position of the frame in the scene.
            members: which members to read; ``rgb.jpg`` is always read. Leave depth out for
                pose-only use.
            check: verify every member against the index's CRC32 (default).
            depth_float16: return ``depth_m`` as the stored float16 array (read-only, no copy)
                instead of a float32 copy; the training loader converts only the pixels it keeps.
            rgb_reduce: decode ``rgb`` at 1/rgb_reduce (2, 4, 8; libjpeg DCT scaling, see
                :func:`cut3r_data.store.schema.decode_rgb`) while depth, masks and ``K`` stay at the
                stored size: for :func:`cut3r_data.sampling.views.crop_resize` with ``rgb_scale``.

        Returns:
            The frame; ``depth_m`` is None for camera-only scenes (or when not requested).

        Raises:
            CorruptMemberError: a member's bytes do not match the index (names shard, key, member).
        """
        row = self.row_of(scene_id, i)
        want = ["rgb.jpg", *[m for m in members if m != "rgb.jpg"]]
        data = {m: self.read_member(row, m, check=check) for m in want}
        masks = {}
        for attr, m in (("sky_mask", "sky.png"), ("dynamic_mask", "dynamic.png"),
                        ("valid_mask", "valid.png")):
            if data.get(m) is not None:
                masks[attr] = schema.decode_member(m, data[m])
        depth = data.get(schema.DEPTH_MEMBER)
        ts = float(self._timestamp[row])
        return DatasetFrame(
            rgb=schema.decode_rgb(data["rgb.jpg"], rgb_reduce),
            depth_m=None if depth is None else (schema.decode_depth(depth) if depth_float16
                                                else schema.decode_member(schema.DEPTH_MEMBER, depth)),
            K=self._K[row].copy(),
            cam_to_world=self._T[row].copy(),
            frame_index=int(self._frame_index[row]),
            timestamp=None if np.isnan(ts) else ts,
            source=self._source[row],
            scene=self._scene_meta[scene_id],
            position=i,
            **masks,
        )

    def frame_geometry(self, scene_id: str, i: int) -> tuple[np.ndarray, tuple[int, int]]:
        """``(K, (width, height))`` of frame ``i`` from the index, without reading the frame."""
        row = self.row_of(scene_id, i)
        return self._K[row].copy(), (int(self._wh[row, 0]), int(self._wh[row, 1]))

    def scene_record(self, scene_id: str) -> dict[str, Any]:
        """The scenes-table row of a scene (flags, validation, covisibility lists)."""
        first, _ = self._scene_rows[self._check(scene_id)]
        idx = self._scene_pos[scene_id]
        return {k: v[0] for k, v in self.scenes.slice(idx, 1).to_pydict().items()} | {"first_row": first}

    def __enter__(self) -> ProcessedDataset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ProcessedDataset({self.path!r}, scenes={len(self._scene_rows)}, frames={self.index.num_rows})"


def open_processed(path: str | os.PathLike[str], *,
                   opener: Callable[[str], IO[bytes]] | None = None) -> ProcessedDataset:
    """Open ``<root>/<slug>`` (local path or fsspec URL) for random access.

    Raises:
        DatasetNotReadyError: when the folder has no index (preprocessing unfinished).
        SchemaError: when it was written with another schema version.
    """
    if not _is_url(str(path)) and not Path(str(path).removeprefix("file://")).is_dir():
        raise DatasetNotReadyError(f"{path} is not a directory")
    return ProcessedDataset(str(path).removeprefix("file://"), opener=opener)
