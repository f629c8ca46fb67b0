"""Complete lean views: colour jitter, model image, pointmaps, ray maps, in torch on any device.

Loader workers do what only the CPU can do well (ranged reads, decoding, crop and resize) and
send uint8 images with the sample's jitter parameters; :func:`finish_views` then builds the
per-pixel tensors of a complete view (``img`` in [-1, 1], ``pts3d``, ``valid_mask``,
``sky_mask``, ``ray_map``; the keys of the release's ``__getitem__`` output, CUT3R release
``src/dust3r/datasets/base/base_multiview_dataset.py``) batched on the training device.

One code path everywhere: :func:`complete_arrays` is what :func:`finish_views` runs on a batch;
on CPU tensors it is :func:`complete_numpy`, which is also what
:func:`cut3r_data.sampling.views.make_view` runs on one view in a loader worker (``lean=False``),
so the two cannot drift apart.

* **Jitter** stays in uint8 (:func:`jitter_torch`). On the CPU it is the OpenCV implementation
  :func:`cut3r_data.sampling.views.jitter_deferred` image by image (lookup tables, one blend,
  OpenCV's HSV conversion; consecutive tables composed, a trailing table folded into the
  model-image conversion); on any other device a torch transcription of the same integer
  arithmetic, batched. Tables and the saturation blend give the same bytes; the hue round trip
  differs from OpenCV's SIMD conversion at single pixels (the tests bound the mean difference
  to 0.05 grey levels).
* **Pointmaps and ray maps** are float32. On CPU tensors (and in loader workers, ``lean=False``)
  :func:`complete_numpy` runs the fused numba kernels of :mod:`cut3r_data.kernels` view by view;
  elsewhere the batched torch kernels :func:`pointmap_torch` / :func:`ray_map_torch` run, with the
  pixel grid of each resolution cached per device (:func:`pixel_grid`). Both perform the same
  float32 operations in the same order and agree bit for bit (tests). Poses are relative to view 0
  (:func:`cut3r_data.sampling.views.make_view` forms them in float64), so float32 keeps
  millimetres even where the dataset's world frame is kilometres away.
* The ray-map norm needs no per-pixel rotation: ``|R d + o| = |d + R^T o|`` for a rotation
  ``R``, a sum of a per-column and a per-row term.

``python -m bench.loader`` reports the CPU cost of :func:`finish_views` per view, and
``--finish-device cuda`` its cost on a GPU.
"""
from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch

from cut3r_data.sampling.views import JITTER_OPS, Jitter, apply_jitter, hue_shift_u8, jitter_deferred

__all__ = ["finish_views", "complete_arrays", "complete_view_numpy", "jitter_torch", "model_image_torch",
           "pixel_grid", "pointmap_torch", "ray_map_torch", "complete_numpy"]

#: OpenCV's fixed-point RGB -> grey weights (ITU-R 601, 15 fractional bits): exactly
#: ``cv2.COLOR_RGB2GRAY`` on uint8 (a test checks every colour against the installed OpenCV).
_GREY_W = (9798, 19235, 3735)
_FLOOR_BIAS = -0.5 + 2.0 ** -10
_LEAN_KEYS = ("img_u8", "jitter_params", "jitter_order")


@functools.lru_cache(maxsize=64)
def pixel_grid(h: int, w: int, device: str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """The integer pixel centres of an (h, w) image as float32: ``u`` (w,) and ``v`` (h,),
    cached per resolution and device (callers must not write to them)."""
    dev = torch.device(device)
    return (torch.arange(w, device=dev, dtype=torch.float32),
            torch.arange(h, device=dev, dtype=torch.float32))


# ------------------------------------------------------------------------------ jitter


def _grey_u8(x: torch.Tensor) -> torch.Tensor:
    """(..., 3) uint8 RGB -> (...) int32 grey, OpenCV's rounding fixed-point formula."""
    xi = x.to(torch.int32)
    return (xi[..., 0] * _GREY_W[0] + xi[..., 1] * _GREY_W[1] + xi[..., 2] * _GREY_W[2] + 16384) >> 15


def _lut_apply(x: torch.Tensor, base: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Per-image ``clip(floor(base + f (v - base)))`` of (n, H, W, 3) uint8 by (n,) base and f."""
    lv = torch.arange(256, device=x.device, dtype=torch.float32)
    b = base.to(torch.float32).view(-1, 1)
    lut = torch.clamp(torch.floor(b + f.view(-1, 1) * (lv - b)), 0, 255).to(torch.uint8)  # (n, 256)
    n = x.shape[0]
    idx = x.reshape(n, -1).to(torch.int64)
    return torch.gather(lut, 1, idx).view(x.shape)


def _hue_torch(x: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """OpenCV's uint8 RGB -> full-range HSV -> RGB round trip with the hue channel shifted by
    ``shift`` (n,) int steps of 1/256 turn, on (n, H, W, 3) uint8."""
    xi = x.to(torch.int32)
    r, g, b = xi.unbind(-1)
    v = torch.maximum(torch.maximum(r, g), b)
    diff = v - torch.minimum(torch.minimum(r, g), b)
    vf, df = v.to(torch.float32), diff.to(torch.float32)
    s = torch.where(v > 0, torch.round(255.0 * df / vf.clamp(min=1.0)), torch.zeros_like(vf))
    num = torch.where(v == r, g - b, torch.where(v == g, b - r + 2 * diff, r - g + 4 * diff))
    h = torch.round(256.0 * num.to(torch.float32) / (6.0 * df.clamp(min=1.0)))
    h = torch.where(h < 0, h + 256.0, h).clamp(max=255.0)
    h = torch.where(diff > 0, h, torch.zeros_like(h))
    h = torch.remainder(h + shift.view(-1, 1, 1).to(torch.float32), 256.0)
    h6 = h * (6.0 / 256.0)
    sv = (s / 255.0) * (vf / 255.0)
    out = []
    for n in (5.0, 3.0, 1.0):
        k = torch.remainder(h6 + n, 6.0)
        wgt = torch.clamp(torch.minimum(k, 4.0 - k), 0.0, 1.0)
        out.append(torch.round(255.0 * (vf / 255.0 - sv * wgt)))
    return torch.stack(out, -1).clamp(0, 255).to(torch.uint8)


def _jitter_torch_ops(x: torch.Tensor, params: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    # The schedule (which image runs which op in which slot) is decided on the host from one copy
    # of the (N, 4) parameters: no device synchronisation per op.
    p_host, o_host = params.detach().cpu(), order.detach().cpu()
    shifts = torch.tensor([hue_shift_u8(h) for h in p_host[:, 3].tolist()], dtype=torch.int64)
    # An identity parameter skips its op (as the OpenCV path does): exact pass-through.
    active = p_host != torch.tensor([1.0, 1.0, 1.0, 0.0], dtype=p_host.dtype)
    active[:, 3] &= shifts != 0
    for slot in range(4):
        for op in range(4):
            rows = ((o_host[:, slot] == op) & active[:, op]).nonzero().flatten()
            if rows.numel() == 0:
                continue
            sel = rows.to(x.device)
            xs, p = x[sel], params[sel]
            name = JITTER_OPS[op]
            if name == "brightness":
                xs = _lut_apply(xs, torch.zeros_like(p[:, 0]), p[:, 0])
            elif name == "contrast":
                # the mean grey level rounded half up, from the exact integer sum (as cv2.mean)
                n = xs.shape[1] * xs.shape[2]
                total = _grey_u8(xs).to(torch.int64).sum(dim=(-2, -1))
                mean = torch.div(2 * total + n, 2 * n, rounding_mode="floor")
                xs = _lut_apply(xs, mean, p[:, 1])
            elif name == "saturation":
                f = p[:, 2].view(-1, 1, 1, 1)
                grey = _grey_u8(xs).to(torch.float32)[..., None]
                y = f * xs.to(torch.float32) + (1.0 - f) * grey + _FLOOR_BIAS
                xs = torch.round(y).clamp(0, 255).to(torch.uint8)
            else:
                xs = _hue_torch(xs, shifts[rows].to(x.device))
            x[sel] = xs
    return x


def jitter_torch(img_u8: torch.Tensor, params: torch.Tensor, order: torch.Tensor, *,
                 backend: str = "auto") -> torch.Tensor:
    """Per-image uint8 colour jitter of (N, H, W, 3) uint8 -> (N, H, W, 3) uint8 (a new tensor).

    Args:
        params: (N, 4) float32 (brightness, contrast, saturation, hue); identity = (1, 1, 1, 0).
        order: (N, 4) int64 op ids (indices into ``JITTER_OPS``) in application order.
        backend: ``"opencv"`` (CPU tensors only: :func:`cut3r_data.sampling.views.apply_jitter`
            per image), ``"torch"`` (batched tensor ops, any device), ``"auto"`` = OpenCV on the
            CPU, torch elsewhere.
    """
    if backend not in ("auto", "opencv", "torch"):
        raise ValueError(f"backend must be 'auto', 'opencv' or 'torch', got {backend!r}")
    if img_u8.dtype != torch.uint8 or img_u8.ndim != 4 or img_u8.shape[-1] != 3:
        raise ValueError(f"img_u8 must be (N, H, W, 3) uint8, got {tuple(img_u8.shape)} {img_u8.dtype}")
    if backend == "opencv" or (backend == "auto" and img_u8.device.type == "cpu"):
        if img_u8.device.type != "cpu":
            raise ValueError("the OpenCV jitter needs CPU tensors")
        imgs = img_u8.numpy()
        pr, od = params.tolist(), order.tolist()
        out = torch.empty_like(img_u8)
        on = out.numpy()
        for i in range(img_u8.shape[0]):
            j = Jitter(*pr[i], order=tuple(JITTER_OPS[k] for k in od[i]))
            on[i] = apply_jitter(imgs[i], j)
        return out
    return _jitter_torch_ops(img_u8.clone(), params, order)


def model_image_torch(x: torch.Tensor) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, H, W) float32 in [-1, 1] (``u / 127.5 - 1``: ToTensor then
    Normalize(0.5, 0.5), to float32 rounding)."""
    out = torch.empty((x.shape[0], 3, x.shape[1], x.shape[2]), device=x.device, dtype=torch.float32)
    out.copy_(x.permute(0, 3, 1, 2))
    return out.mul_(1.0 / 127.5).sub_(1.0)


# ------------------------------------------------------------------------------ geometry


def _normalised_grid(K: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``xn = (u - cx) / fx`` (B, w) and ``yn = (v - cy) / fy`` (B, h), float32."""
    u, v = pixel_grid(h, w, str(K.device))
    Kf = K.to(torch.float32)
    xn = (u.view(1, w) - Kf[:, 0, 2:3]) / Kf[:, 0, 0:1]
    yn = (v.view(1, h) - Kf[:, 1, 2:3]) / Kf[:, 1, 1:2]
    return xn, yn


def pointmap_torch(depth: torch.Tensor, K: torch.Tensor,
                   c2w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World points of planar depth, float32, vectorised over the batch.

    Camera frame ``X = ((u - cx) z / fx, (v - cy) z / fy, z)`` on the integer pixel grid, then
    ``R X + t``, written per output coordinate as ``(R_i0 xn + R_i1 yn + R_i2) z + t_i``.

    Args:
        depth: (B, H, W) planar depth (> 0 valid, 0 invalid, < 0 sky; non-finite = invalid).
        K: (B, 3, 3) intrinsics, pixel-centre convention.
        c2w: (B, 4, 4) camera-to-world (relative to view 0 in this project's views).

    Returns:
        ``pts3d`` (B, H, W, 3) float32 (0 where not valid) and ``valid`` (B, H, W) bool =
        finite depth > 0 (with a finite pose that makes all three coordinates finite, barring
        float32 overflow beyond 1e38).
    """
    B, H, W = depth.shape
    xn, yn = _normalised_grid(K, H, W)
    T = c2w.to(torch.float32)
    valid = (depth > 0) & (depth < float("inf"))  # NaN fails both; one pass cheaper than isfinite
    z = torch.where(valid, depth.to(torch.float32), torch.zeros((), device=depth.device))
    m = valid.to(torch.float32)
    # Planes first, one interleaving copy at the end: three strided channel writes cost more.
    planes = torch.empty((B, 3, H, W), device=depth.device, dtype=torch.float32)
    for i in range(3):
        a = (T[:, i, 0:1] * xn + T[:, i, 2:3]).view(B, 1, W)
        b = (T[:, i, 1:2] * yn).view(B, H, 1)
        p = planes[:, i]
        torch.add(a, b, out=p)
        p.mul_(z)
        p.addcmul_(m, T[:, i, 3].view(B, 1, 1))  # + t_i where valid, so invalid points stay 0
    pts = torch.empty((B, H, W, 3), device=depth.device, dtype=torch.float32)
    pts.copy_(planes.permute(0, 2, 3, 1))
    return pts, valid


def _ray_frames(c2w: torch.Tensor, ref_c2w: torch.Tensor | None,
                convention: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``R`` (B, 3, 3), ``t`` (B, 3) of ``inv(ref_c2w) @ c2w`` (float64, then float32) and
    ``s = R^T o`` (B, 3) float32 with ``o = t`` (release) or 0 (correct)."""
    T = c2w.to(torch.float64)
    if ref_c2w is not None:
        T = torch.linalg.inv(ref_c2w.to(torch.float64)) @ T
    R, t = T[:, :3, :3], T[:, :3, 3]
    o = t if convention == "release" else torch.zeros_like(t)
    # R^T o written out (not a batched matmul), so the numpy twin rounds identically
    s = (R[:, 0, :] * o[:, 0:1] + R[:, 1, :] * o[:, 1:2] + R[:, 2, :] * o[:, 2:3]).to(torch.float32)
    return R.to(torch.float32), t.to(torch.float32), s


def ray_map_torch(K: torch.Tensor, c2w: torch.Tensor, ref_c2w: torch.Tensor | None, hw: tuple[int, int],
                  convention: str = "release") -> torch.Tensor:
    """(B, H, W, 6) float32 ray maps relative to ``ref_c2w``; conventions as
    :func:`cut3r_data.sampling.views.ray_map` (``"release"``: the ray is moved like a point, CUT3R
    issue #90; ``"correct"``: rotated only).

    ``T = inv(ref_c2w) @ c2w`` is formed in float64 (``ref_c2w=None`` = identity, i.e. ``c2w`` is
    already relative); origin = T's translation; direction ``R d + o`` with ``d = K^-1 [u, v, 1]``
    and ``o = t`` (release) or 0 (correct), normalised by ``|d + R^T o|`` (equal, R a rotation).
    """
    if convention not in ("release", "correct"):
        raise ValueError(f"convention must be 'release' or 'correct', got {convention!r}")
    H, W = int(hw[0]), int(hw[1])
    B = K.shape[0]
    R32, t32, s = _ray_frames(c2w, ref_c2w, convention)
    xn, yn = _normalised_grid(K, H, W)
    ex, ey, ez = xn + s[:, 0:1], yn + s[:, 1:2], 1.0 + s[:, 2:3]  # (B, W), (B, H), (B, 1)
    inv = (ex * ex).view(B, 1, W) + (ey * ey + ez * ez).view(B, H, 1)
    inv.clamp_(min=1e-24).rsqrt_()
    # Six planes (origin, direction), then one interleaving copy: six strided channel writes
    # cost ~3x more on the CPU.
    planes = torch.empty((B, 6, H, W), device=K.device, dtype=torch.float32)
    planes[:, :3] = t32.view(B, 3, 1, 1)
    for i in range(3):
        a = (R32[:, i, 0:1] * ex + R32[:, i, 2:3] * ez).view(B, 1, W)
        b = (R32[:, i, 1:2] * ey).view(B, H, 1)
        p = planes[:, 3 + i]
        torch.add(a, b, out=p)
        p.mul_(inv)
    out = torch.empty((B, H, W, 6), device=K.device, dtype=torch.float32)
    out.copy_(planes.permute(0, 2, 3, 1))
    return out


# ------------------------------------------------------------------------------ views


def complete_arrays(img_u8: torch.Tensor, jitter_params: torch.Tensor, jitter_order: torch.Tensor,
                    depth: torch.Tensor, K: torch.Tensor, c2w: torch.Tensor, ref_c2w: torch.Tensor | None,
                    raymap_convention: str = "release", *, backend: str = "auto") -> dict[str, torch.Tensor]:
    """The per-pixel tensors of B views of one resolution: ``img`` (B, 3, H, W) float32 in [-1, 1]
    (jittered), ``pts3d`` (B, H, W, 3), ``valid_mask``, ``sky_mask`` (B, H, W) bool, ``ray_map``
    (B, H, W, 6) relative to ``ref_c2w`` (None = ``c2w`` is relative already).

    ``backend``: ``"cpu"`` (CPU tensors only: OpenCV jitter, then the fused numba kernels of
    :mod:`cut3r_data.kernels`, view by view, ~3x faster on one thread), ``"torch"`` (batched tensor
    ops on any device), ``"auto"`` = ``"cpu"`` for CPU tensors, ``"torch"`` elsewhere. The two give
    the same geometry and model image bit for bit (the same float32 operations in the same
    order); jitter as :func:`jitter_torch` says.
    """
    if backend not in ("auto", "cpu", "torch"):
        raise ValueError(f"backend must be 'auto', 'cpu' or 'torch', got {backend!r}")
    on_cpu = img_u8.device.type == "cpu" and depth.device.type == "cpu"
    if backend == "cpu" and not on_cpu:
        raise ValueError("the 'cpu' backend needs CPU tensors")
    if backend == "cpu" or (backend == "auto" and on_cpu):
        return _complete_cpu(img_u8, jitter_params, jitter_order, depth, K, c2w, ref_c2w, raymap_convention)
    pts, valid = pointmap_torch(depth, K, c2w)
    H, W = depth.shape[-2:]
    return {"img": model_image_torch(jitter_torch(img_u8, jitter_params, jitter_order, backend="torch")),
            "pts3d": pts, "valid_mask": valid, "sky_mask": depth < 0,
            "ray_map": ray_map_torch(K, c2w, ref_c2w, (H, W), raymap_convention)}


#: ``float32(v) * float32(1 / 127.5) - 1`` per uint8 level: the model image of :func:`model_image_torch`.
_MODEL_LUT = np.arange(256, dtype=np.float32) * np.float32(1.0 / 127.5) - np.float32(1.0)
_MODEL_LUT.setflags(write=False)


def _complete_cpu(img_u8: torch.Tensor, params: torch.Tensor, order: torch.Tensor, depth: torch.Tensor,
                  K: torch.Tensor, c2w: torch.Tensor, ref_c2w: torch.Tensor | None,
                  convention: str) -> dict[str, torch.Tensor]:
    """:func:`complete_arrays` on CPU tensors: :func:`complete_numpy` into torch-owned outputs."""
    if img_u8.dtype != torch.uint8 or img_u8.ndim != 4 or img_u8.shape[-1] != 3:
        raise ValueError(f"img_u8 must be (N, H, W, 3) uint8, got {tuple(img_u8.shape)} {img_u8.dtype}")
    B, H, W = depth.shape
    out = {"img": torch.empty((B, 3, H, W), dtype=torch.float32),
           "pts3d": torch.empty((B, H, W, 3), dtype=torch.float32),
           "valid_mask": torch.empty((B, H, W), dtype=torch.bool),
           "sky_mask": torch.empty((B, H, W), dtype=torch.bool),
           "ray_map": torch.empty((B, H, W, 6), dtype=torch.float32)}
    complete_numpy(img_u8.contiguous().numpy(), params.numpy(), order.numpy(),
                   depth.to(torch.float32).contiguous().numpy(), K.numpy(), c2w.numpy(),
                   None if ref_c2w is None else ref_c2w.numpy(), convention,
                   out={k: v.numpy() for k, v in out.items()})
    return out


def _ray_frames_numpy(c2w: np.ndarray, ref_c2w: np.ndarray | None,
                      convention: str) -> tuple[np.ndarray, np.ndarray]:
    """numpy twin of :func:`_ray_frames` (float64, then float32): ``[R | t]`` (B, 3, 4) of
    ``inv(ref_c2w) @ c2w`` and ``s = R^T o`` (B, 3)."""
    T = np.asarray(c2w, np.float64)
    if ref_c2w is not None:
        T = np.linalg.inv(np.asarray(ref_c2w, np.float64)) @ T
    R, t = T[:, :3, :3], T[:, :3, 3]
    o = t if convention == "release" else np.zeros_like(t)
    s = R[:, 0, :] * o[:, 0:1] + R[:, 1, :] * o[:, 1:2] + R[:, 2, :] * o[:, 2:3]  # R^T o, as _ray_frames
    return np.ascontiguousarray(T[:, :3, :4], dtype=np.float32), s.astype(np.float32)


def complete_numpy(img_u8: np.ndarray, params: np.ndarray, order: np.ndarray, depth: np.ndarray,
                   K: np.ndarray, c2w: np.ndarray, ref_c2w: np.ndarray | None, convention: str = "release",
                   *, out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """The CPU completion of B views, on numpy arrays (no torch): view by view (each view's working
    set stays in cache), the OpenCV jitter with its trailing lookup table folded into the
    model-image table, then the numba kernels of :mod:`cut3r_data.kernels` for the model image,
    pointmap, masks and ray map. Shapes and keys as :func:`complete_arrays`; ``out`` = arrays to
    fill (allocated when None)."""
    from cut3r_data import kernels  # numba: imported only when used

    if convention not in ("release", "correct"):
        raise ValueError(f"convention must be 'release' or 'correct', got {convention!r}")
    B, H, W = depth.shape
    if out is None:
        out = {"img": np.empty((B, 3, H, W), np.float32), "pts3d": np.empty((B, H, W, 3), np.float32),
               "valid_mask": np.empty((B, H, W), np.bool_), "sky_mask": np.empty((B, H, W), np.bool_),
               "ray_map": np.empty((B, H, W, 6), np.float32)}
    Kf = np.asarray(K, np.float32)
    Tp = np.ascontiguousarray(np.asarray(c2w)[:, :3, :4], dtype=np.float32)
    Tr, s32 = _ray_frames_numpy(c2w, ref_c2w, convention)
    u = np.arange(W, dtype=np.float32)
    v = np.arange(H, dtype=np.float32)
    pr, od = np.asarray(params).tolist(), np.asarray(order).tolist()
    dep = np.ascontiguousarray(depth, dtype=np.float32)
    for i in range(B):
        j = Jitter(*pr[i], order=tuple(JITTER_OPS[k] for k in od[i]))
        x, lut = jitter_deferred(img_u8[i], j)
        kernels.lut_planes(np.ascontiguousarray(x), _MODEL_LUT if lut is None else _MODEL_LUT[lut], out["img"][i])
        xn = (u - Kf[i, 0, 2]) / Kf[i, 0, 0]
        yn = (v - Kf[i, 1, 2]) / Kf[i, 1, 1]
        kernels.pointmap_rows(dep[i], xn, yn, Tp[i], out["pts3d"][i], out["valid_mask"][i], out["sky_mask"][i])
        kernels.ray_map_rows(xn, yn, Tr[i], s32[i], out["ray_map"][i])
    return out


def complete_view_numpy(view: dict[str, Any], raymap_convention: str = "release") -> dict[str, Any]:
    """Complete one lean (unbatched, numpy) view dict in place on the CPU and return it: what a
    loader worker runs for ``lean=False`` (:func:`complete_numpy`, the code :func:`finish_views`
    runs on CPU tensors). ``camera_pose`` must be relative to view 0 (ray maps are taken relative
    to the identity)."""
    img = view.pop("img_u8")[None]
    params = view.pop("jitter_params")[None]
    order = view.pop("jitter_order")[None]
    done = complete_numpy(img, params, order, view["depthmap"][None], view["camera_intrinsics"][None],
                          view["camera_pose"][None], None, raymap_convention)
    view.update({k: a[0] for k, a in done.items()})
    return view


def finish_views(batch: list[dict[str, Any]], device: torch.device | str | None = None, *,
                 raymap_convention: str = "release", non_blocking: bool = True,
                 backend: str = "auto", max_images_per_call: int = 64) -> list[dict[str, Any]]:
    """Move a lean batch (``views.collate_views`` of lean views) to ``device`` and complete it.

    Adds ``img`` (B, 3, H, W) float32 in [-1, 1] (jittered), ``pts3d`` (B, H, W, 3),
    ``valid_mask``, ``sky_mask`` (B, H, W) bool and ``ray_map`` (B, H, W, 6) relative to view 0
    (``inv(view0 camera_pose) @ camera_pose``, an identity product for this project's relative
    poses); removes the lean-only keys. Views that are already complete are only moved.

    ``backend`` as :func:`complete_arrays`. Where it resolves to torch (any device but the CPU),
    the lean views of one resolution (all of them, in this project's batches) are completed in
    one call over their concatenation, and each view's outputs are consecutive slices of the
    shared result tensors: one set of kernel launches per batch instead of one per view position
    (16x fewer torch ops at 512x384 with 16 views; ``python -m bench.loader`` counts them), every
    value what a call per view gives (tests). A call takes whole view positions up to
    ``max_images_per_call`` images (at least one position): the torch backend's temporaries peak
    at ~78 bytes per pixel of a call (0.93 GB for 64 images at 512x384, measured as the peak
    resident memory over the outputs on CPU tensors), freed before the training step. The
    CPU backend works view by view anyway, so there each view keeps its own call (concatenating
    would only add a copy).
    """
    out: list[dict[str, Any]] = []
    calls: list[list[dict[str, Any]]] = []  # the views of each complete_arrays call
    filling: dict[tuple, list[dict[str, Any]]] = {}  # per (shape, device): the call still taking views
    for view in batch:
        v = {k: (t.to(device, non_blocking=non_blocking) if isinstance(t, torch.Tensor) and device is not None
                 else t) for k, t in view.items()}
        out.append(v)
        if "img_u8" not in v:
            continue
        img = v["img_u8"]
        cpu = backend == "cpu" or (backend == "auto" and img.device.type == "cpu")
        key = (tuple(img.shape), str(img.device))
        call = None if cpu else filling.get(key)
        if call is None or (len(call) + 1) * img.shape[0] > max_images_per_call:
            call = filling[key] = []
            calls.append(call)
        call.append(v)
    if not out:
        return out
    ref = out[0]["camera_pose"]
    for vs in calls:
        def cat(key: str, vs=vs) -> torch.Tensor:
            return vs[0][key] if len(vs) == 1 else torch.cat([v[key] for v in vs])

        refs = ref if len(vs) == 1 else ref.repeat(len(vs), 1, 1)
        done = complete_arrays(cat("img_u8"), cat("jitter_params"), cat("jitter_order"), cat("depthmap"),
                               cat("camera_intrinsics"), cat("camera_pose"), refs, raymap_convention,
                               backend=backend)
        b = vs[0]["img_u8"].shape[0]
        for i, v in enumerate(vs):
            for k in _LEAN_KEYS:
                del v[k]
            v.update({k: t[i * b:(i + 1) * b] for k, t in done.items()})
    return out
