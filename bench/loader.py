"""Training-loader throughput per worker process, printed as JSON.

    python -m bench.loader [--data-root ROOT --slug SLUG] [--data-root-512 ROOT512]
                           [--data-root-320 ROOT320] [--seconds 3]
                           [--rounds 3] [--finish-device cpu|cuda]

Everything runs in one process on one thread (a DataLoader worker does exactly this work), for
224x224 with 4 views and 512x384 with 16 views, on the same sequences (the loader's own draws,
replayed), in ``--rounds`` interleaved rounds; each candidate reports views/s as min / median / max
over the rounds and its ratio to the release-style loader *within each round* (min / median / max).

Candidates (one function each, ``_cand_*``):

* ``release``: the per-file release-style loader of :mod:`bench._baseline` on a per-file copy of the
  same frames (PNG + float32 ``.npy`` + ``.npz``): complete views (image, depth, pointmap, masks,
  ray map, jitter), with the dataset's depth rules (``cut3r_data.registry.get_sampling``) as the
  release's per-dataset loaders apply them (``release_without_depth_rules``: the same without them,
  as this benchmark's baseline was before).
* ``lean``: ``SequenceDataset.__getitem__`` on the shards with ``lean=True`` (decode + crop; jitter,
  pointmaps and ray maps are left to :func:`cut3r_data.sampling.finish.finish_views` on the
  training device).
* ``lean_plus_finish``: ``lean`` then ``collate_views`` + ``finish_views`` on ``--finish-device``:
  what a CPU-only run costs per view, comparable with ``release`` and ``complete``.
* ``complete``: ``SequenceDataset`` with ``lean=False`` (complete views in the worker).
* ``decode_only``: reading and decoding the same members of the same frames (the ceiling).
* ``finish_cpu_stages_ms_per_view``: the CPU completion's stages (jitter, model image, pointmap
  and masks, ray map) timed apart on the same views: where ``finish`` spends its time.
* ``finish``: ``finish_views`` alone on one collated lean sample (``ms_per_view``), on
  ``--finish-device`` (CUDA time includes the host-to-device copy and a synchronise);
  ``finish_view_by_view`` the same views completed with one ``complete_arrays`` call per view
  position, as ``finish_views`` did before it concatenated them (timed in the same rounds).
* ``finish_torch_ops``: how many torch operations (views excepted; on a GPU each is at least one
  kernel launch) the torch backend dispatches for that sample, batched and view by view, counted
  on CPU tensors with a ``TorchDispatchMode``.
* ``lean_full_decode`` / ``complete_full_decode``: the stored-resolution lever, measured: where the
  target plus the largest aug_crop zoom is at most half the stored size (224x224 from 640x480), the
  loader decodes the JPEG at 1/2 (1/4, 1/8) with libjpeg-turbo's DCT scaling
  (``views.reduced_decode_scale``); these two candidates are the same loader with
  ``reduced_decode=False`` (full decode), so ``reduced_jpeg_gain`` is the lever's gain.
* ``lean_stored_320`` / ``complete_stored_320``: likewise with ``--max-side 320``
  (``--data-root-320``), at 224x224 only: storing at a low-resolution stage's size.
* ``lean_stored_512`` / ``complete_stored_512``: the same sampling on a copy preprocessed with
  ``--max-side 512`` (``--data-root-512``; made automatically for the rendered default data).

Bytes read per view: through a counting opener (ours) or the per-file sizes (release).
Without ``--data-root`` it renders 4 synthetic 640x480 scenes of 40 frames into a temporary folder.

``--crc-cost`` measures only what the index-CRC32 check of every member read costs: ``read_frame``
of the loader's members with and without the check, in interleaved rounds (see :func:`crc_cost`).
``--sampler`` measures only the sampler's cost per sequence (:mod:`bench.sampler`).
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench import _baseline
from cut3r_data import imageio, open_processed
from cut3r_data.registry import get_sampling
from cut3r_data.sampling import views
from cut3r_data.sampling.finish import finish_views
from cut3r_data.sampling.loader import SequenceDataset, Source, tune_allocator
from preprocess.runner import run

CONFIGS = {"224x224_4views": ((224, 224), 4), "512x384_16views": ((512, 384), 16)}
AUG_CROP = 16
#: Issue targets checked in the output (ratios to ``release`` within a round; finish in ms/view).
TARGETS = {"224x224_4views": {"complete": 6.0, "lean": 10.0},
           "512x384_16views": {"complete": 5.0, "lean": 10.0, "finish_ms_per_view_cpu": 5.0}}

Fn = Callable[[int], Any]


class _Counting(io.RawIOBase):
    """An unbuffered file that counts the bytes it returns."""

    def __init__(self, path: str, counter: dict) -> None:
        self._f, self._c = open(path, "rb", buffering=0), counter

    def seek(self, off: int, whence: int = 0) -> int:
        return self._f.seek(off, whence)

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self._c["bytes"] += len(data)
        return data

    def close(self) -> None:
        self._f.close()


def _timed(fn: Fn, seconds: float) -> float:
    """Calls per second of ``fn(k)`` over at least ``seconds`` (after one warm-up call)."""
    fn(0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n < 2:
        fn(n + 1)
        n += 1
    return n / (time.perf_counter() - t0)


def _spread(vals: list[float], digits: int = 2) -> dict[str, float]:
    return {"min": round(min(vals), digits), "median": round(float(np.median(vals)), digits),
            "max": round(max(vals), digits)}


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        import torch

        torch.cuda.synchronize()


# ------------------------------------------------------------------------------ candidates


def _cand_release(pf_root: Path, plans: list, res: tuple[int, int], slug: str) -> Fn:
    rng = np.random.default_rng(0)
    try:
        sp = get_sampling(slug)
        rules = {"sky_min": sp.sky_min, "depth_max": sp.depth_max, "far_percentile": sp.far_percentile}
    except KeyError:  # "" or an unknown slug: no depth rules
        rules = {}

    def fn(k: int) -> None:
        plan = plans[k % len(plans)]
        _baseline.release_style_views(pf_root, plan[0][0], [p for _, p in plan], res, rng, "png", "npy",
                                      **rules)
    return fn


def _cand_dataset(dset: SequenceDataset, keys: list) -> Fn:
    return lambda k: dset[keys[k % len(keys)]]


def _cand_lean_plus_finish(dset: SequenceDataset, keys: list, device: str) -> Fn:
    def fn(k: int) -> None:
        finish_views(views.collate_views([dset[keys[k % len(keys)]]]), device)
        _sync(device)
    return fn


def _cand_decode(processed, plans: list) -> Fn:
    def fn(k: int) -> None:
        for u, p in plans[k % len(plans)]:
            processed.read_frame(u, p, members=SequenceDataset.MEMBERS)
    return fn


def _cand_finish(batch: list, device: str, finish: Callable[[list, str], Any] = finish_views) -> Fn:
    def fn(k: int) -> None:
        finish(batch, device)
        _sync(device)
    return fn


def finish_view_by_view(batch: list, device: str | None, backend: str = "auto") -> list[dict]:
    """``finish_views`` with one ``complete_arrays`` call per view position (a call capped at one
    position's images): the reference the batched call is measured against; same outputs."""
    return finish_views(batch, device, backend=backend, max_images_per_call=batch[0]["img_u8"].shape[0])


def torch_op_counts(batch: list) -> dict[str, int]:
    """Torch operations (view ops excepted) that the torch backend dispatches to complete
    ``batch`` (CPU tensors): in one ``finish_views`` call and view by view."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class _Count(TorchDispatchMode):
        def __init__(self) -> None:
            super().__init__()
            self.n = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.n += not func.is_view
            return func(*args, **(kwargs or {}))

    counts = {}
    for name, fn in (("batched", lambda: finish_views(batch, backend="torch")),
                     ("view_by_view", lambda: finish_view_by_view(batch, None, backend="torch"))):
        with _Count() as c:
            fn()
        counts[name] = c.n
    return counts


def finish_parts(batch: list, rounds: int, seconds: float) -> dict[str, dict[str, float]]:
    """Where the CPU completion's time goes: ms per view of each stage of
    :func:`cut3r_data.sampling.finish.complete_numpy` (jitter, model image, pointmap + masks, ray
    map) on the views of one collated lean sample, min / median / max over interleaved rounds."""
    from cut3r_data import kernels
    from cut3r_data.sampling.finish import _MODEL_LUT, _ray_frames_numpy

    vs = [{k: (t[0].numpy() if hasattr(t, "numpy") else t[0]) for k, t in v.items()
           if k in ("img_u8", "jitter_params", "jitter_order", "depthmap", "camera_intrinsics", "camera_pose")}
          for v in batch]
    H, W = vs[0]["depthmap"].shape
    prep = []
    for v in vs:
        j = views.Jitter(*v["jitter_params"].tolist(),
                         order=tuple(views.JITTER_OPS[k] for k in v["jitter_order"].tolist()))
        K = v["camera_intrinsics"]
        xn = (np.arange(W, dtype=np.float32) - K[0, 2]) / K[0, 0]
        yn = (np.arange(H, dtype=np.float32) - K[1, 2]) / K[1, 1]
        Tr, s = _ray_frames_numpy(v["camera_pose"][None], None, "release")
        prep.append((j, xn, yn, np.ascontiguousarray(v["camera_pose"][:3, :4], np.float32), Tr[0], s[0]))
    jit = [views.jitter_deferred(v["img_u8"], p[0]) for v, p in zip(vs, prep)]
    # Fresh output arrays per view, as finish_views allocates them: writing into reused, cache-hot
    # buffers would hide the memory traffic of the 9.4 MB a 512x384 view writes.
    stages = {
        "jitter": lambda i: views.jitter_deferred(vs[i]["img_u8"], prep[i][0]),
        "model_image": lambda i: kernels.lut_planes(np.ascontiguousarray(jit[i][0]), _MODEL_LUT if jit[i][1] is None
                                                    else _MODEL_LUT[jit[i][1]], np.empty((3, H, W), np.float32)),
        "pointmap_and_masks": lambda i: kernels.pointmap_rows(
            vs[i]["depthmap"], prep[i][1], prep[i][2], prep[i][3], np.empty((H, W, 3), np.float32),
            np.empty((H, W), np.bool_), np.empty((H, W), np.bool_)),
        "ray_map": lambda i: kernels.ray_map_rows(prep[i][1], prep[i][2], prep[i][4], prep[i][5],
                                                  np.empty((H, W, 6), np.float32)),
    }
    per: dict[str, list[float]] = {k: [] for k in stages}
    for _ in range(rounds):
        for name, fn in stages.items():
            per[name].append(1000.0 / (len(vs) * _timed(lambda k, fn=fn: [fn(i) for i in range(len(vs))],
                                                        seconds / (rounds * len(stages)))))
    return {k: _spread(v, 3) for k, v in per.items()}


# ------------------------------------------------------------------------------ driver


def _render_data(out: Path, max_side: int | None = None) -> None:
    argv = ["--out", str(out), "--num-scenes", "4", "--frames", "40", "--hw", "480", "640",
            "--workers", str(min(2, os.cpu_count() or 1)), "--no-progress"]
    if max_side:
        argv += ["--max-side", str(max_side)]
    with contextlib.redirect_stdout(io.StringIO()):
        if run("synthetic", argv):
            raise SystemExit("rendering the benchmark data failed")


def _per_file_copy(ds, out: Path) -> None:
    for uid in ds.scene_ids():
        _baseline.write_per_file(out, uid, (ds.read_frame(uid, i) for i in range(ds.num_frames(uid))),
                                 "png", "npy")


def bench_config(name: str, res: tuple[int, int], nv: int, *, slug: str, ds_dir: Path, stored: dict[str, Path],
                 pf_root: Path, processed, index: list, seconds: float, rounds: int,
                 device: str) -> dict[str, Any]:
    """All candidates of one (resolution, views) configuration; see the module docstring."""
    src = [Source(slug, str(ds_dir), 1)]
    dset = SequenceDataset(src, resolutions=[res], num_views=nv)
    counter = {"bytes": 0}
    dset._ds[0] = open_processed(ds_dir, opener=lambda p, c=counter: _Counting(p, c))
    units = dset.source_sizes()[0]
    draws = np.random.default_rng(0).integers(units, size=4000)
    keys = [(0, int(u), 0, nv, 1000 + k) for k, u in enumerate(draws)]
    used: list[list[tuple[str, int]]] = []

    def first(k: int) -> None:
        used.append([(v["label"], int(v["instance"])) for v in dset[keys[k]]])

    # First pass: the loader's own sequences through the counting opener (bytes read); every
    # later measurement replays exactly these sequences.
    _timed(first, min(2.0, seconds / 2))
    pos = {(r["scene"], r["frame_index"]): r["position"] for r in index}
    plans = [[(u, pos[(u, fi)]) for u, fi in s] for s in used]
    m = len(plans)
    keys = keys[:m]
    bytes_lean = counter["bytes"] / (m * nv)
    pf_bytes = float(np.mean([sum(f.stat().st_size for f in _baseline.per_file_paths(pf_root, u, q))
                              for s in plans[:50] for u, q in s]))

    timed = SequenceDataset(src, resolutions=[res], num_views=nv)
    full = SequenceDataset(src, resolutions=[res], num_views=nv, lean=False)
    fns: dict[str, Fn] = {
        "release": _cand_release(pf_root, plans, res, slug),
        "release_without_depth_rules": _cand_release(pf_root, plans, res, ""),
        "lean": _cand_dataset(timed, keys),
        "lean_plus_finish": _cand_lean_plus_finish(timed, keys, device),
        "complete": _cand_dataset(full, keys),
        "decode_only": _cand_decode(processed, plans),
        "finish": _cand_finish(views.collate_views([timed[keys[0]]]), device),
        "finish_view_by_view": _cand_finish(views.collate_views([timed[keys[0]]]), device, finish_view_by_view),
    }
    bytes_per_view = {"release": pf_bytes, "release_without_depth_rules": pf_bytes, "lean": bytes_lean,
                      "lean_plus_finish": bytes_lean,
                      "complete": bytes_lean, "decode_only": bytes_lean}
    stored_wh = (index[0]["width"], index[0]["height"])
    scale = views.reduced_decode_scale(stored_wh, np.asarray(index[0]["K"], np.float64).reshape(3, 3), res, aug_crop=AUG_CROP)
    if scale > 1:  # the reduced-decode lever is on by default: also measure the loader without it
        fns["lean_full_decode"] = _cand_dataset(
            SequenceDataset(src, resolutions=[res], num_views=nv, reduced_decode=False), keys)
        fns["complete_full_decode"] = _cand_dataset(
            SequenceDataset(src, resolutions=[res], num_views=nv, lean=False, reduced_decode=False), keys)
        bytes_per_view.update({"lean_full_decode": bytes_lean, "complete_full_decode": bytes_lean})
    for label, root_s in stored.items():  # the same sampling on copies stored smaller
        src5 = [Source(slug, str(root_s), 1)]
        fns[f"lean_stored_{label}"] = _cand_dataset(SequenceDataset(src5, resolutions=[res], num_views=nv), keys)
        fns[f"complete_stored_{label}"] = _cand_dataset(
            SequenceDataset(src5, resolutions=[res], num_views=nv, lean=False), keys)
        idx5 = open_processed(root_s).index.to_pylist()
        b5 = float(np.mean([sum(max(r[f"{c}_size"], 0) for c in ("rgb", "depth", "dynamic")) for r in idx5]))
        bytes_per_view.update({f"lean_stored_{label}": b5, f"complete_stored_{label}": b5})

    per_round: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):  # interleaved: drifting machine load hits every candidate alike
        for key, fn in fns.items():
            per_round[key].append(_timed(fn, seconds / rounds))
    out: dict[str, Any] = {"candidates": {}}
    rel = per_round["release"]
    for key, rates in per_round.items():
        if key.startswith("finish"):
            continue
        vps = [r * nv for r in rates]
        entry: dict[str, Any] = {"views_per_s": _spread(vps, 1), "vs_release": _spread(
            [a / b for a, b in zip(rates, rel)], 2)}
        if key in bytes_per_view:
            entry["bytes_read_per_view"] = int(bytes_per_view[key])
        out["candidates"][key] = entry
    def ratio(a: str, b: str) -> dict[str, float]:
        return _spread([x / y for x, y in zip(per_round[a], per_round[b])], 3)

    out["finish_cpu_stages_ms_per_view"] = finish_parts(views.collate_views([timed[keys[0]]]), rounds,
                                                        min(seconds, 3.0))
    out["finish_ms_per_view"] = {"device": device,
                                 **_spread([1000.0 / (r * nv) for r in per_round["finish"]], 2)}
    out["finish_view_by_view_ms_per_view"] = {
        "device": device, **_spread([1000.0 / (r * nv) for r in per_round["finish_view_by_view"]], 2)}
    out["finish_torch_ops"] = torch_op_counts(views.collate_views([timed[keys[0]]]))
    out["lean_vs_decode_only"] = ratio("lean", "decode_only")
    if scale > 1:
        out["reduced_decode_scale"] = scale
        out["reduced_jpeg_gain"] = {"lean": ratio("lean", "lean_full_decode"),
                                    "complete": ratio("complete", "complete_full_decode")}
    tg = TARGETS.get(name, {})
    checks = {}
    for cand in ("complete", "lean"):
        if cand in tg:
            worst = out["candidates"][cand]["vs_release"]["min"]
            checks[f"{cand}_vs_release>={tg[cand]}"] = bool(worst >= tg[cand])
    if "finish_ms_per_view_cpu" in tg and device == "cpu":
        checks[f"finish_ms_per_view<={tg['finish_ms_per_view_cpu']}"] = bool(
            out["finish_ms_per_view"]["max"] <= tg["finish_ms_per_view_cpu"])
    out["targets_met_in_every_round"] = checks
    return out


def crc_cost(ds_dir: Path, seconds: float, rounds: int) -> dict:
    """Frames/s of ``read_frame`` (the loader's members, random frames) with and without the CRC32
    check against the index, measured in interleaved rounds; the median round is reported."""
    ds = open_processed(ds_dir)
    index = ds.index.select(["scene", "position"]).to_pylist()
    order = np.random.default_rng(0).permutation(len(index))
    fr = {True: [], False: []}
    for _ in range(rounds):
        for check in (True, False):
            def one(k: int, check=check) -> None:
                r = index[order[k % len(order)]]
                ds.read_frame(r["scene"], r["position"], members=SequenceDataset.MEMBERS, check=check)
            cnt, sec = _timed(one, seconds / (2 * rounds))
            fr[check].append(cnt / sec)
    blob = os.urandom(64 << 20)
    t0 = time.perf_counter()
    import zlib

    zlib.crc32(blob)
    crc_gbs = len(blob) / (time.perf_counter() - t0) / 1e9
    checked, unchecked = float(np.median(fr[True])), float(np.median(fr[False]))
    return {"data": str(ds_dir), "rounds": rounds,
            "frames_per_s_checked": round(checked, 1), "frames_per_s_unchecked": round(unchecked, 1),
            "per_round_checked": [round(x, 1) for x in fr[True]],
            "per_round_unchecked": [round(x, 1) for x in fr[False]],
            "check_cost_percent": round(100 * (unchecked - checked) / unchecked, 2),
            "crc32_GB_per_s": round(crc_gbs, 2)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.loader", description=__doc__.split("\n")[0])
    ap.add_argument("--data-root", type=Path, default=None)
    ap.add_argument("--slug", default="synthetic")
    ap.add_argument("--data-root-512", type=Path, default=None,
                    help="the same dataset preprocessed with --max-side 512 (the stored-resolution lever)")
    ap.add_argument("--data-root-320", type=Path, default=None,
                    help="the same dataset preprocessed with --max-side 320 (measured at 224x224 only)")
    ap.add_argument("--seconds", type=float, default=3.0, help="time per candidate, split over the rounds")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved measurement rounds")
    ap.add_argument("--finish-device", default="cpu", help="device of finish_views (cpu, cuda, cuda:1, ...)")
    ap.add_argument("--configs", nargs="*", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--default-allocator", action="store_true",
                    help="leave glibc's allocator settings alone (the loader's workers tune them)")
    ap.add_argument("--crc-cost", action="store_true",
                    help="only measure reads with and without the index CRC32 check")
    ap.add_argument("--sampler", action="store_true",
                    help="only the sampler's cost per sequence (walks, strides, single-view draws; "
                         "bench.sampler)")
    args = ap.parse_args(argv)
    if args.sampler:
        from bench import sampler

        return sampler.main(["--seconds", str(min(args.seconds, 1.0))])
    imageio.limit_threads(1)
    import torch

    torch.set_num_threads(1)
    tuned = False if args.default_allocator else tune_allocator()
    tmp = Path(tempfile.mkdtemp(prefix="bench_loader_"))
    try:
        root, root512 = args.data_root, args.data_root_512
        if root is None or not (root / args.slug / "index.parquet").exists():
            root, root512, args.slug = tmp / "root", tmp / "root512", "synthetic"
            _render_data(root)
            _render_data(root512, max_side=512)
        ds_dir = root / args.slug
        if args.crc_cost:
            print(json.dumps(crc_cost(ds_dir, args.seconds, args.rounds), indent=2))
            return 0
        ds512 = root512 / args.slug if root512 is not None else None
        stored = {"512": ds512} if ds512 is not None else {}
        if args.data_root_320 is not None:
            stored["320"] = args.data_root_320 / args.slug
        for d in stored.values():
            if not (d / "index.parquet").exists():
                raise SystemExit(f"{d}: no index.parquet")
        pf_root = tmp / "per_file"
        processed = open_processed(ds_dir)
        _per_file_copy(processed, pf_root)
        index = processed.index.to_pylist()
        results: dict[str, Any] = {
            "data": str(ds_dir), "data_512": None if ds512 is None else str(ds512),
            "data_320": None if args.data_root_320 is None else str(args.data_root_320 / args.slug), "frames": len(index),
            "stored_hw": [index[0]["height"], index[0]["width"]], "allocator_tuned": tuned,
            "rounds": args.rounds, "seconds_per_candidate": args.seconds,
            "machine": {"cpu_count": os.cpu_count(), "python": platform.python_version(),
                        "load_avg_1min": round(os.getloadavg()[0], 2)}}
        for name in args.configs:
            res, nv = CONFIGS[name]
            results[name] = bench_config(name, res, nv, slug=args.slug, ds_dir=ds_dir,
                                         stored={k: v for k, v in stored.items() if k != "320" or res[0] <= 320},
                                         pf_root=pf_root, processed=processed, index=index,
                                         seconds=args.seconds, rounds=args.rounds, device=args.finish_device)
            print(f"done {name}", file=sys.stderr)
        results["machine"]["load_avg_1min_end"] = round(os.getloadavg()[0], 2)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
