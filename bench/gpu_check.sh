#!/usr/bin/env bash
# One-command GPU check, one JSON object on stdout (expected 3-4 minutes on one H100 / H200, not yet
# run on one; every step has its own timeout, 300 s in all):
#   0. rendered 640x480 data (python -m preprocess.synthetic: 4 scenes of 40 frames), unless
#      DATA_ROOT=ROOT DATA_SLUG=SLUG name processed data;
#   1. python -m bench.loader --finish-device cuda at 512x384 with 16 views: finish_views on the GPU
#      (host-to-device copy included; batched, and view by view as it was before) next to every
#      loader candidate;
#   2. python -m bench.train at the 512 DPT stage's shapes (512x384, 4 views, batch 16, gradient
#      checkpointing, bf16 autocast) with --finish: each step completes a lean pinned-CPU batch on
#      the GPU first; reports the step time, finish_ms_per_view and the finish's share of a step;
#      then, with --loader-data, full iterations whose batches come from the trainer's loader
#      (worker processes, finish on the GPU): the iteration time and the share spent waiting for data.
# Usage:  bash bench/gpu_check.sh            (GPU)
#         bash bench/gpu_check.sh cpu        (the same script on the CPU, tiny model: a correctness run;
#                                             no step timeouts)
# A GPU machine without a package index: fetch the missing wheels first where pip works
# (bash bench/gpu_wheels.sh: into .whl/) and carry .whl along; this script installs them into a
# private folder (WHEELS=DIR names another folder). A preflight names any import still missing, or
# an OpenCV older than 4.10, in one line before any measurement starts (exit 2); PREFLIGHT_ONLY=1
# stops after it.
set -euo pipefail
DEV="${1:-cuda}"
PY="${PYTHON:-python}"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT
WHEELS="${WHEELS:-.whl}"
if compgen -G "$WHEELS/*.whl" > /dev/null; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$TMP/site" "$WHEELS"/*.whl
  export PYTHONPATH="$TMP/site${PYTHONPATH:+:$PYTHONPATH}"
fi
"$PY" - "$DEV" <<'PYEOF' || exit 2
import importlib, sys

problems = []
# the third-party imports of bench.loader (rendering, shards, loader) and bench.train
for mod in ("torch", "numpy", "cv2", "numba", "pyarrow", "zstandard", "webdataset", "braceexpand", "yaml",
            "tqdm", "fsspec", "scipy"):
    try:
        importlib.import_module(mod)
    except ImportError as exc:
        problems.append(f"cannot import {mod} ({exc})")
try:
    import cv2
    if not hasattr(cv2, "IMREAD_COLOR_RGB"):
        problems.append(f"OpenCV {cv2.__version__} is older than 4.10 (WITH_OPENCV=1 bash bench/gpu_wheels.sh)")
except ImportError:
    pass
if sys.argv[1].startswith("cuda"):
    import torch
    if not torch.cuda.is_available():
        problems.append(f"torch {torch.__version__} sees no CUDA device")
if problems:
    sys.exit("gpu_check preflight: " + "; ".join(problems) + ". Fetch missing wheels where pip works "
             "(bash bench/gpu_wheels.sh) and carry .whl to this machine.")
PYEOF
if [ "${PREFLIGHT_ONLY:-0}" = 1 ]; then
  echo "gpu_check preflight: ok" >&2
  exit 0
fi
if [ "$DEV" = "cpu" ]; then
  TRAIN=(--config tiny --views 4 --batch 2 --steps 2 --device cpu)
  LOADER=(--seconds 1 --rounds 2)
  RENDER=(--num-scenes 2 --frames 20)
  T0=0 T1=0 T2=0
else
  TRAIN=(--config 512_dpt --views 4 --batch 16 --grad-checkpointing --steps 5 --device cuda)
  LOADER=(--seconds 2 --rounds 3)
  RENDER=(--num-scenes 4 --frames 40)
  T0=40 T1=120 T2=140
fi
ROOT="${DATA_ROOT:-$TMP/data}"
SLUG="${DATA_SLUG:-synthetic}"
if [ -z "${DATA_ROOT:-}" ]; then
  timeout "$T0" "$PY" -m preprocess.synthetic --out "$ROOT" "${RENDER[@]}" --hw 480 640 --no-progress \
    > "$TMP/render.log" 2>&1 || { echo "rendering the data failed:" >&2; cat "$TMP/render.log" >&2; exit 1; }
fi
timeout "$T1" "$PY" -m bench.loader --finish-device "$DEV" --configs 512x384_16views "${LOADER[@]}" \
  --data-root "$ROOT" --slug "$SLUG" \
  > "$TMP/loader.json" 2> "$TMP/loader.err" || { echo "bench.loader failed:" >&2; cat "$TMP/loader.err" >&2; exit 1; }
timeout "$T2" "$PY" -m bench.train --finish "${TRAIN[@]}" --loader-data "$ROOT" --loader-slug "$SLUG" \
  > "$TMP/train.json" 2> "$TMP/train.err" || { echo "bench.train failed:" >&2; cat "$TMP/train.err" >&2; exit 1; }
"$PY" - "$TMP/loader.json" "$TMP/train.json" <<'PYEOF'
import json, sys
loader, train = (json.load(open(p)) for p in sys.argv[1:3])
cfg = loader["512x384_16views"]
print(json.dumps({"finish_ms_per_view": cfg["finish_ms_per_view"],
                  "finish_view_by_view_ms_per_view": cfg["finish_view_by_view_ms_per_view"],
                  "finish_torch_ops": cfg["finish_torch_ops"],
                  "loader_candidates": cfg["candidates"], "train": train}, indent=2))
PYEOF
