"""Curriculum sequences for training: one dataset class, one batch sampler, one resumable loader.

* :class:`SequenceDataset` turns a key ``(source, unit, resolution index, views, seed)`` into a
  list of view dicts (the keys of the release's ``base_multiview_dataset.py`` ``__getitem__``) read through the index's random access: a video run, an overlap
  walk or a single-view stack, chosen by the per-dataset :data:`~cut3r_data.registry.SAMPLING` table.
  A frame that fails to read or decode is counted, logged once and replaced by a resample; a flood
  of failures raises with the list of bad items.
* :class:`CurriculumBatchSampler` implements CUT3R's epoch semantics (``N @ dataset``: a
  permutation of each dataset repeated and truncated to N, as the release's ``easy_dataset.py`` does), a global shuffle, and per
  step one (resolution, view count) drawn from (seed, epoch, step) alone, so every rank agrees on
  it (as the release's ``batched_sampler.py``: the first half of the resolution list weighs twice). Every rank gets the same
  number of batches (drop-last over the global batch), ranks and workers see disjoint samples, and
  the sample seeds derive from (seed, epoch, position), so results do not depend on worker count.
* :class:`SequenceLoader` wraps a standard ``torch.utils.data.DataLoader``, finishes each lean
  batch on the training device (:mod:`cut3r_data.sampling.finish`) and counts the batches it hands out, so
  ``state_dict()`` resumes at exactly the next unseen batch.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from cut3r_data import imageio, signals
from cut3r_data.store import schema

from cut3r_data.sampling import views
from cut3r_data.sampling.finish import finish_views
from cut3r_data.store.reader import CorruptMemberError, ProcessedDataset, open_processed
from cut3r_data.registry import SamplingSpec, get_sampling, posed_variant
from cut3r_data.sampling.sequence import (SequencePlan, input_modes, min_frames, overlap_positions,
                                          single_view_units, video_positions)

logger = logging.getLogger(__name__)

__all__ = ["Source", "SequenceDataset", "CurriculumBatchSampler", "SequenceLoader", "resolution_weights",
           "LoaderFailureError", "build_loader", "tune_allocator"]

#: Exceptions that mark a frame as unreadable (it is resampled, counted and logged once); a
#: member failing its index checksum (:class:`~cut3r_data.store.reader.CorruptMemberError`) is one.
READ_ERRORS: tuple[type[BaseException], ...] = (OSError, ValueError, KeyError, schema.SchemaError,
                                                CorruptMemberError)
_PARENT = {"pid": None}


def tune_allocator() -> bool:
    """Keep freed image-sized buffers in the heap instead of returning them to the OS (glibc).

    Every frame decodes and resizes a few MB of arrays; with glibc's defaults each large buffer is
    a fresh ``mmap`` whose pages fault in on first touch. Raising the mmap and trim thresholds
    makes them reuse heap memory: measured with ``python -m bench.loader`` (the benchmark calls
    this too, for every candidate), about 10-20 % more frames/s per worker. Loader workers call it
    at start, and :class:`SequenceLoader` in its own process wherever that process builds or
    completes views itself (``num_workers=0``, or ``finish_views`` on the CPU): a CPU-completed
    512x384 batch allocates ~9.4 MB of float32 outputs per view, and with glibc's defaults every
    page of it faults in anew on each batch (``python -m bench.allocator``). A no-op (returns
    False) on non-glibc systems. Both thresholds are set together: setting the mmap threshold
    alone switches off glibc's dynamic thresholds and leaves the trim threshold at 128 KiB, which
    makes things worse.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
    ok = mallopt(M_MMAP_THRESHOLD, 1 << 30) == 1
    ok = mallopt(M_TRIM_THRESHOLD, 1 << 30) == 1 and ok
    ok = mallopt(M_TOP_PAD, 64 << 20) == 1 and ok
    return ok


def _worker_init(_: int) -> None:
    # The training process decides what SIGTERM / Ctrl-C mean (it checkpoints, then stops the
    # workers); a worker that dies with the process group's SIGTERM would crash the DataLoader.
    signals.die_with_parent(_PARENT["pid"])
    signals.ignore_stop_signals()
    tune_allocator()
    imageio.limit_threads(1)


class LoaderFailureError(RuntimeError):
    """Too many frames failed to load: the data is broken, not one file (message lists them)."""


@dataclass(frozen=True)
class Source:
    """One dataset of a mix: its processed folder and its samples per epoch.

    ``exclude_scenes``: scene handles (``split/scene_id[/subsequence]``) the sampler never draws
    (held-out validation scenes, :mod:`cut3r_train.validate`).
    """

    slug: str
    path: str
    samples_per_epoch: int
    exclude_scenes: tuple[str, ...] = ()


@dataclass(frozen=True)
class _Scene:
    uid: str
    subsequence: str
    n: int
    is_metric: bool
    is_dynamic: bool
    camera_only: bool
    single_view: bool
    covis: tuple[tuple[int, ...], tuple[int, ...], tuple[float, ...]]


def resolution_weights(n: int) -> np.ndarray:
    """Probabilities of the resolution list: the first half weighs twice (the release's ``batched_sampler.py``)."""
    w = np.ones(n)
    if n > 1:
        w[: n // 2] = 2.0
    return w / w.sum()


class SequenceDataset(Dataset):
    """Map-style dataset over sampler keys (see the module docstring).

    Reads only :attr:`MEMBERS` of each frame: sky comes from the depth marker, so ``sky.png`` is
    not needed, and ``valid.png`` is not used by training.

    Args:
        sources: the datasets of the mix.
        resolutions: list of (W, H) targets; the sampler picks an index into it per step.
        num_views: the largest view count a batch may ask for (sets the minimum scene length).
        allow_repeat: short scenes may repeat frames (``docs/sampling.md``).
        aug_crop: random zoom range in pixels (the release's ``_crop_resize_if_necessary``).
        raymap_convention: ``"release"`` (what the released checkpoints saw, bug 1) or ``"correct"``.
        max_failure_rate: above this fraction of failed reads (after 200 reads in a worker), or
            after 20 failures in a row, loading stops with :class:`LoaderFailureError`.
        lean: workers return uint8 images and jitter parameters; pointmaps, ray maps and the
            jittered float image are built batched on the training device by
            :func:`cut3r_data.sampling.finish.finish_views` (:class:`SequenceLoader` does it). False builds
            complete views in the worker (same values; slower per worker).
        reduced_decode: decode the JPEG at 1/2, 1/4 or 1/8 with libjpeg's DCT scaling where the
            target is that much smaller than the stored frame for every zoom
            (:func:`cut3r_data.sampling.views.reduced_decode_scale`; ``docs/sampling.md`` D17).
            Only the image changes (by under a grey level on average); False decodes in full.

    The dataset's depth rules (:class:`cut3r_data.registry.SamplingSpec` ``sky_min``,
    ``depth_max``, ``far_percentile``, background masking) are applied to the cropped depth
    (:class:`cut3r_data.sampling.views.DepthRules`), with the percentile taken on the whole stored
    frame by a float16 count sort: the same depth as applying them to the full frame first, at a
    fraction of the cost.
    """

    MEMBERS = ("rgb.jpg", schema.DEPTH_MEMBER, "dynamic.png")

    def __init__(self, sources: Sequence[Source], *, resolutions: Sequence[tuple[int, int]],
                 num_views: int, allow_repeat: bool = False, aug_crop: int = 16,
                 raymap_convention: str = "release", color_jitter: bool = True,
                 max_failure_rate: float = 0.05, lean: bool = True, reduced_decode: bool = True) -> None:
        if raymap_convention not in ("release", "correct"):
            raise ValueError(f"raymap_convention must be 'release' or 'correct', got {raymap_convention!r}")
        if num_views < 1 or not resolutions:
            raise ValueError("need num_views >= 1 and at least one resolution")
        self.sources = list(sources)
        self.resolutions = [tuple(int(x) for x in r) for r in resolutions]
        self.num_views = num_views
        self.allow_repeat = allow_repeat
        self.aug_crop = aug_crop
        self.raymap_convention = raymap_convention
        self.color_jitter = color_jitter
        self.max_failure_rate = max_failure_rate
        self.lean = lean
        self.reduced_decode = reduced_decode
        self._ds: list[ProcessedDataset] = [open_processed(s.path) for s in self.sources]
        self.specs: list[SamplingSpec] = [self._spec_for(s, ds) for s, ds in zip(self.sources, self._ds)]
        self._scenes: list[list[_Scene]] = []
        self._units: list[np.ndarray] = []  # per source: (N, 2) int64 (scene, position)
        for k, ds in enumerate(self._ds):
            scenes, units = [], []
            cut = 1 if self.specs[k].mode == "single_view" else min_frames(num_views, allow_repeat)
            excluded = frozenset(self.sources[k].exclude_scenes)
            for si, r in enumerate(ds.scenes.to_pylist()):
                sc = _Scene(r["scene"], r["subsequence"], r["num_frames"], r["is_metric"], r["is_dynamic"],
                            r["camera_only"], r["single_view"],
                            (tuple(r["covis_i"]), tuple(r["covis_j"]), tuple(r["covis_score"])))
                scenes.append(sc)
                if sc.n >= cut and sc.uid not in excluded:
                    last = sc.n if self.specs[k].mode != "video" else sc.n - cut + 1
                    units.append(np.stack([np.full(last, si), np.arange(last)], 1))
            if not units:
                raise ValueError(f"{self.sources[k].path}: no scene has the {cut} frames needed for "
                                 f"{num_views} views (allow_repeat={allow_repeat})")
            self._scenes.append(scenes)
            self._units.append(np.concatenate(units).astype(np.int64))
        self._fetched = 0
        self._failed = 0
        self._in_a_row = 0
        self._bad: dict[str, str] = {}

    @staticmethod
    def _spec_for(source: Source, ds: ProcessedDataset) -> SamplingSpec:
        """The registry's sampling of ``source``; a single-view source whose scenes all carry real
        poses (preprocessed with ``--poses``) is sampled as videos (:func:`registry.posed_variant`)."""
        spec = get_sampling(source.slug)
        if spec.mode != "single_view":
            return spec
        flags = set(ds.scenes.column("single_view").to_pylist())
        if flags == {False}:
            return posed_variant(spec)
        if len(flags) > 1:
            raise ValueError(f"{source.path}: mixes single-view scenes and posed scenes (--poses); preprocess "
                             f"the two variants into separate roots and name each in its own manifest")
        return spec

    def source_sizes(self) -> list[int]:
        """Number of sampling units (start frames / frames) per source."""
        return [len(u) for u in self._units]

    def __len__(self) -> int:
        return sum(self.source_sizes())

    # -- one sample -----------------------------------------------------------------------------
    def __getitem__(self, key: tuple[int, int, int, int, int]) -> list[dict[str, Any]]:
        src, unit, res_idx, n_views, seed = (int(x) for x in key)
        rng = np.random.default_rng(seed)
        resampled = 0
        while True:
            self._fetched += 1
            try:
                out = self._build(src, unit, self.resolutions[res_idx], n_views, rng)
                self._in_a_row = 0
                for v in out:
                    v["resampled"] = resampled
                return out
            except READ_ERRORS as exc:
                self._record_failure(src, unit, exc)
                resampled += 1
                unit = int(rng.integers(len(self._units[src])))

    def _record_failure(self, src: int, unit: int, exc: BaseException) -> None:
        self._failed += 1
        self._in_a_row += 1
        si, pos = self._units[src][unit]
        # The frame that failed (scene, position, member) when the read says; else the sample start.
        where = getattr(exc, "cut3r_where", None) or \
            f"{self.sources[src].slug}:{self._scenes[src][si].uid}@{pos} (sample start)"
        if where not in self._bad:
            self._bad[where] = f"{type(exc).__name__}: {exc}"
            logger.warning("unreadable sample %s (%s); resampling", where, self._bad[where])
        flood = self._fetched >= 200 and self._failed > self.max_failure_rate * self._fetched
        if flood or self._in_a_row >= 20:
            items = "\n  ".join(f"{k}: {v}" for k, v in list(self._bad.items())[:50])
            raise LoaderFailureError(
                f"{self._failed} of {self._fetched} reads failed ({self._in_a_row} in a row); run "
                f"`python -m cut3r_data.verify` on the datasets. Bad items:\n  {items}")

    def _plan(self, src: int, sc: _Scene, pos: int, n: int, rng: np.random.Generator) -> SequencePlan:
        spec = self.specs[src]
        want_overlap = spec.mode == "overlap" or (spec.overlap_prob > 0 and rng.random() < spec.overlap_prob)
        if want_overlap and sc.covis[0]:
            plan = overlap_positions(sc.n, pos, n, *sc.covis, rng, spec=spec, allow_repeat=self.allow_repeat)
            if plan is not None:
                return plan
        if spec.mode == "overlap":
            # No usable overlap around this reference: take its nearest frames in storage order.
            start = max(0, min(pos, sc.n - n))
            if sc.n >= n:
                return SequencePlan(tuple(range(start, start + n)), False)
        mi = dict(spec.interval_by_subsequence).get(sc.subsequence)
        start = min(pos, max(0, sc.n - 1))
        return video_positions(sc.n, start, n, spec, rng, allow_repeat=self.allow_repeat,
                               force_video=sc.is_dynamic, max_interval=mi)

    @staticmethod
    def _depth_rules(spec: SamplingSpec, depth16: np.ndarray | None, has_foreground: bool,
                     bg_drop: bool) -> views.DepthRules | None:
        """The per-pixel depth rules of one frame, applied by ``make_view`` after the crop (see
        :class:`cut3r_data.sampling.views.DepthRules`); the far percentile is taken here, on the
        whole stored frame."""
        if depth16 is None:
            return None
        if spec.sky_min is None and spec.depth_max is None and spec.far_percentile is None and not bg_drop:
            return None
        far = None
        if spec.far_percentile is not None:
            far = views.far_threshold(depth16, spec.far_percentile, sky_min=spec.sky_min,
                                      depth_max=spec.depth_max)
        return views.DepthRules(spec.sky_min, spec.depth_max, far, bool(bg_drop and has_foreground))

    def _build(self, src: int, unit: int, resolution: tuple[int, int], n: int,
               rng: np.random.Generator) -> list[dict[str, Any]]:
        spec = self.specs[src]
        ds = self._ds[src]
        scenes = self._scenes[src]
        si, pos = (int(x) for x in self._units[src][unit])
        if spec.mode == "single_view":
            # n distinct images (repeats only if the dataset has fewer than n), see single_view_units.
            picks = [tuple(int(x) for x in self._units[src][o])
                     for o in single_view_units(len(self._units[src]), unit, n, rng)]
            is_video = False
        else:
            plan = self._plan(src, scenes[si], pos, n, rng)
            picks = [(si, p) for p in plan.positions]
            is_video = plan.is_video
        bg_drop = spec.bg_mask_prob > 0 and rng.random() < spec.bg_mask_prob
        jitter = views.draw_jitter(rng) if self.color_jitter else None
        first = scenes[picks[0][0]]
        img_mask, ray_mask = input_modes(n, spec, first.is_metric and not first.single_view, rng)
        out: list[dict[str, Any]] = []
        ref_pose = None
        # Read and crop one frame at a time: only one full-size frame is alive at once, so the
        # working set stays in cache (reading all views first was ~2x slower per frame at 16 views).
        for v, (s, p) in enumerate(picks):
            sc = scenes[s]
            try:
                scale = 1
                if self.reduced_decode and not sc.camera_only:
                    K, wh = ds.frame_geometry(sc.uid, p)
                    scale = views.reduced_decode_scale(wh, K, resolution, aug_crop=self.aug_crop)
                f = ds.read_frame(sc.uid, p, members=self.MEMBERS[:1] if sc.camera_only else self.MEMBERS,
                                  depth_float16=True, rgb_reduce=scale)
            except READ_ERRORS as exc:
                member = getattr(exc, "member", None)
                exc.cut3r_where = (f"{self.sources[src].slug}:{sc.uid} position {p}"
                                   + (f" member {member}" if member else ""))
                raise
            rules = self._depth_rules(spec, f.depth_m, f.dynamic_mask is not None, bg_drop)
            view = views.make_view(
                f, resolution, rng, ref_cam_to_world=ref_pose, jitter=jitter,
                img_mask=bool(img_mask[v]), ray_mask=bool(ray_mask[v]), reset=bool(sc.single_view),
                raymap_convention=self.raymap_convention, aug_crop=self.aug_crop,
                dataset=self.sources[src].slug, label=sc.uid, instance=str(f.frame_index),
                quantile=spec.quantile, is_video=is_video, lean=self.lean, depth_rules=rules,
                rgb_scale=scale)
            if ref_pose is None:
                ref_pose = view["ref_cam_to_world"]  # float64 world pose of view 0
            out.append(view)
        return out

    def failure_stats(self) -> dict[str, Any]:
        """Failures seen in this process (each DataLoader worker has its own)."""
        return {"fetched": self._fetched, "failed": self._failed, "bad": dict(self._bad)}


class CurriculumBatchSampler:
    """Batches of sampler keys with CUT3R's epoch semantics, safe under DDP (module docstring).

    Args:
        source_sizes: sampling units per source (``SequenceDataset.source_sizes()``).
        samples_per_epoch: the ``N @ dataset`` count per source.
        batch_size: per-rank batch size.
        num_views, min_views: view count range; ``min_views == num_views`` for fixed-length stages.
        n_resolutions: length of the resolution list.
        world_size, rank: the DDP layout; every rank builds the same global order.
        seed: base seed.
    """

    def __init__(self, source_sizes: Sequence[int], samples_per_epoch: Sequence[int], *, batch_size: int,
                 num_views: int, min_views: int | None = None, n_resolutions: int = 1,
                 world_size: int = 1, rank: int = 0, seed: int = 0) -> None:
        if len(source_sizes) != len(samples_per_epoch) or not source_sizes:
            raise ValueError("source_sizes and samples_per_epoch must be non-empty and of equal length")
        if min(source_sizes) < 1 or min(samples_per_epoch) < 0:
            raise ValueError(f"bad sizes {source_sizes} / samples {samples_per_epoch}")
        min_views = num_views if min_views is None else min_views
        if not 1 <= min_views <= num_views:
            raise ValueError(f"need 1 <= min_views ({min_views}) <= num_views ({num_views})")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.sizes = [int(x) for x in source_sizes]
        self.samples = [int(x) for x in samples_per_epoch]
        self.batch_size, self.num_views, self.min_views = batch_size, num_views, min_views
        self.n_resolutions, self.world_size, self.rank, self.seed = n_resolutions, world_size, rank, seed
        self.epoch = 0
        self.start_step = 0
        if len(self) == 0:
            raise ValueError(f"an epoch of {sum(self.samples)} samples gives no batch of "
                             f"{batch_size} x {world_size} ranks")

    def __len__(self) -> int:
        return sum(self.samples) // (self.batch_size * self.world_size)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        self.start_step = 0

    def _epoch_items(self) -> np.ndarray:
        parts = []
        for k, (size, n) in enumerate(zip(self.sizes, self.samples)):
            perm = np.random.default_rng([self.seed, self.epoch, k, 777]).permutation(size)
            idx = np.resize(perm, n)  # repeated, then truncated (the release's easy_dataset.py)
            parts.append(np.stack([np.full(n, k), idx], 1))
        items = np.concatenate(parts)
        return items[np.random.default_rng([self.seed, self.epoch, 788]).permutation(len(items))]

    def step_shape(self, step: int) -> tuple[int, int]:
        """(resolution index, view count) of global step ``step``: identical on every rank."""
        rng = np.random.default_rng([self.seed, self.epoch, step, 999])
        res = int(rng.choice(self.n_resolutions, p=resolution_weights(self.n_resolutions)))
        return res, int(rng.integers(self.min_views, self.num_views + 1))

    def __iter__(self) -> Iterator[list[tuple[int, int, int, int, int]]]:
        items = self._epoch_items()
        gb = self.batch_size * self.world_size
        for step in range(self.start_step, len(self)):
            res, nv = self.step_shape(step)
            lo = step * gb + self.rank * self.batch_size
            batch = []
            for pos in range(lo, lo + self.batch_size):
                k, unit = items[pos]
                seed = int(np.random.SeedSequence([self.seed, self.epoch, pos]).generate_state(1)[0])
                batch.append((int(k), int(unit), res, nv, seed))
            yield batch

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "step": self.start_step}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch, self.start_step = int(state["epoch"]), int(state["step"])


class SequenceLoader:
    """A DataLoader over :class:`SequenceDataset` that resumes at the exact next batch.

    Iterating yields the batches of the current epoch from the saved step on; ``state_dict()``
    records (epoch, batches handed out), so a loader restored from it continues with precisely
    the batch an uninterrupted run would have yielded next.

    ``tune_main_allocator``: where this process does per-pixel work itself (``num_workers=0``, or
    ``device`` None / CPU, so that :func:`~cut3r_data.sampling.finish.finish_views` completes on
    the CPU), iterating calls :func:`tune_allocator` here too, as every worker does; False leaves
    this process's allocator as it is (freed memory then goes back to the OS sooner).
    """

    def __init__(self, dataset: SequenceDataset, sampler: CurriculumBatchSampler, *, num_workers: int = 0,
                 pin_memory: bool = False, prefetch_factor: int | None = None,
                 device: torch.device | str | None = None, tune_main_allocator: bool = True) -> None:
        self.dataset, self.sampler, self.device = dataset, sampler, device
        self.tune_main_allocator = tune_main_allocator
        self.num_workers, self.pin_memory, self.prefetch_factor = num_workers, pin_memory, prefetch_factor
        self.epoch = sampler.epoch
        self.step = sampler.start_step
        self.resampled = 0

    def __len__(self) -> int:
        return len(self.sampler)

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.step = int(epoch), 0

    def __iter__(self) -> Iterator[list[dict[str, Any]]]:
        self.sampler.load_state_dict({"epoch": self.epoch, "step": self.step})
        kw: dict[str, Any] = {}
        if self.num_workers > 0 and self.prefetch_factor is not None:
            kw["prefetch_factor"] = self.prefetch_factor
        _PARENT["pid"] = os.getpid()
        if self.tune_main_allocator and self.does_pixel_work_here():
            tune_allocator()
        dl = DataLoader(self.dataset, batch_sampler=self.sampler, num_workers=self.num_workers,
                        collate_fn=views.collate_views, pin_memory=self.pin_memory,
                        persistent_workers=False, worker_init_fn=_worker_init if self.num_workers else None,
                        **kw)
        for batch in dl:
            self.step += 1
            self.resampled += int(torch.as_tensor(batch[0]["resampled"]).sum())
            yield finish_views(batch, self.device, raymap_convention=self.dataset.raymap_convention)

    def does_pixel_work_here(self) -> bool:
        """Whether this process builds views (no workers) or completes them on the CPU."""
        return self.num_workers == 0 or self.device is None or torch.device(self.device).type == "cpu"

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "step": self.step, "resampled": self.resampled}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch, self.step = int(state["epoch"]), int(state["step"])
        self.resampled = int(state.get("resampled", 0))


def build_loader(sources: Sequence[Source], *, resolutions: Sequence[tuple[int, int]], num_views: int,
                 min_views: int | None = None, batch_size: int, allow_repeat: bool = False,
                 world_size: int = 1, rank: int = 0, seed: int = 0, num_workers: int = 0,
                 device: torch.device | str | None = None, tune_main_allocator: bool = True,
                 **dataset_kw: Any) -> SequenceLoader:
    """The loader of one rank for a mix of sources (the trainer's entry point); ``dataset_kw`` go
    to :class:`SequenceDataset`, ``tune_main_allocator`` to :class:`SequenceLoader`."""
    ds = SequenceDataset(sources, resolutions=resolutions, num_views=num_views, allow_repeat=allow_repeat,
                         **dataset_kw)
    sampler = CurriculumBatchSampler(ds.source_sizes(), [s.samples_per_epoch for s in sources],
                                     batch_size=batch_size, num_views=num_views, min_views=min_views,
                                     n_resolutions=len(resolutions), world_size=world_size, rank=rank,
                                     seed=seed)
    return SequenceLoader(ds, sampler, num_workers=num_workers, pin_memory=torch.cuda.is_available(),
                          device=device, tune_main_allocator=tune_main_allocator)
