#!/usr/bin/env bash
# Fetch the wheels that bench/gpu_check.sh needs on a GPU machine that cannot reach a package index.
#
# Such a machine's image typically holds PyTorch, numpy, numba, pyarrow, OpenCV, tqdm and fsspec but
# not the rest of this project's run-time imports. This script downloads, where pip can reach PyPI,
# the pure or manylinux x86-64 wheels of those (the versions of this project's tested environment,
# without their dependencies) for the GPU machine's Python into DIR; carry DIR along to the GPU
# machine (it is git-ignored) and gpu_check.sh installs them into a private folder before it starts.
#
# Usage:  bash bench/gpu_wheels.sh [DIR]          DIR defaults to .whl
#   GPU_PYTHON=3.12          the GPU machine's Python version (python3 --version there)
#   GPU_WHEELS="a==1 b==2"   the packages (default below; bench/gpu_check.sh's preflight names any
#                            import that is still missing there)
#   WITH_OPENCV=1            add opencv-python-headless too (~60 MB; only where the image's OpenCV
#                            is older than 4.10, which the preflight reports)
set -euo pipefail
DIR="${1:-.whl}"
GPU_PYTHON="${GPU_PYTHON:-3.12}"
# zstandard: the depth members; webdataset (+ braceexpand): the shard writer of the rendered
# benchmark data. Versions: the ones this project's CI installs.
# shellcheck disable=SC2206
PKGS=(${GPU_WHEELS:-zstandard==0.26.0 webdataset==1.0.2 braceexpand==0.1.7})
if [ "${WITH_OPENCV:-0}" = 1 ]; then
  PKGS+=(opencv-python-headless==4.14.0.94)
fi
mkdir -p "$DIR"
PLATFORMS=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 manylinux1_x86_64; do
  PLATFORMS+=(--platform "$p")
done
python3 -m pip download -q --no-deps --only-binary=:all: --python-version "$GPU_PYTHON" --implementation cp \
  "${PLATFORMS[@]}" -d "$DIR" "${PKGS[@]}"
du -sh "$DIR"
ls "$DIR"
