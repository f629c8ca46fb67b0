"""What the allocator tuning buys where the training process completes views on the CPU.

``python -m bench.allocator [--data-root ROOT --slug SLUG] [--batch 4] [--rounds 3]`` iterates the
trainer's loader (:func:`cut3r_data.sampling.loader.build_loader`, ``num_workers=0``,
``device="cpu"``: this process reads, decodes, crops and then runs ``finish_views`` on the CPU) at
512x384 with 16 views, once with ``tune_main_allocator=True`` (the default) and once with False
(glibc's own settings). glibc's thresholds are per process and cannot be put back once changed,
so each side runs in a fresh child process; the two sides alternate, round after round, and every
child times the same batches after one warm-up batch. Per side: milliseconds per view, the minor
page faults and the kernel (system) time per view (``getrusage``), and the peak resident memory,
min / median / max over the rounds. One thread (torch, OpenCV, numba) per child.

Without ``--data-root`` it renders the synthetic scenes once (4 scenes of 40 frames, 640x480).
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.loader import _render_data, _spread

RES, VIEWS = (512, 384), 16


def _child(ds_dir: Path, slug: str, tuned: bool, batch: int, batches: int) -> dict[str, float]:
    import torch

    from cut3r_data import imageio
    from cut3r_data.sampling.loader import Source, build_loader

    imageio.limit_threads(1)
    torch.set_num_threads(1)
    loader = build_loader([Source(slug, str(ds_dir), batch * (batches + 1))], resolutions=[RES],
                          num_views=VIEWS, batch_size=batch, allow_repeat=True, num_workers=0, device="cpu",
                          tune_main_allocator=tuned)
    it = iter(loader)
    next(it)  # warm-up: numba's cached kernels load, first allocations
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(batches):
        next(it)
    dt, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
    n = batches * batch * VIEWS
    return {"ms_per_view": 1000.0 * dt / n, "minor_faults_per_view": (r1.ru_minflt - r0.ru_minflt) / n,
            "system_ms_per_view": 1000.0 * (r1.ru_stime - r0.ru_stime) / n,
            "peak_rss_mb": r1.ru_maxrss / 1024.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.allocator", description=__doc__.split("\n")[0])
    ap.add_argument("--data-root", type=Path, default=None)
    ap.add_argument("--slug", default="synthetic")
    ap.add_argument("--batch", type=int, default=4, help="samples per batch")
    ap.add_argument("--batches", type=int, default=4, help="timed batches per child")
    ap.add_argument("--rounds", type=int, default=3, help="alternated rounds (one child per side each)")
    ap.add_argument("--child", choices=["tuned", "default"], help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        out = _child(args.data_root / args.slug, args.slug, args.child == "tuned", args.batch, args.batches)
        print(json.dumps(out))
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="bench_alloc_"))
    try:
        root, slug = args.data_root, args.slug
        if root is None or not (root / slug / "index.parquet").exists():
            root, slug = tmp / "root", "synthetic"
            with contextlib.redirect_stdout(io.StringIO()):
                _render_data(root)
        env = dict(os.environ, OMP_NUM_THREADS="1")
        per: dict[str, list[dict[str, float]]] = {"tuned": [], "default": []}
        for _ in range(args.rounds):
            for side in ("default", "tuned"):
                cmd = [sys.executable, "-m", "bench.allocator", "--child", side, "--data-root", str(root),
                       "--slug", slug, "--batch", str(args.batch), "--batches", str(args.batches)]
                done = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
                if done.returncode:
                    raise SystemExit(f"bench.allocator child ({side}) failed:\n{done.stderr[-3000:]}")
                per[side].append(json.loads(done.stdout.strip().splitlines()[-1]))
        result = {"data": str(root / slug), "resolution": list(RES), "views": VIEWS, "batch": args.batch,
                  "batches_per_child": args.batches, "rounds": args.rounds,
                  "machine": {"cpu_count": os.cpu_count(), "python": platform.python_version(),
                              "load_avg_1min": round(os.getloadavg()[0], 2)}}
        for side, rows in per.items():
            result[side] = {k: _spread([r[k] for r in rows]) for k in rows[0]}
        result["speedup_median"] = round(result["default"]["ms_per_view"]["median"]
                                         / result["tuned"]["ms_per_view"]["median"], 2)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
