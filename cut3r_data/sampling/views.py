"""From a decoded frame to one model-ready view dict: crop / resize, colour jitter, pointmaps,
ray maps, and batching.

Every function here is pure (no global state); the random ones take an explicit
``rng: np.random.Generator``. Conventions are the schema's (:mod:`cut3r_data.store.schema`): planar depth
(``> 0`` valid, ``0`` invalid, ``-1`` sky), intrinsics in the OpenCV pixel-centre convention (integer
pixel ``u`` is centred at ``x = (u - cx) z / fx``, so the image spans ``[-0.5, W - 0.5]``),
camera-to-world 4x4 poses with OpenCV axes (x right, y down, z forward).

Pipeline of :func:`make_view` (one view)::

    frame --crop_resize--> (rgb, depth, K, masks, cam_rot)   # geometry-preserving
          --pose @ cam_rot--> camera_pose                     # identity for single-view data
          --apply_jitter / to_model_image--> img (3, H, W) in [-1, 1]
          --pointmap--> pts3d, valid_mask;  sky_mask = depth < 0
          --ray_map (relative to view 0)--> ray_map (H, W, 6)

Crop / resize (:func:`crop_resize`)
-----------------------------------
1. **Principal-point-centred crop**: the largest window whose pixel-centre-convention centre is the
   principal point rounded to the nearest *half* pixel (so ``cx' ~= (w' - 1) / 2`` afterwards).
   The release rounds ``cx`` to an integer and keeps ``min(cx, W - cx)`` on each side, so its
   window can sit half a pixel off the principal point and, for a perfectly centred
   ``cx = (W - 1) / 2`` that rounds down, drops a column; rounding to the half pixel is the exact
   version of the same idea (a centred principal point keeps the whole image). K is shifted by the
   integer crop origin (exact).
2. **Random zoom** (aug_crop): when ``aug_crop > 1`` one integer ``k`` uniform in
   ``[0, aug_crop - 1]`` is added to both the target width and height (a zoom, not a random crop
   position). Pass ``zoom=k`` (e.g. from :func:`draw_zoom`) to share one draw over a sequence.
3. **Rescale** by ``s = max(W_t / w, H_t / h)`` to ``floor(w s) x floor(h s)`` (never below the
   target), K scaled exactly by the actual per-axis factors
   (:func:`cut3r_data.geometry.scale_intrinsics`), then
4. **centre crop** to exactly ``(W, H)``; K is shifted by the integer crop origin.

   Steps 3 and 4 define the output grid (its K); the pixels are resampled at exactly that grid.
   RGB: bilinear (``cv2.INTER_LINEAR``) for ``0.5 <= s < 1``, the small reductions that follow
   preprocessing's own area downscale; ``cv2.INTER_CUBIC`` when enlarging; and for ``s < 0.5`` an
   anti-aliased reduction: ``cv2.INTER_AREA`` (an exact box mean) when both factors are
   integers, otherwise an integer ``m``-fold box filter (``m`` = the integer part of each axis'
   reduction factor) of only the source window the output needs, then a bilinear
   ``cv2.warpAffine`` that evaluates only the ``(W, H)`` output pixels at the exact
   output-to-source map derived from the two Ks (``x_src = (x - cx') fx / fx' + cx``), a remaining
   reduction of at most 1.5x (~5x cheaper than a fractional ``INTER_AREA`` of the whole image, and
   a little softer). Depth and masks use ``cv2.INTER_NEAREST_EXACT`` (no mixing across depth
   edges, and each output pixel takes the source pixel containing its centre, which is what the
   rescaled K says). The bilinear, bicubic and nearest cases resize the whole image and crop:
   measured with OpenCV 4.14 on one thread, that is faster than evaluating only the output pixels
   (warpAffine costs ~1.6x more per pixel bilinear, ~6x bicubic; numpy separable indexing ~1.7x
   more than nearest resize) because the crop discards little.

Portrait / landscape decision (fixes a release quirk): the release (``_crop_resize_if_necessary``
in ``src/dust3r/datasets/base/base_multiview_dataset.py``) removed DUSt3R's orientation
handling, so a portrait target (e.g. 288x512) on a landscape source keeps a thin centre strip (~42 % of a 4:3 image) and a landscape target on a portrait source
likewise. Here, when the target and the (pp-cropped) source have opposite orientations (one has
``W < H``, the other ``W > H``) and ``allow_rotate_crop`` is True, the source image, depth and
masks are **rotated 90 degrees clockwise** first (only when that keeps at least
:data:`MIN_ROTATE_GAIN` = 1.1x more source pixels, i.e. both have long side / short side >= ~1.049:
a 119x120 window is not rolled for a 1 % gain; a 4:3 source for a 288x512 target keeps 75 %
instead of 42 %). The direction is fixed (deterministic): the top of the image goes to the right.
This is exactly a camera rolled by 90 degrees about its optical axis: depth is unchanged,
K becomes ``[[fy, 0, h - 1 - cy], [0, fx, cx], [0, 0, 1]]``, and the camera pose must become
``cam_to_world @ R_rot`` with ``R_rot = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]`` (returned as
:attr:`Cropped.cam_rot`; :func:`make_view` applies it), so world pointmaps are unchanged. The
batch keeps its shared resolution (all views of a batch have one (W, H)), which is why the image
rotates rather than the target. Square targets (224x224) and square sources are never rotated:
the centre square crop is kept, since nothing better exists without distortion.

Colour jitter (:func:`draw_jitter`, :func:`apply_jitter`)
--------------------------------------------------------
One :class:`Jitter` per sample (all views share it, like the release's ``SeqColorJitter``, CUT3R
release ``src/dust3r/datasets/utils/transforms.py``): brightness, contrast and saturation factors
uniform in [0.5, 1.5], hue shift uniform in [-0.1, 0.1] (fraction of the hue circle), and a
uniformly random order of the four ops. The ops are applied in uint8 the way torchvision's
``ColorJitter`` does on a PIL image (torchvision ``transforms.functional.adjust_*``, which call
``PIL.ImageEnhance`` and PIL's HSV conversion):

* brightness ``floor(f v)`` and contrast ``floor(m + f (v - m))`` (``m`` = the image's mean grey
  level, rounded) are PIL blends with a black / mean-grey image, truncated and clipped: both are
  256-entry lookup tables (``cv2.LUT``);
* saturation ``floor(g + f (v - g))`` blends with the per-pixel grey image ``g``
  (``cv2.addWeighted`` with a -0.5 bias, so its rounding becomes PIL's truncation);
* hue adds a shift, wrapping, to the uint8 hue channel of OpenCV's full-range HSV
  (``cv2.COLOR_RGB2HSV_FULL`` and back).

Remaining differences from the release (the tests bound the mean absolute difference to
torchvision-on-PIL at 2 grey levels; measured 0.0-0.45 on a real TartanAir frame): the parameters
come from the sample's numpy generator instead of torch's global one (same distributions); the grey
image uses OpenCV's weights (0.299, 0.587, 0.114 in 15-bit fixed point) instead of PIL's (16-bit);
the hue channel has 256 steps per turn (PIL: 255, and torchvision truncates ``hue * 255``) and the
shift is ``round(256 hue)`` steps; OpenCV's HSV conversion rounds where PIL's truncates; a hue shift
that rounds to zero steps skips the HSV round trip (torchvision always converts, a lossy round
trip of up to a few grey levels).

Poses: relative to view 0, formed in float64
-------------------------------------------
Every pose of a sample is expressed in view 0's camera frame (after its crop rotation):
``camera_pose = inv(ref) @ cam_to_world`` is formed in float64 from the float64 world poses
(:func:`relative_pose`) before the cast to float32, and ``pts3d`` and ``ray_map`` are in that
frame. The release keeps the dataset's world frame in float32, where a scene 1e4 m from the origin
(Waymo, MegaDepth) only resolves ~1 mm; every CUT3R loss term is invariant to the choice of world
frame (the release's loss itself moves the points into view 0's frame). The float64 world pose of
view 0 is kept as ``ref_cam_to_world`` (pass it as ``ref_cam_to_world=`` for the later views).

Pointmaps and masks
-------------------
``pts3d`` is the pointmap of the integer pixel grid in view 0's frame; ``valid_mask = depth > 0`` and all
coordinates finite; ``sky_mask = depth < 0``. Points of invalid pixels are set to 0 (the release
leaves back-projections of the 0 / -1 depths there): never read them without ``valid_mask``.
A frame's stored ``valid_mask`` (when present) is AND-ed into ``valid_mask`` and the depth outside it
is set to 0, so ``depthmap``, ``pts3d`` and ``valid_mask`` agree.

Camera-only frames (no depth) get ``depthmap`` and ``pts3d`` all zeros and ``valid_mask`` /
``sky_mask`` all False; losses must read ``camera_only`` and skip every depth / pointmap term for
those views (only pose terms apply). Single-view frames get ``camera_pose`` = identity, also after a
crop rotation, so their pointmap is the (rotated) camera-frame pointmap.

Ray map
-------
``ray_map`` holds ``[origin(3), direction(3)]`` per pixel in view 0's camera frame, with ``T`` the
relative pose ``camera_pose``. ``convention="release"`` reproduces CUT3R issue #90
(github.com/CUT3R/CUT3R/issues/90; the released checkpoints were trained with it): the back-projected ray ``K^-1 [u, v, 1]`` is treated as
a homogeneous *point* ``[d, 1]``, transformed by the full T (rotation and translation), then
normalised. ``convention="correct"`` rotates the ray only. Both agree for view 0 (T = identity).
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cut3r_data.imageio import cv2
from cut3r_data.geometry import scale_intrinsics
from cut3r_data.store.schema import SKY_DEPTH

__all__ = [
    "JITTER_OPS",
    "R_ROT_CW",
    "MIN_ROTATE_GAIN",
    "MAX_BILINEAR_REDUCTION",
    "Cropped",
    "Jitter",
    "draw_zoom",
    "crop_resize",
    "reduced_decode_scale",
    "pose_after_crop",
    "relative_pose",
    "hue_shift_u8",
    "draw_jitter",
    "apply_jitter",
    "jitter_deferred",
    "to_model_image",
    "pointmap",
    "ray_map",
    "make_view",
    "collate_views",
    "DepthRules",
    "far_threshold",
]

#: Camera rotation of a 90-degree clockwise image rotation: ``X_old = R_ROT_CW @ X_new``, so the new
#: camera-to-world is ``cam_to_world @ [[R_ROT_CW, 0], [0, 1]]``.
R_ROT_CW = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
R_ROT_CW.setflags(write=False)
#: A crop rotation is used only if it keeps at least this factor more source pixels than the plain
#: crop, i.e. when both the source and the target have long side / short side >= ~1.049.
MIN_ROTATE_GAIN = 1.1
#: Largest reduction left to bilinear resampling after a reduced JPEG decode (:func:`reduced_decode_scale`).
MAX_BILINEAR_REDUCTION = 1.5
#: Names of the four colour-jitter ops; :attr:`Jitter.order` is a permutation of them.
JITTER_OPS = ("brightness", "contrast", "saturation", "hue")
#: Bias that turns OpenCV's rounding saturate_cast into PIL's truncation (floor) for values >= 0.
_FLOOR_BIAS = -0.5 + 2.0**-10


# ------------------------------------------------------------------------------ crop / resize


@dataclass(frozen=True, eq=False)
class Cropped:
    """Result of :func:`crop_resize` (unpacks as ``rgb, depth, K, masks, cam_rot``).

    Attributes:
        rgb: (H, W, 3) uint8, H, W = the target resolution.
        depth: (H, W) float32 planar depth (same units; 0 invalid, -1 sky), or None if none given.
        K: (3, 3) float64 intrinsics of the output image, pixel-centre convention.
        masks: dict name -> (H, W) bool, the same keys as the input masks (empty when none given).
        cam_rot: (3, 3) float64 camera rotation from the 90-degree crop rotation (identity when not
            rotated): the output image's camera pose is ``cam_to_world @ [[cam_rot, 0], [0, 1]]``
            (see :func:`pose_after_crop`).
        zoom: the aug_crop zoom k that was used (pixels added to target W and H).
        rotated: True when the source was rotated 90 degrees clockwise.
    """

    rgb: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray
    masks: dict[str, np.ndarray] = field(default_factory=dict)
    cam_rot: np.ndarray = field(default_factory=lambda: np.eye(3))
    zoom: int = 0
    rotated: bool = False

    def __iter__(self) -> Iterator[Any]:
        return iter((self.rgb, self.depth, self.K, self.masks, self.cam_rot))


def draw_zoom(rng: np.random.Generator, aug_crop: int = 16) -> int:
    """The aug_crop zoom: an integer uniform in [0, aug_crop - 1], or 0 when ``aug_crop <= 1``.

    Draw it once and pass it as ``zoom=`` to share one zoom over all views of a sequence.
    """
    if aug_crop <= 1:
        return 0
    return int(rng.integers(0, int(aug_crop)))


def pose_after_crop(cam_to_world: np.ndarray, cam_rot: np.ndarray) -> np.ndarray:
    """(4, 4) float64 camera-to-world of the cropped image: ``cam_to_world @ [[cam_rot, 0], [0, 1]]``."""
    R4 = np.eye(4)
    R4[:3, :3] = cam_rot
    return np.asarray(cam_to_world, np.float64) @ R4


def _pp_window(K: np.ndarray, w: int, h: int) -> tuple[int, int, int, int]:
    """(left, top, right, bottom) of the largest window centred on the half-pixel-rounded pp."""
    out = []
    for c, n, axis in ((K[0, 2], w, "cx"), (K[1, 2], h, "cy")):
        c2 = math.floor(2.0 * float(c) + 0.5)  # 2 * (pp rounded to the nearest half pixel)
        lo = max(0, c2 + 1 - n)
        hi = c2 + 1 - lo
        if not (0 <= lo < hi <= n):
            raise ValueError(f"principal point {axis}={float(c):.2f} lies outside the image "
                             f"(size {n}): no principal-point-centred crop exists")
        out.append((lo, hi))
    (l, r), (t, b) = out
    return l, t, r, b


def _rotate_cw(a: np.ndarray) -> np.ndarray:
    """C-contiguous 90-degree clockwise rotation, bit-identical to ``np.rot90(a, k=-1)``.

    ``cv2.rotate`` is ~10x faster than numpy's strided copy of the rotated view (bool goes through
    a uint8 view, which OpenCV moves byte for byte).
    """
    if a.dtype in _BIT_VIEWS:
        return cv2.rotate(a.view(_BIT_VIEWS[a.dtype]), cv2.ROTATE_90_CLOCKWISE).view(a.dtype)
    return cv2.rotate(a, cv2.ROTATE_90_CLOCKWISE)


#: Arrays OpenCV cannot move by value are moved as unsigned integers of the same size (bit-exact).
_BIT_VIEWS = {np.dtype(np.bool_): np.uint8, np.dtype(np.float16): np.uint16}


def _nearest_crop(a: np.ndarray, size: tuple[int, int], x0: int, y0: int, W: int,
                  H: int) -> np.ndarray:
    """Pixel-centre-exact nearest resize of an (h, w) float, float16 or bool array to ``size`` = (nw, nh),
    then the (W, H) window at (x0, y0); C-contiguous.

    ``cv2.INTER_NEAREST_EXACT`` of the whole array is kept on purpose: it is ~1.5-2x faster than
    evaluating only the (W, H) output (numpy ``take`` with separable indices, or
    ``cv2.warpAffine`` nearest), and the alternatives pick a different source pixel where an
    output centre falls exactly on a source pixel edge (OpenCV's fixed-point rounding sends some
    ties to the lower pixel; ``floor(x + 0.5)`` and warpAffine send them up).
    """
    dtype = a.dtype
    if a.shape[1] != size[0] or a.shape[0] != size[1]:
        a = cv2.resize(a.view(_BIT_VIEWS[dtype]) if dtype in _BIT_VIEWS else a, size,
                       interpolation=cv2.INTER_NEAREST_EXACT).view(dtype)
    return np.ascontiguousarray(a[y0:y0 + H, x0:x0 + W])


def _area_then_linear(rgb: np.ndarray, A: tuple[float, float, float, float], W: int,
                      H: int) -> np.ndarray:
    """(H, W, 3) uint8 anti-aliased reduction of ``rgb`` (h, w, 3) by more than 2x, sampled at the
    exact affine map ``x_src = A[0] x_out + A[1]``, ``y_src = A[2] y_out + A[3]`` (pixel-centre
    coordinates; ``A[0], A[2] > 2`` are the reduction factors).

    Two cheap passes that only touch the source window the output needs: an integer ``m``-fold box
    filter (``cv2.INTER_AREA`` at an integer factor, ``m = floor(factor)`` per axis, over whole
    ``m x m`` blocks of the window), whose block ``i`` is centred at source ``a + m i + (m - 1) / 2``,
    then ``cv2.warpAffine`` bilinear (``BORDER_REPLICATE``) of the block image at the output pixel
    centres mapped into block coordinates, a remaining reduction of at most 1.5x. Both stages are
    exact on linear intensity ramps, so the sample positions are exactly the affine map (the K of
    :func:`crop_resize`). Where the window reaches the source edge and the source size is not a
    multiple of ``m``, the last partial block is left out and the outermost samples replicate the
    last whole block (an edge-only filter difference, no shift).
    """
    h, w = rgb.shape[:2]
    Mrows, win = [], []
    for (f, b, n_out, n_src) in ((A[0], A[1], W, w), (A[2], A[3], H, h)):
        m = max(1, int(math.floor(f + 1e-9)))
        lo, hi = b, f * (n_out - 1) + b  # source coordinates of the first / last output centre
        a = min(max(0, math.floor(lo - (m - 1) / 2)), n_src - m)
        n = max(1, min((n_src - a) // m, math.ceil((hi - a + (m + 1) / 2) / m)))
        win.append((a, m, n))
        Mrows.append((f / m, (b - a - (m - 1) / 2) / m))
    (ax, mx, nx), (ay, my, ny) = win
    blocks = cv2.resize(rgb[ay:ay + my * ny, ax:ax + mx * nx], (nx, ny),
                        interpolation=cv2.INTER_AREA)
    M = np.array([[Mrows[0][0], 0.0, Mrows[0][1]], [0.0, Mrows[1][0], Mrows[1][1]]])
    return cv2.warpAffine(blocks, M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def _rotates(w: int, h: int, Wt: int, Ht: int, allow: bool) -> bool:
    """Whether :func:`crop_resize` rotates a (w, h) pp-cropped source for a (Wt, Ht) target:
    orientations differ and rotating keeps ``exp(2 min(|ln(w/h)|, |ln(Wt/Ht)|))`` >=
    :data:`MIN_ROTATE_GAIN` times more source pixels (near-square sources are left alone)."""
    gain = math.exp(2 * min(abs(math.log(w / h)), abs(math.log(Wt / Ht))))
    return bool(allow and (Wt - Ht) * (w - h) < 0 and gain >= MIN_ROTATE_GAIN)


def reduced_decode_scale(stored_wh: tuple[int, int], K: np.ndarray, resolution: tuple[int, int], *,
                         aug_crop: int = 16, allow_rotate_crop: bool = True) -> int:
    """The largest libjpeg DCT reduction ``S`` in (8, 4, 2) at which :func:`crop_resize` of an
    image of ``stored_wh`` = (W0, H0) with intrinsics ``K`` to ``resolution`` samples the reduced
    image at a spacing between 1 and :data:`MAX_BILINEAR_REDUCTION` reduced pixels for every
    aug_crop zoom (1 when none qualifies): never enlarged, never aliased more than the full
    path's bilinear step. 224x224 from 640x480 gives 2 (spacing 2.0-2.14 stored pixels). The
    reduced decode skips part of the inverse DCT and colour conversion (not the entropy decoding),
    and the libjpeg reduction is itself a low-pass of the S x S blocks."""
    l, t, r, b = _pp_window(np.asarray(K, np.float64), int(stored_wh[0]), int(stored_wh[1]))
    w, h = r - l, b - t
    Wt, Ht = int(resolution[0]), int(resolution[1])
    if _rotates(w, h, Wt, Ht, allow_rotate_crop):
        w, h = h, w
    k = max(int(aug_crop) - 1, 0)
    s_hi = max((Wt + k) / w, (Ht + k) / h)  # the largest rescale factor any zoom gives
    s_lo = max(Wt / w, Ht / h)  # and the smallest (zoom 0)
    for S in (8, 4, 2):
        # Never enlarge the reduced image, and leave at most a 1.5x reduction to the bilinear
        # resampling (the full path box-filters larger ones): no more aliasing than the full path.
        if s_hi * S <= 1.0 and s_lo * S * MAX_BILINEAR_REDUCTION >= 1.0:
            return S
    return 1


def _reduced_sample(small: np.ndarray, S: int, K_src: np.ndarray, K: np.ndarray, origin: tuple[int, int],
                    h_before_rotation: int | None, W: int, H: int) -> np.ndarray:
    """(H, W, 3) uint8 of :func:`crop_resize`'s output grid sampled bilinearly from ``small``, the
    1/S decode of the full image: output pixel -> (pp-cropped, rotated) source pixel by the two Ks,
    undo the rotation (``u = v'``, ``v = h - 1 - u'``) and the crop origin, then full -> reduced
    pixel centres ``(x + 0.5) / S - 0.5``; one ``cv2.warpAffine`` over the output pixels only."""
    ax, ay = K_src[0, 0] / K[0, 0], K_src[1, 1] / K[1, 1]
    bx, by = K_src[0, 2] - K[0, 2] * ax, K_src[1, 2] - K[1, 2] * ay
    M = np.array([[ax, 0.0, bx], [0.0, ay, by]])
    if h_before_rotation is not None:
        M = np.array([M[1], [-M[0, 0], -M[0, 1], h_before_rotation - 1 - M[0, 2]]])
    M[0, 2] += origin[0]
    M[1, 2] += origin[1]
    M = (M + np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 0.5]])) / S - np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 0.5]])
    return cv2.warpAffine(small, M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def crop_resize(rgb: np.ndarray, depth: np.ndarray | None, K: np.ndarray, resolution: tuple[int, int],
                rng: np.random.Generator, *, aug_crop: int = 16,
                masks: Mapping[str, np.ndarray] | None = None, allow_rotate_crop: bool = True,
                zoom: int | None = None, rgb_scale: int = 1) -> Cropped:
    """Crop and resize an image with its depth, masks and intrinsics to exactly ``resolution``.

    Steps (see the module docstring): principal-point-centred crop, optional 90-degree rotation
    when target and source orientations differ, random zoom, rescale to cover the zoomed target,
    centre crop. Reductions below half size by a non-integer factor are resampled in one pass over
    the output pixels only (integer box filter of the needed source window, then bilinear at the
    exact K-derived map); the other cases resize the whole image and crop. Geometry is preserved
    exactly: back-projecting the output depth with the output K and
    ``pose_after_crop(cam_to_world, cam_rot)`` gives the same world points as the source pixels
    each output pixel was sampled from.

    Args:
        rgb: (H0, W0, 3) uint8 RGB.
        depth: (H0, W0) float32 (or float16, converted after the crop) planar depth (0 invalid,
            -1 sky), or None (camera-only).
        K: (3, 3) intrinsics in pixels, pixel-centre convention, zero skew.
        resolution: target ``(W, H)`` in pixels.
        rng: random generator (used only to draw the zoom when ``zoom`` is None and aug_crop > 1).
        aug_crop: zoom range; ``k`` uniform in [0, aug_crop - 1] pixels is added to W and H.
        masks: optional dict name -> (H0, W0) bool mask, resampled like depth.
        allow_rotate_crop: rotate the source 90 degrees clockwise when its orientation differs
            from the target's (portrait vs landscape; squares never rotate).
        zoom: a pre-drawn zoom k (:func:`draw_zoom`), overriding the draw.
        rgb_scale: 1, or the factor ``S`` (2, 4, 8) by which ``rgb`` was decoded reduced
            (libjpeg's DCT scaling, :func:`reduced_decode_scale`): ``rgb`` is then
            ``(ceil(H0 / S), ceil(W0 / S), 3)`` while ``depth``, ``masks`` and ``K`` describe the
            full ``(H0, W0)`` image (give ``depth`` or a mask so H0, W0 are known). The geometry
            is that of the full image; the output pixels are sampled bilinearly from the reduced
            image at the exact map (a reduced pixel ``i`` covers full pixels ``[S i, S i + S)``).

    Returns:
        :class:`Cropped` (rgb uint8 (H, W, 3), depth float32 (H, W) or None, K float64, masks,
        cam_rot (3, 3), zoom, rotated).

    Raises:
        ValueError: bad shapes, a non-positive resolution, or a principal point outside the image.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    H0, W0 = rgb.shape[:2]
    rgb_scale = int(rgb_scale)
    if rgb_scale != 1:
        full = depth if depth is not None else next(iter((masks or {}).values()), None)
        if rgb_scale not in (2, 4, 8) or full is None:
            raise ValueError(f"rgb_scale must be 1, 2, 4 or 8 and needs depth or a mask for the full size, "
                             f"got {rgb_scale}")
        H0, W0 = np.shape(full)[:2]
        if rgb.shape[:2] != (-(-H0 // rgb_scale), -(-W0 // rgb_scale)):
            raise ValueError(f"rgb {rgb.shape[:2]} is not the 1/{rgb_scale} decode of a {(H0, W0)} image")
    if depth is not None and np.shape(depth) != (H0, W0):
        raise ValueError(f"depth shape {np.shape(depth)} != image shape {(H0, W0)}")
    masks = dict(masks or {})
    for name, m in masks.items():
        if np.shape(m) != (H0, W0) or np.asarray(m).dtype != np.bool_:
            raise ValueError(f"mask {name!r} must be ({H0}, {W0}) bool, got {np.shape(m)} "
                             f"{np.asarray(m).dtype}")
    Wt, Ht = int(resolution[0]), int(resolution[1])
    if Wt < 1 or Ht < 1:
        raise ValueError(f"resolution must be positive (W, H), got {resolution}")
    K = np.array(K, np.float64)

    # 1. principal-point-centred crop
    l, t, r, b = _pp_window(K, W0, H0)
    if rgb_scale == 1:  # (a reduced rgb is sampled at the end, from the full-image geometry)
        rgb = rgb[t:b, l:r]
    if depth is not None:
        depth = np.asarray(depth)
        # float16 (the stored depth) is moved bit-exactly and converted after the crop: only the
        # kept pixels are converted.
        depth = (depth if depth.dtype == np.float16 else depth.astype(np.float32, copy=False))[t:b, l:r]
    masks = {k: np.asarray(m)[t:b, l:r] for k, m in masks.items()}
    K[0, 2] -= l
    K[1, 2] -= t
    h, w = b - t, r - l

    # 2. orientation: rotate 90 degrees clockwise when portrait/landscape disagree
    rotated = _rotates(w, h, Wt, Ht, allow_rotate_crop)
    cam_rot = np.eye(3)
    if rotated:
        # clockwise: new pixel (u', v') = old pixel (u = v', v = h - 1 - u')
        if rgb_scale == 1:
            rgb = _rotate_cw(rgb)
        depth = None if depth is None else _rotate_cw(depth)
        masks = {k: _rotate_cw(m) for k, m in masks.items()}
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        K = np.array([[fy, 0.0, h - 1 - cy], [0.0, fx, cx], [0.0, 0.0, 1.0]])
        cam_rot = R_ROT_CW.copy()
        h, w = w, h
    # (the pp-cropped views are passed to OpenCV as they are: it reads row-strided arrays in place)

    # 3. random zoom, then rescale so the image covers the zoomed target
    k_zoom = draw_zoom(rng, aug_crop) if zoom is None else int(zoom)
    if k_zoom < 0:
        raise ValueError(f"zoom must be >= 0, got {zoom}")
    Wz, Hz = Wt + k_zoom, Ht + k_zoom
    s = max(Wz / w, Hz / h)
    nw = max(Wz, math.floor(w * s + 1e-6))
    nh = max(Hz, math.floor(h * s + 1e-6))
    K_src = K.copy()
    if (nw, nh) != (w, h):
        K = scale_intrinsics(K, nw / w, nh / h)

    # 4. centre crop to exactly (Wt, Ht)
    x0, y0 = (nw - Wt) // 2, (nh - Ht) // 2
    K[0, 2] -= x0
    K[1, 2] -= y0
    if rgb_scale != 1:
        rgb = _reduced_sample(rgb, rgb_scale, K_src, K, (l, t), w if rotated else None, Wt, Ht)
    elif (nw, nh) == (w, h):
        rgb = np.ascontiguousarray(rgb[y0:y0 + Ht, x0:x0 + Wt])
    elif s < 0.5 and (w % nw or h % nh):
        # Large fractional reduction: integer box filter + bilinear, evaluated only for the
        # output pixels, at the exact map from output to source pixel centres (old K -> new K).
        ax = K_src[0, 0] / K[0, 0]
        ay = K_src[1, 1] / K[1, 1]
        A = (ax, K_src[0, 2] - K[0, 2] * ax, ay, K_src[1, 2] - K[1, 2] * ay)
        rgb = _area_then_linear(rgb, A, Wt, Ht)
    else:
        # Stored frames were downscaled with an area filter at preprocessing, so the loader's
        # resize is small: bilinear is alias-free enough down to half size and ~5x cheaper than
        # INTER_AREA at fractional scales; larger reductions by an integer factor keep the (fast,
        # exact box) area filter. cv2.resize of the whole image then a crop is faster than
        # evaluating only the output pixels (cv2.warpAffine costs ~1.6x more per pixel bilinear,
        # ~6x more bicubic), the crop wastes little.
        interp = cv2.INTER_AREA if s < 0.5 else (cv2.INTER_LINEAR if s < 1.0 else cv2.INTER_CUBIC)
        rgb = np.ascontiguousarray(
            cv2.resize(rgb, (nw, nh), interpolation=interp)[y0:y0 + Ht, x0:x0 + Wt])
    depth = None if depth is None else _nearest_crop(depth, (nw, nh), x0, y0, Wt, Ht)
    if depth is not None and depth.dtype == np.float16:
        from cut3r_data.kernels import f16_to_f32  # numba: imported only when used

        depth = f16_to_f32(depth)
    masks = {k: _nearest_crop(m, (nw, nh), x0, y0, Wt, Ht) for k, m in masks.items()}
    return Cropped(rgb=rgb, depth=depth, K=K, masks=masks, cam_rot=cam_rot, zoom=k_zoom,
                   rotated=rotated)


# ------------------------------------------------------------------------------ colour jitter


@dataclass(frozen=True)
class Jitter:
    """Colour-jitter parameters shared by every view of one sample.

    Attributes:
        brightness, contrast, saturation: multiplicative factors (1 = unchanged), drawn in [0.5, 1.5].
        hue: hue shift as a fraction of the hue circle (0 = unchanged), drawn in [-0.1, 0.1].
        order: the four op names of :data:`JITTER_OPS` in the order they are applied.
    """

    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0
    hue: float = 0.0
    order: tuple[str, ...] = JITTER_OPS

    def __post_init__(self) -> None:
        if sorted(self.order) != sorted(JITTER_OPS):
            raise ValueError(f"order must be a permutation of {JITTER_OPS}, got {self.order}")

    @classmethod
    def identity(cls) -> Jitter:
        return cls()


def draw_jitter(rng: np.random.Generator, *, brightness: float = 0.5, contrast: float = 0.5,
                saturation: float = 0.5, hue: float = 0.1) -> Jitter:
    """Draw one sample's jitter: factors uniform in [1 - x, 1 + x] (default [0.5, 1.5]), hue uniform
    in [-hue, hue] (default [-0.1, 0.1]) and a uniformly random order of the four ops."""
    b, c, s = rng.uniform([1 - brightness, 1 - contrast, 1 - saturation],
                          [1 + brightness, 1 + contrast, 1 + saturation])
    h = rng.uniform(-hue, hue)
    order = tuple(JITTER_OPS[i] for i in rng.permutation(4))
    return Jitter(float(b), float(c), float(s), float(h), order)


def _blend_lut(base: float, factor: float) -> np.ndarray:
    """(256,) uint8 table of PIL's ``Image.blend(solid(base), img, factor)`` per grey level:
    ``clip(floor(base + factor (v - base)), 0, 255)`` in float32 (PIL truncates, it does not round)."""
    v = np.arange(256, dtype=np.float32)
    y = np.float32(base) + np.float32(factor) * (v - np.float32(base))
    return np.clip(np.floor(y), 0, 255).astype(np.uint8)


def hue_shift_u8(hue: float) -> int:
    """The hue shift in units of the uint8 hue channel of OpenCV's full-range HSV (1/256 turn),
    ``round(256 hue) mod 256``."""
    return int(round(256.0 * float(hue))) % 256


def jitter_deferred(x: np.ndarray, j: Jitter) -> tuple[np.ndarray, np.ndarray | None]:
    """Jitter one (H, W, 3) uint8 image, leaving the trailing lookup tables unapplied.

    Returns ``(y, lut)``: the jittered image is ``cv2.LUT(y, lut)`` (``y`` itself when ``lut`` is
    None). Consecutive table ops are composed into one table (exact: uint8 -> uint8 maps), and a
    table that would be the last pass is handed back, so a caller that converts the image anyway
    (:func:`cut3r_data.sampling.finish.complete_arrays` on the CPU) folds it into that conversion.
    A contrast op needs the mean of its input, so it first applies any pending table. ``y`` may be
    ``x`` itself.
    """
    pending: np.ndarray | None = None

    def flush(img: np.ndarray) -> np.ndarray:
        nonlocal pending
        if pending is not None:
            img, pending = cv2.LUT(img, pending), None
        return img

    for op in j.order:
        if op == "brightness":
            if j.brightness != 1.0:
                tab = _blend_lut(0.0, j.brightness)
                pending = tab if pending is None else tab[pending]
        elif op == "contrast":
            if j.contrast != 1.0:
                x = flush(x)
                mean = int(cv2.mean(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY))[0] + 0.5)
                pending = _blend_lut(mean, j.contrast)
        elif op == "saturation":
            if j.saturation != 1.0:
                x = flush(x)
                s = float(j.saturation)
                grey = cv2.cvtColor(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
                # round(y - 0.5 + 2^-10) = floor(y) except within 2^-10 below an integer
                x = cv2.addWeighted(x, s, grey, 1.0 - s, _FLOOR_BIAS)
        elif (shift := hue_shift_u8(j.hue)) != 0:
            x = flush(x)
            hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV_FULL)
            h = hsv[..., 0]
            h += np.uint8(shift)  # uint8 wrap-around = rotation on the 256-step hue circle
            x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)
    return x, pending


def _jitter_one(x: np.ndarray, j: Jitter) -> np.ndarray:
    """Jitter one (H, W, 3) uint8 image (see :func:`apply_jitter`); may return ``x`` itself."""
    y, lut = jitter_deferred(x, j)
    return y if lut is None else cv2.LUT(y, lut)


def apply_jitter(imgs: np.ndarray, jitter: Jitter | None) -> np.ndarray:
    """Apply one jitter to all frames of a sequence, in uint8 as the release's PIL path does.

    Ops (see the module docstring): brightness and contrast are 256-entry lookup tables
    (PIL blends with a black / mean-grey image, truncated), saturation a per-pixel blend with the
    grey image (``cv2.addWeighted``, floored like PIL), hue a wrap-around shift of the uint8 hue
    channel of OpenCV's full-range HSV.

    Args:
        imgs: (N, H, W, 3) or (H, W, 3) uint8 RGB.
        jitter: the sample's :class:`Jitter`; None = no jitter.

    Returns:
        uint8 array of the same shape (a new array; ``imgs`` itself is never written). Contrast
        uses each image's own mean grey level; every other parameter is shared by all frames, so
        identical frames stay identical.
    """
    x = np.asarray(imgs)
    if x.dtype != np.uint8 or x.shape[-1] != 3 or x.ndim not in (3, 4):
        raise ValueError(f"imgs must be (N, H, W, 3) or (H, W, 3) uint8, got {x.shape} {x.dtype}")
    if jitter is None:
        return x.copy()
    if x.ndim == 3:
        out = _jitter_one(np.ascontiguousarray(x), jitter)
        return out.copy() if out is x else out
    return np.stack([_jitter_one(np.ascontiguousarray(f), jitter) for f in x])


def to_model_image(x: np.ndarray) -> np.ndarray:
    """(H, W, 3) or (N, H, W, 3) uint8 (or float in [0, 1]) -> float32 (3, H, W) or (N, 3, H, W) in
    [-1, 1] (ToTensor + Normalize(mean 0.5, std 0.5))."""
    x = np.asarray(x)
    x = x.astype(np.float32) / np.float32(255.0) if x.dtype == np.uint8 else x.astype(np.float32)
    y = np.moveaxis((x - np.float32(0.5)) / np.float32(0.5), -1, -3)
    return np.ascontiguousarray(y, dtype=np.float32)


# ------------------------------------------------------------------------------ geometry


def relative_pose(ref_cam_to_world: np.ndarray, cam_to_world: np.ndarray) -> np.ndarray:
    """(4, 4) float64 ``inv(ref) @ cam_to_world`` for rigid 4x4 poses, inverted in closed form
    (``[R^T, -R^T t]``) in float64."""
    ref = np.asarray(ref_cam_to_world, np.float64)
    T = np.asarray(cam_to_world, np.float64)
    Rt = ref[:3, :3].T
    out = np.eye(4)
    out[:3, :3] = Rt @ T[:3, :3]
    out[:3, 3] = Rt @ (T[:3, 3] - ref[:3, 3])
    return out


def pointmap(depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame pointmap of a planar depth map: the float64 reference of
    :func:`cut3r_data.sampling.finish.pointmap_torch` (the float32 kernel the views use).

    Camera frame ``X = ((u - cx) z / fx, (v - cy) z / fy, z)`` on the integer pixel grid, world
    ``R X + t``, computed in float64: the same formula as :func:`cut3r_data.geometry.backproject`
    (the tests check they agree), written out per component because a full-grid (N, 3) @ (3, 3)
    product is ~10x slower at 512x384.

    Args:
        depth: (H, W) planar depth (> 0 valid, 0 invalid, < 0 sky; non-finite = invalid).
        K: (3, 3) intrinsics, pixel-centre convention.
        cam_to_world: (4, 4) camera-to-world.

    Returns:
        ``pts3d`` (H, W, 3) float32 world points (0 where not valid) and ``valid`` (H, W) bool =
        depth > 0 and all three coordinates finite.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    H, W = depth.shape
    K = np.asarray(K, np.float64)
    T = np.asarray(cam_to_world, np.float64)
    z = depth.astype(np.float64)
    xn = ((np.arange(W) - K[0, 2]) / K[0, 0])[None, :]
    yn = ((np.arange(H) - K[1, 2]) / K[1, 1])[:, None]
    pts = np.empty((H, W, 3), np.float32)
    with np.errstate(invalid="ignore", over="ignore"):
        for i in range(3):
            # R_i0 x + R_i1 y + R_i2 z + t_i with x = xn z, y = yn z
            pts[..., i] = (T[i, 0] * xn + T[i, 1] * yn + T[i, 2]) * z + T[i, 3]
        valid = (depth > 0) & np.isfinite(pts).all(-1)
    pts[~valid] = 0.0
    return pts, valid


def ray_map(K: np.ndarray, cam_to_world: np.ndarray, ref_cam_to_world: np.ndarray,
            hw: tuple[int, int], convention: str = "release") -> np.ndarray:
    """Per-pixel ray origins and directions in the reference camera's frame: the float64 reference
    of :func:`cut3r_data.sampling.finish.ray_map_torch` (the float32 kernel the views use).

    ``T = inv(ref_cam_to_world) @ cam_to_world``; origin = T's translation for every pixel;
    with ``d = K^-1 [u, v, 1]`` on the integer pixel grid, direction =
    ``normalise(R_T d + t_T)`` for ``"release"`` (bug #90: the ray is moved like a point; what the
    released checkpoints were trained with) or ``normalise(R_T d)`` for ``"correct"``.

    Args:
        K: (3, 3) intrinsics of this view.
        cam_to_world, ref_cam_to_world: (4, 4) poses of this view and of view 0.
        hw: (H, W) of the view.
        convention: ``"release"`` or ``"correct"``.

    Returns:
        (H, W, 6) float32: [origin xyz, unit direction xyz].
    """
    if convention not in ("release", "correct"):
        raise ValueError(f"convention must be 'release' or 'correct', got {convention!r}")
    H, W = int(hw[0]), int(hw[1])
    K = np.asarray(K, np.float64)
    T = np.linalg.inv(np.asarray(ref_cam_to_world, np.float64)) @ np.asarray(cam_to_world, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    xn = ((np.arange(W) - K[0, 2]) / K[0, 0])[None, :]
    yn = ((np.arange(H) - K[1, 2]) / K[1, 1])[:, None]
    off = t if convention == "release" else np.zeros(3)
    d = [R[i, 0] * xn + R[i, 1] * yn + (R[i, 2] + off[i]) for i in range(3)]  # (H, W) each
    inv = 1.0 / np.maximum(np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2), 1e-12)
    out = np.empty((H, W, 6), np.float32)
    out[..., :3] = t
    for i in range(3):
        out[..., 3 + i] = d[i] * inv
    return out


# ------------------------------------------------------------------------------ depth rules


def far_threshold(depth16: np.ndarray, percentile: float, *, sky_min: float | None = None,
                  depth_max: float | None = None) -> np.float32 | None:
    """``np.percentile(v, percentile)`` of the valid depth ``v`` of a float16 depth map after the
    sky and range rules (``0 < d``, ``d < sky_min``, ``d <= depth_max``), bit for bit, or None when
    no pixel is valid.

    The two order statistics come from a count sort of the float16 bit patterns
    (:func:`cut3r_data.kernels.positive_f16_order_stats`, ~0.4 ms instead of numpy's 3-7 ms
    partial sort of a 640x480 map); the interpolation repeats numpy's ``method="linear"`` for a
    Python-float ``q`` (numpy 2: virtual index ``(n - 1) q / 100`` in float64, then
    ``a + (b - a) g``, or ``b - (b - a) (1 - g)`` for ``g >= 0.5``, in float32). The tests compare it
    with ``np.percentile`` on maps with ties and with ``n - 1`` a multiple of 50.
    """
    from cut3r_data.kernels import positive_f16_order_stats  # numba: imported only when used

    q = float(percentile) / 100.0
    n, a, b = positive_f16_order_stats(
        depth16, q, below=math.inf if sky_min is None else float(sky_min),
        at_most=math.inf if depth_max is None else float(depth_max))
    if n == 0:
        return None
    virtual = (n - 1) * q
    a32, b32 = np.float32(a), np.float32(b)
    if virtual >= n - 1:
        return b32
    gamma = float(virtual - math.floor(virtual))
    diff = b32 - a32
    return np.float32(b32 - diff * (1 - gamma)) if gamma >= 0.5 else np.float32(a32 + diff * gamma)


@dataclass(frozen=True)
class DepthRules:
    """A dataset's load-time depth rules (:class:`cut3r_data.registry.SamplingSpec`), applied to
    the cropped depth of one view by :meth:`apply`.

    Every rule is per pixel, and the crop's nearest resampling only selects source pixels, so
    applying them after the crop gives exactly the depth of applying them to the full frame first
    (the release's order) while touching only the kept pixels; the one full-frame statistic, the
    far percentile, is computed beforehand on the whole frame (:func:`far_threshold`).

    Attributes:
        sky_min: depth ``>= sky_min`` becomes sky (-1).
        depth_max: depth ``> depth_max`` becomes invalid (0).
        far: depth ``> far`` becomes invalid (the frame's percentile threshold).
        drop_background: valid depth outside the frame's ``dynamic_mask`` becomes invalid.
    """

    sky_min: float | None = None
    depth_max: float | None = None
    far: np.float32 | None = None
    drop_background: bool = False

    def apply(self, depth: np.ndarray, foreground: np.ndarray | None) -> np.ndarray:
        """Apply the rules in the release's order, in place on ``depth`` (H, W) float32 (which the
        caller owns); ``foreground`` is the cropped dynamic mask (None: no background rule)."""
        if self.sky_min is not None:
            depth[depth >= self.sky_min] = SKY_DEPTH
        if self.depth_max is not None:
            depth[depth > self.depth_max] = 0.0
        if self.far is not None:
            depth[depth > self.far] = 0.0
        if self.drop_background and foreground is not None:
            depth[~foreground & (depth > 0)] = 0.0
        return depth


# ------------------------------------------------------------------------------ view dicts


def make_view(frame: Any, resolution: tuple[int, int], rng: np.random.Generator, *,
              ref_cam_to_world: np.ndarray | None, jitter: Jitter | None, img_mask: bool,
              ray_mask: bool, reset: bool, raymap_convention: str = "release", aug_crop: int = 16,
              zoom: int | None = None, dataset: str = "", label: str = "", instance: str = "",
              quantile: float = 1.0, is_video: bool | None = None, allow_rotate_crop: bool = True,
              idx: tuple = (), lean: bool = False, depth_rules: DepthRules | None = None,
              rgb_scale: int = 1) -> dict[str, Any]:
    """Build one view dict (the release's per-view ``__getitem__`` output, CUT3R release
    ``src/dust3r/datasets/base/base_multiview_dataset.py``, in view 0's frame).

    Args:
        frame: a :class:`~cut3r_data.store.reader.DatasetFrame` (or any object with ``rgb``, ``depth_m``,
            ``K``, ``cam_to_world``, optional ``sky_mask`` / ``dynamic_mask`` / ``valid_mask`` and
            flags ``is_metric`` / ``camera_only`` / ``single_view`` / ``is_video``; missing flags
            read False).
        resolution: target ``(W, H)``.
        rng: random generator (zoom draw, then the per-view ``rng`` integer).
        ref_cam_to_world: (4, 4) float64 world pose of view 0 after its crop rotation (pass
            ``views[0]["ref_cam_to_world"]``); None = this view is the reference (view 0).
        jitter: the sample's shared :class:`Jitter`, or None for plain normalisation.
        img_mask, ray_mask: input-mode flags (image / ray-map input of this view). reset: reset the
            state after this view.
        raymap_convention: ``"release"`` (CUT3R issue #90, default) or ``"correct"``.
        aug_crop, zoom, allow_rotate_crop: passed to :func:`crop_resize`.
        dataset, label, instance: names for logging. quantile: per-dataset constant.
        is_video: the sampler's is_video flag for this sample; None = the frame's scene flag.
        idx: bookkeeping tuple (idx, ar_idx, view index).
        lean: leave the per-pixel work to :func:`cut3r_data.sampling.finish.finish_views` on the
            training device: instead of ``img``, ``pts3d``, ``valid_mask``, ``sky_mask`` and
            ``ray_map`` the view carries ``img_u8`` (H, W, 3) uint8, ``jitter_params`` (4,) float32
            and ``jitter_order`` (4,) int64. ``lean=False`` runs the same completion
            (:func:`cut3r_data.sampling.finish.complete_view_numpy`) here, so both modes give the
            same views; random draws are identical in both modes.
        depth_rules: the dataset's per-pixel depth rules, applied to the cropped depth (and the
            cropped dynamic mask) before the frame's stored valid mask (:class:`DepthRules`).
        rgb_scale: ``frame.rgb`` is the 1/rgb_scale decode of the stored image (passed to
            :func:`crop_resize`).

    Returns:
        dict with numpy arrays / python scalars: ``img`` (3, H, W) float32 in [-1, 1];
        ``true_shape`` (2,) int32 = (H, W); ``depthmap`` (H, W) float32; ``camera_pose`` (4, 4)
        float32 relative to view 0 (identity for view 0); ``ref_cam_to_world`` (4, 4) float64
        world pose of view 0; ``camera_intrinsics`` (3, 3) float32; ``pts3d`` (H, W, 3) float32
        in view 0's frame; ``valid_mask``, ``sky_mask`` (H, W) bool; ``ray_map`` (H, W, 6) float32; ``img_mask``,
        ``ray_mask``, ``reset``, ``is_metric``, ``is_video``, ``camera_only``, ``depth_only``
        (always False), ``single_view``: bool; ``quantile`` float32; ``dataset``, ``label``,
        ``instance``: str; ``idx`` tuple; ``rng`` int (32 random bits, unused in training); plus
        ``dynamic_mask`` (H, W) bool when the frame has one.
    """
    depth_in = getattr(frame, "depth_m", None)
    camera_only = bool(getattr(frame, "camera_only", False)) or depth_in is None
    single_view = bool(getattr(frame, "single_view", False))
    masks = {name: m for name in ("dynamic_mask", "valid_mask")
             if (m := getattr(frame, name, None)) is not None}
    cr = crop_resize(frame.rgb, None if camera_only else depth_in, frame.K, resolution, rng,
                     aug_crop=aug_crop, masks=masks, allow_rotate_crop=allow_rotate_crop, zoom=zoom,
                     rgb_scale=rgb_scale)
    H, W = cr.rgb.shape[:2]
    # float64 until relative: the world pose of this view, then the pose relative to view 0
    pose = np.eye(4) if single_view else pose_after_crop(frame.cam_to_world, cr.cam_rot)
    if ref_cam_to_world is None:
        ref, rel = pose, np.eye(4)
    else:
        ref = np.asarray(ref_cam_to_world, np.float64)
        rel = relative_pose(ref, pose)

    if camera_only:
        depth = np.zeros((H, W), np.float32)
    else:
        depth = cr.depth.astype(np.float32, copy=False)
        if depth_rules is not None or "valid_mask" in cr.masks:
            # the rules below write in place: copy once, and only where the crop kept the caller's
            # array (never write into the caller's frame)
            if depth_in is not None and np.shares_memory(depth, depth_in):
                depth = depth.copy()
            if depth_rules is not None:
                depth = depth_rules.apply(depth, cr.masks.get("dynamic_mask"))
            if "valid_mask" in cr.masks:
                depth[~cr.masks["valid_mask"] & (depth > 0)] = 0.0
    j = jitter if jitter is not None else Jitter.identity()
    view: dict[str, Any] = {
        "true_shape": np.array([H, W], np.int32), "depthmap": depth,
        "camera_pose": rel.astype(np.float32), "camera_intrinsics": cr.K.astype(np.float32),
        "ref_cam_to_world": ref.copy(),
        "img_u8": np.ascontiguousarray(cr.rgb),
        "jitter_params": np.array([j.brightness, j.contrast, j.saturation, j.hue], np.float32),
        "jitter_order": np.array([JITTER_OPS.index(op) for op in j.order], np.int64)}
    if not lean:
        from cut3r_data.sampling.finish import complete_view_numpy  # finish imports this module

        complete_view_numpy(view, raymap_convention)
    view.update({
        "img_mask": bool(img_mask),
        "ray_mask": bool(ray_mask),
        "reset": bool(reset),
        "is_metric": bool(getattr(frame, "is_metric", False)),
        "is_video": bool(getattr(frame, "is_video", False) if is_video is None else is_video),
        "camera_only": camera_only,
        "depth_only": False,
        "single_view": single_view,
        "quantile": np.float32(quantile),
        "dataset": str(dataset),
        "label": str(label),
        "instance": str(instance),
        "idx": tuple(idx),
        "rng": int(rng.integers(0, 2**32)),
    })
    if "dynamic_mask" in cr.masks:
        view["dynamic_mask"] = cr.masks["dynamic_mask"]
    return view


def _collate_key(key: str, vals: list[Any]):
    import torch

    v0 = vals[0]
    if isinstance(v0, np.ndarray):
        try:
            return torch.from_numpy(np.stack(vals))
        except ValueError as e:
            raise ValueError(f"cannot batch {key!r}: shapes {sorted({v.shape for v in vals})} differ "
                             f"(all samples of a batch must share one resolution)") from e
    if isinstance(v0, (bool, np.bool_)):
        return torch.tensor([bool(v) for v in vals], dtype=torch.bool)
    if isinstance(v0, np.floating):
        return torch.from_numpy(np.array(vals, dtype=v0.dtype))
    if isinstance(v0, float):
        return torch.tensor(vals, dtype=torch.float32)
    if isinstance(v0, (int, np.integer)):
        return torch.tensor([int(v) for v in vals], dtype=torch.int64)
    return list(vals)  # str, tuple (idx), anything else: a plain list


def collate_views(samples: Sequence[Sequence[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Batch B samples of V view dicts into V dicts of batched torch tensors (the model's input).

    Arrays become tensors with a leading batch dim (B, ...) of the same dtype; bools become bool
    tensors (B,), ints int64 (B,), numpy float scalars tensors of their dtype (B,); strings and
    tuples become lists of length B. A view whose ``dynamic_mask`` is missing in some samples gets
    an all-False mask there.

    Raises:
        ValueError: samples with different numbers of views, mismatched keys, or shapes that differ.
    """
    if not samples:
        raise ValueError("collate_views needs at least one sample")
    nv = {len(s) for s in samples}
    if len(nv) != 1:
        raise ValueError(f"all samples of a batch must have the same number of views, got {sorted(nv)}")
    out = []
    for v in range(nv.pop()):
        views = [dict(s[v]) for s in samples]
        if any("dynamic_mask" in d for d in views):
            for d in views:
                if "dynamic_mask" not in d:
                    d["dynamic_mask"] = np.zeros(d["depthmap"].shape, np.bool_)
        keys = list(views[0])
        for d in views[1:]:
            if set(d) != set(keys):
                raise ValueError(f"view {v}: samples have different keys: {sorted(set(d) ^ set(keys))}")
        out.append({k: _collate_key(k, [d[k] for d in views]) for k in keys})
    return out
