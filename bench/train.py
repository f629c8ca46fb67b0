"""Training-step throughput of the model, printed as JSON.

    python -m bench.train --config tiny|224_linear|512_dpt --views V --batch B [--steps 5] [--device auto]
                          [--finish]

One step = forward of the recurrent rollout over V views, the CUT3R criterion, backward and an AdamW
step, on random inputs at the config's resolution (224x224, or 512x384 for 512_dpt, or 64x48 for
tiny), half of the later views with ray maps. Reports the median step time, frames/s, peak memory
(CUDA allocator peak on GPU, process max-RSS on CPU) and, on GPU, the model FLOPs utilisation
computed from a FLOP count of one step (torch.utils.flop_counter) against the device's dense bf16
peak (``--peak-tflops``; default 989 for H100/H200 SXM). With ``--finish`` every step starts from a
lean batch in (pinned) CPU memory and completes it on the device with
:func:`cut3r_data.sampling.finish.finish_views` first, the data side of a training iteration
beyond the loader workers; ``finish_ms_per_view`` and ``finish_share_of_step`` time that part alone.

The full data-loading-plus-step iteration (``--loader-data ROOT --loader-slug SLUG``): the same
steps on batches of processed data from :func:`cut3r_data.sampling.loader.build_loader` as the
trainer builds it (``--workers`` loader processes sending lean views, ``finish_views`` on the device
inside the loader, pinned memory on CUDA), at the config's resolution and ``--views`` / ``--batch``.
Reports ``loader_iteration_s_median`` (batch wait + step), ``loader_wait_s_median`` (the time the
step waited for its finished batch) and ``loader_wait_share``: what the device idles for data.

Validation cost (``--val-sequences``, 0 to skip): the median time of one validation sequence as
:mod:`cut3r_train.validate` runs it: batch 1, V views, eval mode without gradients (bf16 on GPU),
the training losses and every :mod:`cut3r_train.metrics` metric (``--val-max-points`` points per
side in accuracy/completeness). Multiply by the manifest's ``[validation]`` sequences per dataset
(divided by the world size) for the cost of one validation.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import time
from pathlib import Path

import torch

from cut3r_data.tools.cli import HelpFormatter
from cut3r_train.losses import criterion
from cut3r_train.model import CUT3R, get_config

RES = {"tiny": (64, 48), "tiny_dpt": (64, 48), "224_linear": (224, 224), "512_dpt": (512, 384)}


def fake_views(B: int, V: int, W: int, H: int, device: torch.device) -> list[dict]:
    g = torch.Generator().manual_seed(0)
    views = []
    for v in range(V):
        pose = torch.eye(4).repeat(B, 1, 1)
        pose[:, :3, 3] = torch.randn(B, 3, generator=g) * 0.1 * v
        K = torch.tensor([[W * 0.8, 0, (W - 1) / 2], [0, W * 0.8, (H - 1) / 2], [0, 0, 1.0]]).repeat(B, 1, 1)
        depth = 1 + torch.rand(B, H, W, generator=g)
        u = torch.arange(W).view(1, 1, W)
        r = torch.arange(H).view(1, H, 1)
        cam = torch.stack([(u - K[:, 0, 2].view(B, 1, 1)) / K[:, 0, 0].view(B, 1, 1) * depth,
                           (r - K[:, 1, 2].view(B, 1, 1)) / K[:, 1, 1].view(B, 1, 1) * depth, depth], -1)
        pts = cam + pose[:, None, None, :3, 3]
        ray = v > 0 and v % 2 == 0
        views.append({k: t.to(device) for k, t in {
            "img": torch.rand(B, 3, H, W, generator=g) * 2 - 1, "ray_map": torch.randn(B, H, W, 6, generator=g),
            "img_mask": torch.ones(B, dtype=torch.bool), "ray_mask": torch.full((B,), ray),
            "reset": torch.zeros(B, dtype=torch.bool), "camera_pose": pose, "camera_intrinsics": K,
            "pts3d": pts, "depthmap": depth, "valid_mask": torch.ones(B, H, W, dtype=torch.bool),
            "sky_mask": torch.zeros(B, H, W, dtype=torch.bool), "is_metric": torch.ones(B, dtype=torch.bool),
            "camera_only": torch.zeros(B, dtype=torch.bool), "single_view": torch.zeros(B, dtype=torch.bool),
        }.items()})
    return views


def lean_views(views: list[dict], seed: int = 0) -> list[dict]:
    """The lean (loader-worker) form of ``views`` on the CPU, pinned when CUDA is available: uint8
    images, depth, K, pose and per-sample jitter parameters, as ``finish_views`` receives them."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for v in views:
        B, _, H, W = v["img"].shape
        done = ("img", "pts3d", "valid_mask", "sky_mask", "ray_map")
        d = {k: t.cpu() for k, t in v.items() if k not in done}
        d["depthmap"] = v["pts3d"][..., 2].cpu().contiguous()
        d["img_u8"] = torch.randint(0, 256, (B, H, W, 3), generator=g, dtype=torch.uint8)
        d["jitter_params"] = torch.cat([0.5 + torch.rand(B, 3, generator=g),
                                        0.2 * torch.rand(B, 1, generator=g) - 0.1], 1)
        d["jitter_order"] = torch.stack([torch.randperm(4, generator=g) for _ in range(B)])
        if torch.cuda.is_available():
            d = {k: t.pin_memory() for k, t in d.items()}
        out.append(d)
    return out


def _train_step(model, opt, autocast, views: list[dict]) -> None:
    """Forward of the rollout, the criterion, backward and one optimiser step."""
    with autocast:
        outs = model(views)
    loss, _ = criterion(views, outs)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.train", description=__doc__.split("\n")[0],
                                 formatter_class=HelpFormatter)
    ap.add_argument("--config", default="tiny", choices=sorted(RES),
                    help="model configuration (sets the resolution)")
    ap.add_argument("--views", type=int, default=4, help="views per sample (the rollout length)")
    ap.add_argument("--batch", type=int, default=2, help="samples per step")
    ap.add_argument("--steps", type=int, default=5, help="timed steps after one warm-up step")
    ap.add_argument("--device", default="auto", help="auto (CUDA when available), cpu or cuda")
    ap.add_argument("--grad-checkpointing", action="store_true", help="activation checkpointing")
    ap.add_argument("--peak-tflops", type=float, default=989.0, help="device dense bf16 peak, for the MFU")
    ap.add_argument("--threads", type=int, help="CPU threads (default: torch's)")
    ap.add_argument("--val-sequences", type=int, default=3, help="timed validation sequences (0: skip)")
    ap.add_argument("--val-max-points", type=int, default=2048, help="points per side in the point metrics")
    ap.add_argument("--finish", action="store_true",
                    help="each step first completes a lean CPU batch on the device with finish_views "
                         "(host-to-device copy + jitter, pointmaps, ray maps); also reports finish alone")
    ap.add_argument("--loader-data", type=Path, default=None,
                    help="processed data root: also time iterations that take their batches from the "
                         "training loader over ROOT/SLUG (see the module docstring)")
    ap.add_argument("--loader-slug", default="synthetic", help="the dataset under --loader-data")
    ap.add_argument("--workers", type=int, default=None,
                    help="loader worker processes for --loader-data (default: cores - 1, at most 8)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cuda = torch.cuda.is_available() if args.device == "auto" else args.device == "cuda"
    device = torch.device("cuda" if cuda else "cpu")
    W, H = RES[args.config]
    model = CUT3R(get_config(args.config)).to(device)
    if args.grad_checkpointing:
        model.set_gradient_checkpointing(True)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-5)
    views = fake_views(args.batch, args.views, W, H, device)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if cuda else torch.autocast("cpu", enabled=False)

    lean = lean_views(views) if args.finish else None

    def finish() -> list[dict]:
        from cut3r_data.sampling.finish import finish_views

        return finish_views(lean, device)

    def step() -> None:
        nonlocal views
        if lean is not None:
            views = finish()
        _train_step(model, opt, autocast, views)

    step()  # warm-up
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        step()
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    t = statistics.median(times)
    finish_times = []
    if lean is not None:
        for _ in range(args.steps):
            t0 = time.perf_counter()
            finish()
            if cuda:
                torch.cuda.synchronize()
            finish_times.append(time.perf_counter() - t0)
    out = {"config": args.config, "views": args.views, "batch": args.batch, "resolution": [W, H],
           "device": torch.cuda.get_device_name() if cuda else platform.processor() or "cpu",
           "dtype": "bf16 autocast" if cuda else "float32",
           "params_m": round(sum(p.numel() for p in model.parameters()) / 1e6, 1),
           "step_s_median": round(t, 4), "step_s_all": [round(x, 4) for x in times],
           "frames_per_s": round(args.batch * args.views / t, 2), "finish_in_step": lean is not None}
    if finish_times:
        tf = statistics.median(finish_times)
        out.update({"finish_s_median": round(tf, 5), "finish_s_all": [round(x, 5) for x in finish_times],
                    "finish_ms_per_view": round(1000 * tf / (args.batch * args.views), 3),
                    "finish_share_of_step": round(tf / t, 4)})
    if cuda:
        out["peak_memory_gib"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
        from torch.utils.flop_counter import FlopCounterMode

        with FlopCounterMode(display=False) as fc:
            step()
        flops = fc.get_total_flops()
        out["step_tflop"] = round(flops / 1e12, 3)
        out["mfu"] = round(flops / t / (args.peak_tflops * 1e12), 4)
    else:
        out["peak_rss_gib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2)
    if args.loader_data is not None:
        out.update(_loader_iterations(model, opt, autocast, args, W, H, device, cuda))
    if args.val_sequences > 0:
        out.update(_validation_cost(model, args, W, H, device, cuda))
    print(json.dumps(out, indent=2))
    return 0


def _validation_cost(model, args, W: int, H: int, device: torch.device, cuda: bool) -> dict:
    """Median seconds of one validation sequence (module docstring)."""
    from cut3r_train.metrics import sequence_metrics

    views = fake_views(1, args.views, W, H, device)
    for v in views:
        v["ray_mask"] = torch.zeros_like(v["ray_mask"])  # validation views are images only
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if cuda else torch.autocast("cpu", enabled=False)
    model.eval()
    times = []
    with torch.no_grad():
        for k in range(args.val_sequences + 1):
            t0 = time.perf_counter()
            with autocast:
                outs = model(views)
            criterion(views, outs)
            sequence_metrics(views, outs, 0, max_points=args.val_max_points)
            if cuda:
                torch.cuda.synchronize()
            if k:  # the first is a warm-up
                times.append(time.perf_counter() - t0)
    model.train()
    return {"val_s_per_sequence": round(statistics.median(times), 4), "val_views_per_sequence": args.views,
            "val_max_points": args.val_max_points}


def _loader_iterations(model, opt, autocast, args, W: int, H: int, device: torch.device,
                       cuda: bool) -> dict[str, object]:
    """Training iterations whose batches come from the trainer's loader (see the module docstring)."""
    from cut3r_data.sampling.loader import Source, build_loader

    ds_dir = args.loader_data / args.loader_slug
    if not (ds_dir / "index.parquet").is_file():
        raise SystemExit(f"--loader-data: {ds_dir} is not a processed dataset (no index.parquet); "
                         f"run python -m preprocess.{args.loader_slug} --out {args.loader_data} first")
    workers = args.workers if args.workers is not None else max(1, min(8, (os.cpu_count() or 2) - 1))
    n_batches = args.steps + 2
    loader = build_loader([Source(args.loader_slug, str(ds_dir), args.batch * n_batches)],
                          resolutions=[(W, H)], num_views=args.views, batch_size=args.batch,
                          allow_repeat=True, num_workers=workers, device=device)
    waits, iters = [], []
    it = iter(loader)
    t_prev = None
    for k in range(n_batches):
        t0 = time.perf_counter()
        views = next(it)
        if cuda:
            torch.cuda.synchronize()
        t1 = time.perf_counter()
        _train_step(model, opt, autocast, views)
        if cuda:
            torch.cuda.synchronize()
        t2 = time.perf_counter()
        if k >= 2:  # the first two: worker start-up and the warm-up step
            waits.append(t1 - t0)
            iters.append(t2 - t_prev)
        t_prev = t2
    del it
    ti, tw = statistics.median(iters), statistics.median(waits)
    return {"loader_workers": workers, "loader_iteration_s_median": round(ti, 4),
            "loader_iteration_s_all": [round(x, 4) for x in iters], "loader_wait_s_median": round(tw, 4),
            "loader_wait_share": round(tw / ti, 4), "loader_frames_per_s": round(args.batch * args.views / ti, 2)}


if __name__ == "__main__":
    raise SystemExit(main())
