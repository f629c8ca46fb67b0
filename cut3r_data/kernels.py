"""Fused CPU kernels (numba) for the per-pixel work of a training view on one CPU thread.

Why hand-written loops rather than numpy / torch / OpenCV calls: every candidate built from library
calls makes one full pass over the image per elementwise operation and then an interleaving copy
into the ``(H, W, 3)`` / ``(H, W, 6)`` layouts the model reads. Measured on one thread at 512x384
(``python -m bench.loader``), a torch pointmap took ~4 ms and a torch ray map ~5 ms per view
(comparisons and ``torch.where`` on CPU tensors cost 0.4-1.8 ms each); OpenCV's ``cv2.transform``
leaves its SIMD path for more than three channels (~10x slower), and ``np.percentile`` on a 640x480
depth map costs 3-7 ms. The kernels below do one pass per output, row by row (a row's planes are
computed into small buffers, vectorised by LLVM, then interleaved while they are in L1), and give
bit-identical results to the torch kernels of :mod:`cut3r_data.sampling.finish` (the same float32
operations in the same order; the tests compare them).

numba compiles each kernel on its first call (~1 s) and caches the machine code next to this file
(``cache=True``), so later processes, DataLoader workers included, load it in milliseconds. Importing
this module imports numba; ``import cut3r_data`` does not import it (callers import it lazily).

All kernels release the GIL (``nogil``) and write into caller-allocated arrays.
"""
from __future__ import annotations

import logging

import numba
import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["F16_TO_F32", "f16_to_f32", "positive_f16_order_stats", "pointmap_rows", "ray_map_rows",
           "lut_planes"]

_JIT = {"nogil": True, "boundscheck": False, "error_model": "numpy"}


def _njit(fn):
    """``numba.njit`` with the on-disk cache when numba can place one (next to this file, else the
    user's cache folder); where neither is writable (a read-only install with no writable home),
    numba refuses ``cache=True`` at decoration, and the kernels compile per process instead."""
    try:
        return numba.njit(cache=True, **_JIT)(fn)
    except RuntimeError as exc:  # "cannot cache function ...: no locator available"
        logger.warning("numba cannot cache %s (%s); compiling it in every process", fn.__name__, exc)
        return numba.njit(**_JIT)(fn)

#: float32 value of every float16 bit pattern (index = the pattern as uint16).
F16_TO_F32 = np.arange(1 << 16, dtype=np.uint16).view(np.float16).astype(np.float32)
F16_TO_F32.setflags(write=False)


@_njit
def _lut16(u: np.ndarray, lut: np.ndarray, out: np.ndarray) -> None:
    for i in range(u.size):
        out[i] = lut[u[i]]


def f16_to_f32(a: np.ndarray) -> np.ndarray:
    """float16 array -> float32 array (exact; a 65536-entry table lookup, ~4x faster than numpy's
    ``astype`` on one thread). Any shape; the result is C-contiguous."""
    a16 = np.ascontiguousarray(a, dtype=np.float16)
    out = np.empty(a16.shape, np.float32)
    _lut16(a16.reshape(-1).view(np.uint16), F16_TO_F32, out.reshape(-1))
    return out


@_njit
def _order_stats(u: np.ndarray, hi: int, q: float) -> tuple[int, int, int]:
    counts = np.zeros(hi + 1, np.int64)
    for i in range(u.size):
        x = u[i]
        if x <= hi:  # positive float16 patterns ascend with their value; 0 (= +0.0) is left out below
            counts[x] += 1
    counts[0] = 0
    n = 0
    for b in range(hi + 1):
        n += counts[b]
    if n == 0:
        return 0, -1, -1
    k = int(np.floor((n - 1) * q))
    k1 = min(k + 1, n - 1)
    a = -1
    b_ = -1
    seen = 0
    for b in range(hi + 1):
        c = counts[b]
        if c == 0:
            continue
        if a < 0 and seen + c > k:
            a = b
        if seen + c > k1:
            b_ = b
            break
        seen += c
    return n, a, b_


def positive_f16_order_stats(depth16: np.ndarray, q: float, *, below: float = float("inf"),
                             at_most: float = float("inf")) -> tuple[int, float, float]:
    """Count-sort selection on a float16 depth map: the number ``n`` of values ``d`` with
    ``0 < d < below`` and ``d <= at_most`` (comparisons in float32), and their order statistics at
    0-based ranks ``floor((n - 1) q)`` and the next one (clipped to ``n - 1``): the two values
    numpy's ``percentile(..., method="linear")`` interpolates between.

    float16 has 2^16 bit patterns and positive patterns sort like their values, so one histogram
    pass replaces ``np.partition`` (~0.4 ms instead of 3-7 ms at 640x480). NaN and values <= 0
    never count; +inf counts unless a bound excludes it. Returns ``(0, nan, nan)`` when no value
    qualifies.
    """
    u = np.ascontiguousarray(depth16, dtype=np.float16).reshape(-1).view(np.uint16)
    pos = F16_TO_F32[:0x7C01]  # +0.0 ... +inf, ascending; patterns above 0x7C00 are NaNs
    hi = 0x7C00
    if below < np.inf:
        hi = min(hi, int(np.searchsorted(pos, np.float32(below), side="left")) - 1)
    if at_most < np.inf:
        hi = min(hi, int(np.searchsorted(pos, np.float32(at_most), side="right")) - 1)
    if hi < 1:
        return 0, float("nan"), float("nan")
    n, a, b = _order_stats(u, hi, float(q))
    if n == 0:
        return 0, float("nan"), float("nan")
    return int(n), float(F16_TO_F32[a]), float(F16_TO_F32[b])


@_njit
def pointmap_rows(depth: np.ndarray, xn: np.ndarray, yn: np.ndarray, T: np.ndarray, pts: np.ndarray,
                  valid: np.ndarray, sky: np.ndarray) -> None:
    """World points of planar depth into ``pts`` (H, W, 3), ``valid`` and ``sky`` (H, W) bool.

    ``depth`` (H, W) float32; ``xn`` (W,) = (u - cx) / fx and ``yn`` (H,) = (v - cy) / fy float32;
    ``T`` (3, 4) float32 camera-to-world. Per coordinate ``((T_i0 xn + T_i2) + T_i1 yn) z + T_i3 m``
    with ``m = valid``, ``z = depth`` where valid else 0 (the operation order of
    :func:`cut3r_data.sampling.finish.pointmap_torch`); valid = finite depth > 0; sky = depth < 0.
    """
    H, W = depth.shape
    inf = np.float32(np.inf)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    rows = np.empty((3, W), np.float32)
    z = np.empty(W, np.float32)
    m = np.empty(W, np.float32)
    for v in range(H):
        y = yn[v]
        for u in range(W):
            d = depth[v, u]
            ok = (d > zero) & (d < inf)
            valid[v, u] = ok
            sky[v, u] = d < zero
            z[u] = d if ok else zero
            m[u] = one if ok else zero
        for i in range(3):
            t0, t1, t2, t3 = T[i, 0], T[i, 1] * y, T[i, 2], T[i, 3]
            for u in range(W):
                rows[i, u] = ((t0 * xn[u] + t2) + t1) * z[u] + t3 * m[u]
        for u in range(W):
            pts[v, u, 0] = rows[0, u]
            pts[v, u, 1] = rows[1, u]
            pts[v, u, 2] = rows[2, u]


@_njit
def ray_map_rows(xn: np.ndarray, yn: np.ndarray, T: np.ndarray, s: np.ndarray, ray: np.ndarray) -> None:
    """Ray map into ``ray`` (H, W, 6): origin ``T[:, 3]``, direction
    ``((T_i0 ex + T_i2 ez) + T_i1 ey) / |e|`` with ``e = (xn + s0, yn + s1, 1 + s2)`` (the operation
    order of :func:`cut3r_data.sampling.finish.ray_map_torch`; ``s = R^T o``, see there).

    ``xn`` (W,), ``yn`` (H,), ``T`` (3, 4) and ``s`` (3,) float32.
    """
    H = yn.shape[0]
    W = xn.shape[0]
    one = np.float32(1.0)
    eps = np.float32(1e-24)
    ez = one + s[2]
    inv = np.empty(W, np.float32)
    ex = np.empty(W, np.float32)
    exx = np.empty(W, np.float32)
    rows = np.empty((3, W), np.float32)
    for u in range(W):
        ex[u] = xn[u] + s[0]
        exx[u] = ex[u] * ex[u]
    o0, o1, o2 = T[0, 3], T[1, 3], T[2, 3]
    for v in range(H):
        ey = yn[v] + s[1]
        eyz = ey * ey + ez * ez
        for u in range(W):
            inv[u] = one / np.sqrt(max(exx[u] + eyz, eps))
        for i in range(3):
            r0, r1, r2 = T[i, 0], T[i, 1] * ey, T[i, 2] * ez
            for u in range(W):
                rows[i, u] = ((r0 * ex[u] + r2) + r1) * inv[u]
        for u in range(W):
            ray[v, u, 0] = o0
            ray[v, u, 1] = o1
            ray[v, u, 2] = o2
            ray[v, u, 3] = rows[0, u]
            ray[v, u, 4] = rows[1, u]
            ray[v, u, 5] = rows[2, u]


@_njit
def lut_planes(rgb: np.ndarray, lut: np.ndarray, out: np.ndarray) -> None:
    """``out[c, v, u] = lut[rgb[v, u, c]]``: (H, W, 3) uint8 through a (256,) float32 table into
    (3, H, W) float32 (the model image, with a colour-jitter table folded in)."""
    H, W = rgb.shape[0], rgb.shape[1]
    for c in range(3):
        for v in range(H):
            for u in range(W):
                out[c, v, u] = lut[rgb[v, u, c]]
