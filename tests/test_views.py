"""Tests of cut3r_data.sampling.views: crop/resize geometry, colour jitter, pointmaps, ray maps, view dicts."""
from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
import torch

from cut3r_data import geometry

from cut3r_data.store import schema

from cut3r_data.sampling import views
from cut3r_data.imageio import cv2
from cut3r_data.store.reader import DatasetFrame
from cut3r_data.synth.render import render_scene
from tests.conftest import SAMPLES

# ------------------------------------------------------------------------------ fixtures


@functools.lru_cache(maxsize=None)
def _render(hw: tuple[int, int], kind: str = "outdoor", K: tuple | None = None, n: int = 3):
    """Synthetic frames with schema depth (sky = -1)."""
    sc = render_scene(3, kind=kind, n_frames=n, hw=hw, K=None if K is None else np.array(K))
    out = []
    for f in sc.frames:
        d = f.depth_m.copy()
        d[f.sky] = schema.SKY_DEPTH
        out.append((f.rgb, d, f.K, f.cam_to_world, f.sky, f.dynamic))
    return out


def _frame(hw=(120, 160), *, i=0, camera_only=False, single_view=False, is_metric=True,
           kind="outdoor", valid_mask=None, dynamic=True) -> DatasetFrame:
    rgb, d, K, T, _, dyn = _render(hw, kind)[i]
    scene = schema.SceneMeta(slug="synthetic", split="train", scene_id="s0", is_metric=is_metric,
                             is_dynamic=dynamic, is_video=True, camera_only=camera_only,
                             single_view=single_view, depth_source="none" if camera_only else "render")
    return DatasetFrame(rgb=rgb, depth_m=None if camera_only else d, K=K, cam_to_world=T,
                        frame_index=i, dynamic_mask=dyn if dynamic else None, valid_mask=valid_mask,
                        scene=scene, position=i)


@functools.lru_cache(maxsize=None)
def _tartanair_rgb() -> np.ndarray:
    """A real TartanAir photo (640x480) when the raw sample is present, else a rendered frame."""
    for p in sorted((SAMPLES / "tartanair").glob("**/image_left/*.png"))[:1]:
        return np.ascontiguousarray(cv2.imread(str(p))[..., ::-1])
    return _render((384, 512), "outdoor")[0][0]


def _rng(seed=0):
    return np.random.default_rng(seed)


def _check_resampled(src_depth, src_K, src_T, cr: views.Cropped, *, min_valid=0.5):
    """Every valid output pixel's world point, projected into the source camera, lands within half
    a source pixel (per axis) of a source pixel with exactly its depth: K, pose and the nearest
    resampling agree to well under a pixel."""
    T_new = views.pose_after_crop(src_T, cr.cam_rot)
    pts, valid = views.pointmap(cr.depth, cr.K, T_new)
    _check_points_match_source(src_depth, src_K, src_T, pts, valid, cr.depth, min_valid=min_valid)


def _check_points_match_source(src_depth, src_K, src_T, pts, valid, depth_out, *, min_valid=0.5):
    assert valid.mean() > min_valid
    P = pts[valid].astype(np.float64)
    z_out = depth_out[valid].astype(np.float64)
    us, vs, zs = geometry.project(P, src_K, src_T)
    np.testing.assert_allclose(zs, z_out, rtol=1e-5)  # planar depth is unchanged by the crop
    h, w = src_depth.shape
    ok = np.zeros(len(P), bool)
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            ui = np.rint(us).astype(int) + du
            vi = np.rint(vs).astype(int) + dv
            near = (np.abs(ui - us) <= 0.5 + 1e-3) & (np.abs(vi - vs) <= 0.5 + 1e-3)
            inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
            uc, vc = np.clip(ui, 0, w - 1), np.clip(vi, 0, h - 1)
            ok |= near & inside & (np.abs(src_depth[vc, uc] - z_out) <= 1e-6 * z_out)
    assert ok.all(), f"{(~ok).sum()} of {len(ok)} points do not match a source pixel"


# ------------------------------------------------------------------------------ crop / resize


@pytest.mark.parametrize("cx, window_left, window_w", [(70.0, 0, 141), (100.0, 41, 119)])
def test_pure_crop_pp_centred(cx, window_left, window_w):
    K = ((140.0, 0.0, cx), (0.0, 140.0, 59.5), (0.0, 0.0, 1.0))
    rgb, d, K0, T, _, _ = _render((120, 160), "outdoor", K)[0]
    cr = views.crop_resize(rgb, d, K0, (window_w, 100), _rng(), aug_crop=1)
    assert not cr.rotated and cr.zoom == 0
    assert cr.rgb.shape == (100, window_w, 3) and cr.depth.shape == (100, window_w)
    # pp-centred crop, no resize (s = 1), centre crop of 10 rows
    exp_K = np.array([[140.0, 0, cx - window_left], [0, 140.0, 49.5], [0, 0, 1]])
    np.testing.assert_allclose(cr.K, exp_K, atol=1e-12)
    assert cr.K[0, 2] == (window_w - 1) / 2  # the optical axis is the image centre now
    np.testing.assert_array_equal(cr.rgb, rgb[10:110, window_left:window_left + window_w])
    np.testing.assert_array_equal(cr.depth, d[10:110, window_left:window_left + window_w])
    p_new, v_new = views.pointmap(cr.depth, cr.K, T)
    p_src, v_src = views.pointmap(d, K0, T)
    np.testing.assert_array_equal(v_new, v_src[10:110, window_left:window_left + window_w])
    np.testing.assert_allclose(p_new, p_src[10:110, window_left:window_left + window_w], atol=1e-5)


def test_pp_crop_centred_default_keeps_whole_image():
    rgb, d, K, T, _, _ = _render((120, 160))[0]
    cr = views.crop_resize(rgb, d, K, (160, 120), _rng(), aug_crop=1)
    np.testing.assert_array_equal(cr.rgb, rgb)
    np.testing.assert_array_equal(cr.depth, d)
    np.testing.assert_allclose(cr.K, K)


def test_3x_downscale_exact_correspondence():
    rgb, d, K, T, sky, _ = _render((360, 480))[0]
    cr = views.crop_resize(rgb, d, K, (160, 120), _rng(), aug_crop=1,
                           masks={"sky": sky})
    np.testing.assert_allclose(cr.K, geometry.scale_intrinsics(K, 1 / 3, 1 / 3), atol=1e-9)
    exp = np.array([[K[0, 0] / 3, 0, 79.5], [0, K[1, 1] / 3, 59.5], [0, 0, 1]])
    np.testing.assert_allclose(cr.K, exp, atol=1e-9)
    # an output pixel centre is exactly the centre of source pixel (3u + 1, 3v + 1)
    np.testing.assert_array_equal(cr.depth, d[1::3, 1::3])
    np.testing.assert_array_equal(cr.masks["sky"], sky[1::3, 1::3])
    assert cr.masks["sky"].dtype == np.bool_
    p_new, v_new = views.pointmap(cr.depth, cr.K, T)
    p_src, v_src = views.pointmap(d, K, T)
    np.testing.assert_array_equal(v_new, v_src[1::3, 1::3])
    np.testing.assert_allclose(p_new, p_src[1::3, 1::3], rtol=1e-5, atol=1e-4)
    # RGB was area-filtered: it is the 3x3 box mean
    box = rgb.astype(np.float64).reshape(120, 3, 160, 3, 3).mean((1, 3))
    assert np.abs(cr.rgb - box).max() <= 1.0


@pytest.mark.parametrize("res", [(256, 176), (298, 224), (200, 200), (512, 384)])
def test_general_scale_keeps_geometry(res):
    rgb, d, K, T, _, _ = _render((360, 480))[0]
    cr = views.crop_resize(rgb, d, K, res, _rng(1), aug_crop=16)
    assert cr.rgb.shape == (res[1], res[0], 3) and cr.rgb.dtype == np.uint8
    assert cr.depth.shape == (res[1], res[0]) and cr.depth.dtype == np.float32
    assert set(np.unique(cr.depth[cr.depth <= 0])) <= {0.0, -1.0}
    _check_resampled(d, K, T, cr)


def test_zoom_k_hand_computed():
    rgb, d, K, T, _, _ = _render((120, 160))[0]
    f = K[0, 0]
    cr = views.crop_resize(rgb, d, K, (64, 48), _rng(), zoom=8)
    # target 72x56, s = max(72/160, 56/120) -> 74x56, centre crop origin (5, 4)
    exp = np.array([[f * 74 / 160, 0, (79.5 + 0.5) * 74 / 160 - 0.5 - 5],
                    [0, f * 56 / 120, (59.5 + 0.5) * 56 / 120 - 0.5 - 4], [0, 0, 1]])
    np.testing.assert_allclose(cr.K, exp, atol=1e-9)
    assert cr.zoom == 8
    _check_resampled(d, K, T, cr)


def test_zoom_draw_range_and_sharing():
    rng = _rng(5)
    ks = [views.draw_zoom(rng, 16) for _ in range(400)]
    assert min(ks) == 0 and max(ks) == 15
    assert views.draw_zoom(rng, 1) == 0
    rgb, d, K, _, _, _ = _render((120, 160))[0]
    zs = {views.crop_resize(rgb, d, K, (64, 48), rng).zoom for _ in range(50)}
    assert len(zs) > 5 and zs <= set(range(16))
    assert {views.crop_resize(rgb, d, K, (64, 48), rng, aug_crop=1).zoom for _ in range(5)} == {0}
    # an explicit zoom overrides the draw and consumes no randomness
    r1, r2 = _rng(9), _rng(9)
    views.crop_resize(rgb, d, K, (64, 48), r1, zoom=3)
    assert r1.integers(1 << 30) == r2.integers(1 << 30)


def _fraction_of_source_kept(hw, res, **kw):
    h, w = hw
    ids = (1 + np.arange(h * w, dtype=np.float32)).reshape(h, w)  # exact in float32
    rgb = np.zeros((h, w, 3), np.uint8)
    K = np.array([[100.0, 0, (w - 1) / 2], [0, 100.0, (h - 1) / 2], [0, 0, 1]])
    cr = views.crop_resize(rgb, ids, K, res, _rng(), aug_crop=1, **kw)
    used = cr.depth.astype(np.int64) - 1
    uu, vv = used % w, used // w
    return (uu.max() - uu.min() + 1) * (vv.max() - vv.min() + 1) / (h * w), cr


def test_portrait_target_on_landscape_keeps_most_pixels():
    frac, cr = _fraction_of_source_kept((120, 160), (72, 128))
    assert cr.rotated and cr.rgb.shape == (128, 72, 3)
    assert frac >= 0.6
    frac_old, cr_old = _fraction_of_source_kept((120, 160), (72, 128), allow_rotate_crop=False)
    assert not cr_old.rotated and frac_old < 0.45  # the release quirk: a thin centre strip
    np.testing.assert_array_equal(cr_old.cam_rot, np.eye(3))
    # and landscape target on a portrait source
    frac, cr = _fraction_of_source_kept((160, 120), (128, 72))
    assert cr.rotated and frac >= 0.6


def test_square_target_never_rotates():
    for hw in ((120, 160), (160, 120)):
        _, cr = _fraction_of_source_kept(hw, (64, 64))
        assert not cr.rotated
        np.testing.assert_array_equal(cr.cam_rot, np.eye(3))
    _, cr = _fraction_of_source_kept((120, 120), (64, 96))  # square source: nothing to gain
    assert not cr.rotated


@pytest.mark.parametrize("hw, res", [((120, 160), (100, 160)), ((160, 120), (160, 100))])
def test_rotated_crop_exact_pointmaps(hw, res):
    """Scale 1 after rotation: output pixel (u', v') is rotated pixel (u' + ox, v' + oy), i.e. source
    pixel (u = v' + oy, v = h - 1 - (u' + ox)); world points are unchanged."""
    rgb, d, K, T, _, dyn = _render(hw)[0]
    h, w = hw
    cr = views.crop_resize(rgb, d, K, res, _rng(), aug_crop=1, masks={"dynamic": dyn})
    assert cr.rotated
    R = cr.cam_rot
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    T_new = views.pose_after_crop(T, R)
    ox, oy = (h - res[0]) // 2, (w - res[1]) // 2
    vv, uu = np.mgrid[0:res[1], 0:res[0]]
    su, sv = vv + oy, h - 1 - (uu + ox)
    np.testing.assert_array_equal(cr.depth, d[sv, su])
    np.testing.assert_array_equal(cr.masks["dynamic"], dyn[sv, su])
    np.testing.assert_array_equal(cr.rgb, rgb[sv, su])
    p_new, v_new = views.pointmap(cr.depth, cr.K, T_new)
    p_src, v_src = views.pointmap(d, K, T)
    np.testing.assert_array_equal(v_new, v_src[sv, su])
    np.testing.assert_allclose(p_new, p_src[sv, su], rtol=1e-5, atol=1e-4)
    _check_resampled(d, K, T, cr)


@pytest.mark.parametrize("hw, res", [((360, 480), (288, 512)), ((480, 360), (512, 336)),
                                     ((360, 480), (144, 256))])
def test_rotated_crop_general_scale_keeps_geometry(hw, res):
    rgb, d, K, T, _, _ = _render(hw)[0]
    cr = views.crop_resize(rgb, d, K, res, _rng(2))
    assert cr.rotated and cr.rgb.shape == (res[1], res[0], 3)
    _check_resampled(d, K, T, cr)


def test_camera_only_crop():
    rgb, _, K, _, _, _ = _render((120, 160))[0]
    cr = views.crop_resize(rgb, None, K, (72, 128), _rng())
    assert cr.depth is None and cr.rgb.shape == (128, 72, 3) and cr.masks == {}
    _, d, *_ = _render((120, 160))[0]
    ref = views.crop_resize(rgb, d, K, (72, 128), _rng())
    np.testing.assert_array_equal(cr.rgb, ref.rgb)
    np.testing.assert_allclose(cr.K, ref.K)
    rgb_out, depth_out, K_out, masks_out, cam_rot = cr  # tuple-style unpacking
    assert depth_out is None and cam_rot.shape == (3, 3)


def _two_step(rgb, depth, K, res, zoom, masks=None, rotate=False):
    """Reference: the former crop_resize resampling for a pp-centred source (the pp crop keeps the
    whole image): optional np.rot90 clockwise, cv2.resize of the WHOLE image to the covering size
    (RGB bilinear / area / cubic by the scale, depth and masks INTER_NEAREST_EXACT), then the
    integer centre crop; K by scale_intrinsics and the crop offset."""
    K = np.array(K, np.float64)
    masks = dict(masks or {})
    if rotate:
        h0 = rgb.shape[0]
        rgb, depth = np.rot90(rgb, -1), np.rot90(depth, -1)
        masks = {k: np.rot90(m, -1) for k, m in masks.items()}
        K = np.array([[K[1, 1], 0, h0 - 1 - K[1, 2]], [0, K[0, 0], K[0, 2]], [0, 0, 1]])
    rgb, depth = np.ascontiguousarray(rgb), np.ascontiguousarray(depth)
    h, w = rgb.shape[:2]
    Wt, Ht = res
    Wz, Hz = Wt + zoom, Ht + zoom
    s = max(Wz / w, Hz / h)
    nw, nh = max(Wz, int(np.floor(w * s + 1e-6))), max(Hz, int(np.floor(h * s + 1e-6)))
    interp = cv2.INTER_AREA if s < 0.5 else (cv2.INTER_LINEAR if s < 1 else cv2.INTER_CUBIC)
    if (nw, nh) != (w, h):
        rgb = cv2.resize(rgb, (nw, nh), interpolation=interp)
        depth = cv2.resize(depth, (nw, nh), interpolation=cv2.INTER_NEAREST_EXACT)
        masks = {k: cv2.resize(np.ascontiguousarray(m).view(np.uint8), (nw, nh),
                               interpolation=cv2.INTER_NEAREST_EXACT).astype(bool)
                 for k, m in masks.items()}
        K = geometry.scale_intrinsics(K, nw / w, nh / h)
    x0, y0 = (nw - Wt) // 2, (nh - Ht) // 2
    K[0, 2] -= x0
    K[1, 2] -= y0
    win = np.s_[y0:y0 + Ht, x0:x0 + Wt]
    return rgb[win], depth[win], K, {k: m[win] for k, m in masks.items()}, s


@functools.lru_cache(maxsize=None)
def _indoor_640():
    f = render_scene(0, kind="indoor", n_frames=1, hw=(480, 640), dynamic=True).frames[0]
    return f.rgb, f.depth_m.astype(np.float32), f.K, f.dynamic


@pytest.mark.parametrize("res, zoom", [((512, 384), 0), ((512, 384), 7), ((512, 384), 15),
                                       ((224, 224), 16), ((224, 224), 40), ((400, 300), 3)])
def test_rgb_matches_two_step_bilinear(res, zoom):
    """0.5 <= s < 1: the output matches resize-the-whole-image (bilinear) then integer crop."""
    rgb, d, K, dyn = _indoor_640()
    cr = views.crop_resize(rgb, d, K, res, _rng(), zoom=zoom, masks={"dynamic": dyn})
    ref_rgb, ref_d, ref_K, ref_m, s = _two_step(rgb, d, K, res, zoom, {"dynamic": dyn})
    assert 0.5 <= s < 1
    diff = np.abs(cr.rgb.astype(np.int16) - ref_rgb)
    assert diff.mean() < 1.5 and diff.max() < 40
    np.testing.assert_array_equal(cr.K, ref_K)
    np.testing.assert_array_equal(cr.depth, ref_d)
    np.testing.assert_array_equal(cr.masks["dynamic"], ref_m["dynamic"])
    assert cr.rgb.flags.c_contiguous and cr.depth.flags.c_contiguous
    assert cr.masks["dynamic"].flags.c_contiguous and cr.masks["dynamic"].dtype == np.bool_


@pytest.mark.parametrize("hw, res, zoom", [
    ((480, 640), (224, 224), 0), ((480, 640), (224, 224), 9), ((480, 640), (200, 150), 3),
    ((480, 640), (128, 96), 5), ((480, 640), (160, 120), 0), ((480, 640), (72, 128), 2),
    ((480, 640), (512, 384), 4), ((360, 480), (512, 384), 0), ((480, 640), (288, 512), 11)])
def test_depth_masks_equal_two_step_nearest_exact(hw, res, zoom):
    """Depth and masks are exactly the former resize-whole (INTER_NEAREST_EXACT) + crop result, for
    every RGB path (area, box + bilinear, bilinear, bicubic, rotated); K is bit-identical."""
    if hw == (480, 640):
        rgb, d, K, dyn = _indoor_640()
    else:
        rgb, d, K, _, _, dyn = _render(hw)[0]
    cr = views.crop_resize(rgb, d, K, res, _rng(), zoom=zoom, masks={"dynamic": dyn})
    ref_rgb, ref_d, ref_K, ref_m, s = _two_step(rgb, d, K, res, zoom, {"dynamic": dyn},
                                                rotate=cr.rotated)
    np.testing.assert_array_equal(cr.K, ref_K)
    np.testing.assert_array_equal(cr.depth, ref_d)
    np.testing.assert_array_equal(cr.masks["dynamic"], ref_m["dynamic"])
    assert cr.rgb.shape == ref_rgb.shape


@pytest.mark.parametrize("res, zoom", [((224, 224), 0), ((224, 224), 9), ((200, 150), 3),
                                       ((128, 96), 5), ((72, 128), 2)])
def test_large_fractional_reduction_close_to_area(res, zoom):
    """s < 0.5 at a non-integer factor (box filter + bilinear over the output pixels only) stays
    close to the former whole-image INTER_AREA + crop (the differences are at hard edges: the new
    filter is a little softer), and is at least as anti-aliased: on white noise it averages as
    many source pixels per output pixel as the area filter does."""
    rgb, d, K, _ = _indoor_640()
    cr = views.crop_resize(rgb, d, K, res, _rng(), zoom=zoom)
    ref_rgb, _, ref_K, _, s = _two_step(rgb, d, K, res, zoom, rotate=cr.rotated)
    assert s < 0.5
    np.testing.assert_array_equal(cr.K, ref_K)
    diff = np.abs(cr.rgb.astype(np.int16) - ref_rgb)
    assert diff.mean() < 2.5 and np.percentile(diff, 99) < 20
    noise = _rng(7).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    cr = views.crop_resize(noise, None, K, res, _rng(), zoom=zoom)
    ref_rgb, *_ = _two_step(noise, d, K, res, zoom, rotate=cr.rotated)
    assert cr.rgb.std() <= 1.02 * ref_rgb.std() and cr.rgb.std() < 0.4 * noise.std()


@pytest.mark.parametrize("res, zoom", [
    ((256, 192), 0), ((256, 192), 5), ((180, 300), 4),    # bilinear (the last one rotated)
    ((400, 300), 9), ((200, 380), 1),                     # bicubic
    ((80, 60), 0),                                        # integer 4x area (box mean)
    ((96, 72), 0), ((100, 70), 3), ((150, 100), 3), ((60, 40), 1), ((72, 128), 2)])  # box + bilinear
def test_rgb_samples_exactly_at_the_output_k(res, zoom):
    """Every RGB path samples the source at the pixel centres the output K (and cam_rot) says: on
    steep sawtooth ramps (~3.5 grey levels per source pixel, stochastically rounded to uint8 so the
    source is an unbiased copy of the ramp) each output pixel equals the ramp at its back-projected
    source position, away from the sawtooth wraps and image borders. All the filters reproduce
    linear ramps, so a systematic error means a shifted grid: the mean bound is < 0.1 source pixel
    (the half-pixel-centre slip of ``x * r`` sampling would be >= 1.6 grey levels here)."""
    h, w = 240, 320
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    coef = [(3.7, 0.0, 240.0), (0.0, 3.3, 240.0), (2.1, 1.9, 250.0)]  # channel = (a u + b v) mod P
    ramp = np.stack([np.mod(a * uu + b * vv, P) for a, b, P in coef], -1)
    rgb = np.floor(ramp + _rng(0).random((h, w, 3))).astype(np.uint8)
    K = np.array([[300.0, 0, (w - 1) / 2], [0, 300.0, (h - 1) / 2], [0, 0, 1]])
    cr = views.crop_resize(rgb, None, K, res, _rng(), zoom=zoom)
    assert cr.rotated == (res in ((180, 300), (200, 380), (72, 128)))
    H, W = cr.rgb.shape[:2]
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ray = np.stack([(u - cr.K[0, 2]) / cr.K[0, 0], (v - cr.K[1, 2]) / cr.K[1, 1], np.ones((H, W))], -1)
    X = ray @ cr.cam_rot.T  # the source camera's frame
    us = K[0, 0] * X[..., 0] / X[..., 2] + K[0, 2]
    vs = K[1, 1] * X[..., 1] / X[..., 2] + K[1, 2]
    margin = 10  # source pixels: more than any filter footprint here
    inner = (us > margin) & (us < w - 1 - margin) & (vs > margin) & (vs < h - 1 - margin)
    for c, (a, b, P) in enumerate(coef):
        phase = np.mod(a * us + b * vs, P)
        ok = inner & (np.minimum(phase, P - phase) > margin * (a + b))
        assert ok.mean() > 0.5
        err = cr.rgb[..., c][ok] - phase[ok]
        assert abs(err.mean()) < 0.35, (c, err.mean())
        assert np.abs(err).max() < 2.0, (c, np.abs(err).max())

def test_crop_resize_rejects_bad_input():
    rgb, d, K, *_ = _render((120, 160))[0]
    with pytest.raises(ValueError):
        views.crop_resize(rgb, d[:10], K, (64, 48), _rng())
    with pytest.raises(ValueError):
        views.crop_resize(rgb, d, K, (0, 48), _rng())
    bad = K.copy()
    bad[0, 2] = 500.0
    with pytest.raises(ValueError, match="principal point"):
        views.crop_resize(rgb, d, bad, (64, 48), _rng())


# ------------------------------------------------------------------------------ colour jitter


def test_draw_jitter_ranges():
    rng = _rng(3)
    js = [views.draw_jitter(rng) for _ in range(300)]
    for name in ("brightness", "contrast", "saturation"):
        vals = np.array([getattr(j, name) for j in js])
        assert vals.min() >= 0.5 and vals.max() <= 1.5 and vals.std() > 0.2
    hues = np.array([j.hue for j in js])
    assert hues.min() >= -0.1 and hues.max() <= 0.1 and hues.std() > 0.04
    orders = {j.order for j in js}
    assert all(sorted(o) == sorted(views.JITTER_OPS) for o in orders) and len(orders) > 12


def test_identity_jitter_is_exact():
    rgb = np.stack([f[0] for f in _render((120, 160))])
    out = views.apply_jitter(rgb, views.Jitter.identity())
    assert out.dtype == np.uint8 and out.shape == rgb.shape and out is not rgb
    np.testing.assert_array_equal(out, rgb)
    np.testing.assert_array_equal(views.apply_jitter(rgb, None), rgb)
    # a hue shift below half a step of the uint8 hue channel is no shift
    np.testing.assert_array_equal(views.apply_jitter(rgb, views.Jitter(hue=1e-3)), rgb)


def test_jitter_shared_across_sequence():
    f0, f1 = (f[0] for f in _render((120, 160))[:2])
    seq = np.stack([f0, f1, f0])
    j = views.draw_jitter(_rng(11))
    out = views.apply_jitter(seq, j)
    np.testing.assert_array_equal(out[0], out[2])  # identical frames stay identical
    assert not np.array_equal(out[0], out[1])
    for i in range(3):  # per sequence = per frame (contrast uses each image's own mean)
        np.testing.assert_array_equal(out[i], views.apply_jitter(seq[i], j))


def _pil_color_jitter(rgb: np.ndarray, j: views.Jitter) -> np.ndarray:
    """torchvision's ColorJitter on a PIL image with fixed parameters and order, written from its
    documented PIL semantics (torchvision.transforms.functional: adjust_brightness / _contrast /
    _saturation are PIL.ImageEnhance Brightness / Contrast / Color; adjust_hue shifts the uint8 H of
    PIL's HSV by ``hue * 255`` cast to uint8, which wraps negative shifts)."""
    from PIL import Image, ImageEnhance

    img = Image.fromarray(rgb)
    for op in j.order:
        if op == "brightness":
            img = ImageEnhance.Brightness(img).enhance(j.brightness)
        elif op == "contrast":
            img = ImageEnhance.Contrast(img).enhance(j.contrast)
        elif op == "saturation":
            img = ImageEnhance.Color(img).enhance(j.saturation)
        else:
            h, s, v = img.convert("HSV").split()
            hh = np.array(h, np.uint8)
            hh += np.uint8(int(j.hue * 255) % 256)
            img = Image.merge("HSV", (Image.fromarray(hh, "L"), s, v)).convert("RGB")
    return np.asarray(img)


_FIXED_JITTERS = [
    views.Jitter(brightness=1.4), views.Jitter(brightness=0.6), views.Jitter(contrast=1.45),
    views.Jitter(contrast=0.55), views.Jitter(saturation=1.5), views.Jitter(saturation=0.5),
    views.Jitter(hue=0.08), views.Jitter(hue=-0.1),
    views.Jitter(1.3, 0.7, 1.4, -0.05, ("hue", "saturation", "brightness", "contrast")),
    views.Jitter(0.55, 1.45, 0.52, 0.099, ("contrast", "brightness", "hue", "saturation")),
    views.Jitter(1.5, 1.5, 1.5, 0.1, ("saturation", "contrast", "hue", "brightness")),
]


@pytest.mark.parametrize("j", _FIXED_JITTERS)
def test_jitter_matches_torchvision_color_jitter_on_pil(j):
    rgb = _tartanair_rgb()
    ours = views.apply_jitter(rgb, j).astype(np.int16)
    ref = _pil_color_jitter(rgb, j).astype(np.int16)
    assert np.abs(ours - ref).mean() <= 2.0


def test_jitter_ops_follow_pil_arithmetic():
    rng = _rng(4)
    x8 = rng.integers(0, 256, (2, 8, 9, 3), dtype=np.uint8)
    # brightness: floor(f v), clipped (PIL truncates, no rounding)
    np.testing.assert_array_equal(views.apply_jitter(x8, views.Jitter(brightness=1.3)),
                                  np.clip(np.floor(np.float32(1.3) * x8.astype(np.float32)), 0, 255))
    # contrast: blend with each image's rounded mean grey level
    got = views.apply_jitter(x8, views.Jitter(contrast=0.6))
    for i in range(2):
        m = int(cv2.mean(cv2.cvtColor(x8[i], cv2.COLOR_RGB2GRAY))[0] + 0.5)
        ref = np.clip(np.floor(np.float32(m) + np.float32(0.6) * (x8[i].astype(np.float32) - m)), 0, 255)
        np.testing.assert_array_equal(got[i], ref)
    # hue: a rotation of the hue circle keeps the max and the min channel
    h = views.apply_jitter(x8, views.Jitter(hue=0.25)).astype(int)
    assert np.abs(h.max(-1) - x8.max(-1)).max() <= 1 and np.abs(h.min(-1) - x8.min(-1)).max() <= 2
    # order matters and is respected
    a = views.apply_jitter(x8, views.Jitter(1.5, 0.5, order=("brightness", "contrast", "saturation", "hue")))
    b = views.apply_jitter(x8, views.Jitter(1.5, 0.5, order=("contrast", "brightness", "saturation", "hue")))
    assert not np.array_equal(a, b)
    with pytest.raises(ValueError):
        views.Jitter(order=("hue", "hue", "contrast", "saturation"))
    with pytest.raises(ValueError):
        views.apply_jitter(x8.astype(np.float32), None)


def test_torch_jitter_matches_opencv_jitter():
    from cut3r_data.sampling.finish import jitter_torch

    rgb = _tartanair_rgb()[::2, ::2]
    imgs = torch.from_numpy(np.stack([rgb] * len(_FIXED_JITTERS)))
    params = torch.tensor([[j.brightness, j.contrast, j.saturation, j.hue] for j in _FIXED_JITTERS])
    order = torch.tensor([[views.JITTER_OPS.index(o) for o in j.order] for j in _FIXED_JITTERS])
    cv = jitter_torch(imgs, params, order, backend="opencv")
    tt = jitter_torch(imgs, params, order, backend="torch")
    for i, j in enumerate(_FIXED_JITTERS):
        np.testing.assert_array_equal(cv[i].numpy(), views.apply_jitter(rgb, j))
        if views.hue_shift_u8(j.hue) == 0:
            # tables and the saturation blend: the same integer grey and float32 blend, the same bytes
            np.testing.assert_array_equal(cv[i].numpy(), tt[i].numpy(), err_msg=str(j))
        d = (cv[i].to(torch.int16) - tt[i].to(torch.int16)).abs()
        # rounding differences of single pixels, amplified by later ops of the chain
        assert d.float().mean() <= 0.05 and (d > 1).float().mean() <= 1e-2, (j, d.float().mean(), d.max())
    assert torch.equal(jitter_torch(imgs[:1], torch.tensor([[1.0, 1, 1, 0]]), order[:1], backend="torch"),
                       imgs[:1])


def test_torch_grey_is_opencv_grey_on_every_colour():
    from cut3r_data.sampling.finish import _grey_u8

    c = np.arange(1 << 24, dtype=np.uint32)
    img = np.stack([(c >> 16) & 255, (c >> 8) & 255, c & 255], -1).astype(np.uint8).reshape(4096, 4096, 3)
    want = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    assert torch.equal(_grey_u8(torch.from_numpy(img)), torch.from_numpy(want).to(torch.int32))


def test_to_model_image():
    x = _rng().random((5, 6, 3)).astype(np.float32)
    y = views.to_model_image(x)
    assert y.shape == (3, 5, 6) and y.dtype == np.float32 and y.flags.c_contiguous
    np.testing.assert_allclose(y, (x.transpose(2, 0, 1) - 0.5) / 0.5, atol=1e-7)
    assert views.to_model_image(np.stack([x, x])).shape == (2, 3, 5, 6)
    np.testing.assert_array_equal(views.to_model_image(np.zeros((2, 2, 3))), -1)
    np.testing.assert_array_equal(views.to_model_image(np.ones((2, 2, 3))), 1)
    u8 = _rng().integers(0, 256, (2, 5, 6, 3), dtype=np.uint8)
    from cut3r_data.sampling.finish import model_image_torch

    np.testing.assert_allclose(model_image_torch(torch.from_numpy(u8)).numpy(), views.to_model_image(u8),
                               atol=1e-6)


# ------------------------------------------------------------------------------ pointmaps / ray maps


def test_pointmap_invalid_and_sky():
    K = np.array([[10.0, 0, 1.5], [0, 20.0, 1.0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    d = np.full((3, 4), 2.0, np.float32)
    d[0, 0], d[0, 1], d[1, 1], d[2, 3] = 0.0, -1.0, np.nan, np.inf
    pts, valid = views.pointmap(d, K, T)
    assert pts.dtype == np.float32 and pts.shape == (3, 4, 3) and valid.dtype == np.bool_
    exp_valid = np.ones((3, 4), bool)
    exp_valid[0, 0] = exp_valid[0, 1] = exp_valid[1, 1] = exp_valid[2, 3] = False
    np.testing.assert_array_equal(valid, exp_valid)
    assert np.isfinite(pts).all() and (pts[~valid] == 0).all()
    np.testing.assert_allclose(pts[2, 0], [(0 - 1.5) * 2 / 10 + 1, (2 - 1.0) * 2 / 20 + 2, 2 + 3])


def test_pointmap_matches_geometry_backproject():
    _, d, K, T, _, _ = _render((120, 160))[0]
    pts, valid = views.pointmap(d, K, T)
    np.testing.assert_array_equal(valid, d > 0)
    v, u = np.nonzero(valid)
    ref = geometry.backproject(d, K, T, u, v)
    np.testing.assert_allclose(pts[v, u], ref, rtol=1e-6, atol=1e-5)


def _unit_rays(K, hw):
    vv, uu = np.mgrid[0:hw[0], 0:hw[1]]
    d = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones(hw)], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


@pytest.mark.parametrize("convention", ["release", "correct"])
def test_ray_map_reference_view(convention):
    _, _, K, T, _, _ = _render((120, 160))[0]
    rm = views.ray_map(K, T, T, (120, 160), convention)
    assert rm.shape == (120, 160, 6) and rm.dtype == np.float32
    assert np.abs(rm[..., :3]).max() < 1e-6
    np.testing.assert_allclose(rm[..., 3:], _unit_rays(K, (120, 160)), atol=1e-6)


def test_ray_map_translation_and_rotation():
    _, _, K, T0, _, _ = _render((120, 160))[0]
    hw = (12, 16)
    T1 = T0.copy()
    T1[:3, 3] += [0.5, -1.0, 2.0]
    rel_t = T0[:3, :3].T @ np.array([0.5, -1.0, 2.0])
    corr = views.ray_map(K, T1, T0, hw, "correct")
    rel = views.ray_map(K, T1, T0, hw, "release")
    np.testing.assert_allclose(corr[..., :3], np.broadcast_to(rel_t, hw + (3,)), atol=1e-5)
    np.testing.assert_allclose(rel[..., :3], corr[..., :3])
    np.testing.assert_allclose(corr[..., 3:], _unit_rays(K, hw), atol=1e-6)  # independent of t
    assert np.abs(rel[..., 3:] - corr[..., 3:]).max() > 0.1  # bug #90 moves the "direction"
    d = _unit_rays(K, hw) * np.linalg.norm(
        np.stack([(np.mgrid[0:12, 0:16][1] - K[0, 2]) / K[0, 0],
                  (np.mgrid[0:12, 0:16][0] - K[1, 2]) / K[1, 1], np.ones(hw)], -1), axis=-1,
        keepdims=True)
    exp = d + rel_t
    np.testing.assert_allclose(rel[..., 3:], exp / np.linalg.norm(exp, axis=-1, keepdims=True), atol=1e-5)
    assert np.allclose(np.linalg.norm(rel[..., 3:], axis=-1), 1, atol=1e-6)
    # a rotated view: correct directions are the rotated rays
    _, _, _, T2, _, _ = _render((120, 160))[1]
    R_rel = (np.linalg.inv(T0) @ T2)[:3, :3]
    corr2 = views.ray_map(K, T2, T0, hw, "correct")
    np.testing.assert_allclose(corr2[..., 3:], _unit_rays(K, hw) @ R_rel.T, atol=1e-5)
    with pytest.raises(ValueError):
        views.ray_map(K, T2, T0, hw, "wrong")


# ------------------------------------------------------------------------------ view dicts

_EXPECTED = {
    "img": (np.float32, 3), "true_shape": (np.int32, 1), "depthmap": (np.float32, 2),
    "camera_pose": (np.float32, 2), "camera_intrinsics": (np.float32, 2), "pts3d": (np.float32, 3),
    "valid_mask": (np.bool_, 2), "sky_mask": (np.bool_, 2), "ray_map": (np.float32, 3),
    "ref_cam_to_world": (np.float64, 2),
}
_BOOLS = ("img_mask", "ray_mask", "reset", "is_metric", "is_video", "camera_only", "depth_only",
          "single_view")
_STRS = ("dataset", "label", "instance")


def _views(res=(72, 128), n=2, **kw):
    rng = _rng(7)
    jit = views.draw_jitter(rng)
    zoom = views.draw_zoom(rng)
    out = []
    for i in range(n):
        f = _frame(i=i, **kw)
        out.append(views.make_view(
            f, res, rng, ref_cam_to_world=None if i == 0 else out[0]["ref_cam_to_world"], jitter=jit,
            img_mask=True, ray_mask=i > 0, reset=False, zoom=zoom, dataset="synthetic",
            label="s0", instance=f"{i}", idx=(5, 0, i)))
    return out


def test_make_view_keys_and_dtypes():
    vs = _views()
    v = vs[1]
    assert set(v) == set(_EXPECTED) | set(_BOOLS) | set(_STRS) | {"quantile", "idx", "rng",
                                                                  "dynamic_mask"}
    for k, (dt, nd) in _EXPECTED.items():
        assert isinstance(v[k], np.ndarray) and v[k].dtype == dt and v[k].ndim == nd, k
    H, W = 128, 72
    assert v["img"].shape == (3, H, W) and -1 <= v["img"].min() and v["img"].max() <= 1
    np.testing.assert_array_equal(v["true_shape"], [H, W])
    assert v["pts3d"].shape == (H, W, 3) and v["ray_map"].shape == (H, W, 6)
    assert v["dynamic_mask"].dtype == np.bool_ and v["dynamic_mask"].shape == (H, W)
    for k in _BOOLS:
        assert type(v[k]) is bool, k
    for k in _STRS:
        assert type(v[k]) is str, k
    assert isinstance(v["quantile"], np.float32) and isinstance(v["rng"], int)
    assert v["depth_only"] is False and v["camera_only"] is False and v["is_metric"] is True
    assert v["ray_mask"] is True and vs[0]["ray_mask"] is False and v["idx"] == (5, 0, 1)
    np.testing.assert_array_equal(v["sky_mask"], v["depthmap"] < 0)
    assert v["sky_mask"].any() and not (v["valid_mask"] & v["sky_mask"]).any()


def test_make_view_geometry_consistent():
    vs = _views()
    v0, v1 = vs
    # the portrait target rotated the landscape frames; the world pose of view 0 carries the
    # rotation, and every pose is relative to it
    T = _frame(i=0).cam_to_world
    np.testing.assert_allclose(v0["ref_cam_to_world"], views.pose_after_crop(T, views.R_ROT_CW), atol=1e-12)
    np.testing.assert_array_equal(v1["ref_cam_to_world"], v0["ref_cam_to_world"])
    np.testing.assert_array_equal(v0["camera_pose"], np.eye(4, dtype=np.float32))
    pts, valid = views.pointmap(v0["depthmap"], v0["camera_intrinsics"], v0["camera_pose"])
    np.testing.assert_array_equal(valid, v0["valid_mask"])
    np.testing.assert_allclose(pts, v0["pts3d"], rtol=1e-5, atol=1e-4)
    assert np.abs(v0["ray_map"][..., :3]).max() < 1e-6  # view 0 is the reference
    np.testing.assert_allclose(v1["ray_map"][0, 0, :3], v1["camera_pose"][:3, 3], atol=1e-6)
    rm = views.ray_map(v1["camera_intrinsics"], v1["camera_pose"], np.eye(4), v1["depthmap"].shape)
    np.testing.assert_allclose(v1["ray_map"], rm, atol=2e-6)
    # world points of view 1 land where frame 1's source depth says they are (in view 0's frame)
    f1 = _frame(i=1)
    T1 = views.relative_pose(v0["ref_cam_to_world"], f1.cam_to_world)
    _check_points_match_source(f1.depth_m, f1.K, T1, v1["pts3d"], v1["valid_mask"], v1["depthmap"])


def _translated(f, offset):
    T = f.cam_to_world.copy()
    T[:3, 3] += offset
    return dataclasses.replace(f, cam_to_world=T)


@pytest.mark.parametrize("lean", [False, True])
def test_far_world_frame_changes_nothing(lean):
    """Poses are relative (formed in float64) before any cast: a scene 1e4 m from the world origin
    gives the same views as the same scene at the origin."""
    offset = np.array([1e4, -1e4, 1e4])
    res = (96, 64)
    out = {}
    for name, off in (("near", np.zeros(3)), ("far", offset)):
        rng = _rng(5)
        jit, zoom = views.draw_jitter(rng), views.draw_zoom(rng)
        vs = []
        for i in range(3):
            f = _translated(_frame(i=i), off)
            ref = None if i == 0 else vs[0]["ref_cam_to_world"]
            vs.append(views.make_view(f, res, rng, ref_cam_to_world=ref, jitter=jit, img_mask=True,
                                      ray_mask=True, reset=False, zoom=zoom, lean=lean))
        if lean:
            from cut3r_data.sampling.finish import finish_views

            vs = [{k: v[0].numpy() if isinstance(v, torch.Tensor) else v for k, v in d.items()}
                  for d in finish_views(views.collate_views([vs]))]
        out[name] = vs
    for a, b in zip(out["near"], out["far"]):
        shift = b["ref_cam_to_world"][:3, 3] - a["ref_cam_to_world"][:3, 3]
        np.testing.assert_allclose(shift, offset, rtol=1e-12)
        np.testing.assert_array_equal(a["img"], b["img"])
        np.testing.assert_array_equal(a["valid_mask"], b["valid_mask"])
        for k in ("camera_pose", "pts3d", "ray_map"):
            scale = np.abs(a[k]).max()
            np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-5 * scale, err_msg=k)
    # the far scene in float32 world coordinates (what an absolute pose would carry) loses ~1 mm
    assert np.spacing(np.float32(1e4)) > 5e-4


def test_make_view_camera_only():
    v = _views(camera_only=True)[1]
    assert v["camera_only"] is True
    assert (v["depthmap"] == 0).all() and (v["pts3d"] == 0).all()
    assert not v["valid_mask"].any() and not v["sky_mask"].any()
    assert v["depthmap"].dtype == np.float32 and v["img"].shape == (3, 128, 72)
    assert np.isfinite(v["ray_map"]).all()


def test_make_view_single_view_identity_pose():
    vs = _views(single_view=True)
    for v in vs:
        assert v["single_view"] is True
        np.testing.assert_array_equal(v["camera_pose"], np.eye(4, dtype=np.float32))
        np.testing.assert_allclose(v["ray_map"][..., 3:],
                                   _unit_rays(v["camera_intrinsics"].astype(np.float64), (128, 72)),
                                   atol=1e-5)


def test_make_view_frame_valid_mask_and_no_dynamic():
    vm = np.ones((120, 160), bool)
    vm[:, :80] = False
    v = _views(res=(160, 120), valid_mask=vm, dynamic=False)[0]
    assert "dynamic_mask" not in v
    # the frame's valid mask removes the left half (aug_crop zoom crops at most a few columns)
    assert not v["valid_mask"][:, :70].any() and v["valid_mask"][:, 90:].any()
    assert (v["depthmap"][:, :70] <= 0).all()


def test_collate_views_shapes():
    a, b = _views(n=3), _views(n=3, dynamic=False)
    batch = views.collate_views([a, b])
    assert len(batch) == 3
    x = batch[1]
    assert x["img"].shape == (2, 3, 128, 72) and x["img"].dtype == torch.float32
    assert x["true_shape"].shape == (2, 2) and x["true_shape"].dtype == torch.int32
    assert x["pts3d"].shape == (2, 128, 72, 3) and x["ray_map"].shape == (2, 128, 72, 6)
    assert x["camera_pose"].shape == (2, 4, 4) and x["camera_intrinsics"].shape == (2, 3, 3)
    assert x["valid_mask"].dtype == torch.bool and x["valid_mask"].shape == (2, 128, 72)
    for k in _BOOLS:
        assert x[k].dtype == torch.bool and x[k].shape == (2,), k
    assert x["quantile"].dtype == torch.float32 and x["quantile"].shape == (2,)
    assert x["rng"].dtype == torch.int64
    assert x["dataset"] == ["synthetic", "synthetic"] and x["idx"] == [(5, 0, 1), (5, 0, 1)]
    # sample b has no dynamic mask: filled with False
    assert x["dynamic_mask"].shape == (2, 128, 72) and not x["dynamic_mask"][1].any()
    with pytest.raises(ValueError, match="number of views"):
        views.collate_views([a, b[:2]])
    with pytest.raises(ValueError, match="resolution"):
        views.collate_views([a, _views(res=(64, 64), n=3)])
