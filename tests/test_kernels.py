"""The fast paths of issue 12 against their references: numba kernels vs the torch kernels, the
count-sort percentile vs ``np.percentile``, depth rules after the crop vs before it, deferred jitter
tables vs op-by-op jitter, the zero-copy depth decode vs ``np.load``, and reduced JPEG decoding vs
full decoding."""
from __future__ import annotations

import io
import itertools

import numpy as np
import pytest
import torch
import zstandard

from cut3r_data import imageio, kernels
from cut3r_data.imageio import cv2
from cut3r_data.sampling import finish, views
from cut3r_data.store import schema


def _rng(seed=0):
    return np.random.default_rng(seed)


# ------------------------------------------------------------------------------ float16 depth


def test_f16_to_f32_every_bit_pattern():
    pats = np.arange(1 << 16, dtype=np.uint16).view(np.float16).reshape(256, 256)
    got = kernels.f16_to_f32(pats)
    want = pats.astype(np.float32)
    assert got.dtype == np.float32 and got.shape == (256, 256)
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))  # NaN payloads included
    strided = pats[::3, 1::2]
    assert np.array_equal(kernels.f16_to_f32(strided), strided.astype(np.float32), equal_nan=True)


def _reference_threshold(d32: np.ndarray, q: float, sky_min, depth_max):
    d = d32.copy()
    if sky_min is not None:
        d[d >= sky_min] = schema.SKY_DEPTH
    if depth_max is not None:
        d[d > depth_max] = 0.0
    v = d[d > 0]
    return np.percentile(v, q) if v.size else None


def _depth_cases():
    rng = _rng(3)
    for n in (1, 2, 3, 51, 101, 151, 251, 1001, 5001):  # n - 1 a multiple of 50: g rounds to ~1
        yield f"n{n}", (rng.random(n) * 30).astype(np.float16), None, None
    ties = rng.integers(1, 6, 4000).astype(np.float16)  # few distinct values, many ties
    yield "ties", ties, None, None
    big = (rng.gamma(2.0, 40.0, (480, 640))).astype(np.float16)
    big[rng.random(big.shape) < 0.1] = 0
    big[:20] = -1
    big[20:30, :50] = 1500.0
    big[30, :7] = np.inf
    big[31, :3] = np.nan
    yield "frame", big, None, None
    yield "frame_sky", big, 1000.0, None
    yield "frame_range", big, None, 80.0
    yield "frame_both", big, 1000.0, 200.0
    yield "none_valid", np.full((5, 5), -1, np.float16), None, None
    yield "all_above", np.full((5, 5), 50, np.float16), None, 10.0


@pytest.mark.parametrize("q", [98.0, 50.0, 0.0, 100.0, 99.9])
@pytest.mark.parametrize("case", list(_depth_cases()), ids=lambda c: c[0])
def test_far_threshold_equals_numpy_percentile(case, q):
    _, d16, sky_min, depth_max = case
    d32 = d16.astype(np.float32)
    with np.errstate(invalid="ignore"):
        ref = _reference_threshold(d32, q, sky_min, depth_max)
    got = views.far_threshold(d16, q, sky_min=sky_min, depth_max=depth_max)
    if ref is None:
        assert got is None
        return
    assert got is not None
    # the rule's effect is identical: the same pixels are dropped
    with np.errstate(invalid="ignore"):
        assert np.array_equal(d32 > ref, d32 > got)
    if np.isfinite(ref):
        assert np.float32(ref) == np.float32(got), (ref, got)


def _old_rules(d32, spec_kw, fg, bg_drop):
    """The loader's former full-frame depth rules (copy, sky, range, np.percentile, background)."""
    d = d32.copy()
    if spec_kw.get("sky_min") is not None:
        d[d >= spec_kw["sky_min"]] = schema.SKY_DEPTH
    if spec_kw.get("depth_max") is not None:
        d[d > spec_kw["depth_max"]] = 0.0
    if spec_kw.get("far_percentile") is not None:
        v = d[d > 0]
        if v.size:
            d[d > np.percentile(v, spec_kw["far_percentile"])] = 0.0
    if bg_drop and fg is not None:
        d[~fg & (d > 0)] = 0.0
    return d


@pytest.mark.parametrize("spec_kw", [{"sky_min": 1000.0, "far_percentile": 98.0},
                                     {"depth_max": 60.0, "far_percentile": 98.0},
                                     {"depth_max": 200.0}, {"sky_min": 655.0}, {}])
@pytest.mark.parametrize("res,zoom", [((224, 224), 0), ((512, 384), 9), ((160, 224), 5), ((96, 64), 15)])
def test_depth_rules_after_the_crop_equal_rules_before_it(spec_kw, res, zoom):
    rng = _rng(7)
    H0, W0 = 480, 640
    d = rng.gamma(2.0, 30.0, (H0, W0)).astype(np.float16)
    d[rng.random(d.shape) < 0.05] = 0
    d[:40] = 1200.0
    fg = np.zeros((H0, W0), bool)
    fg[100:300, 200:400] = True
    K = np.array([[500.0, 0, 317.3], [0, 500.0, 244.8], [0, 0, 1]])
    rgb = np.zeros((H0, W0, 3), np.uint8)
    d32 = d.astype(np.float32)
    for bg in (False, True):
        old = views.crop_resize(rgb, _old_rules(d32, spec_kw, fg, bg), K, res, rng, zoom=zoom,
                                masks={"dynamic_mask": fg})
        far = (views.far_threshold(d, spec_kw["far_percentile"], sky_min=spec_kw.get("sky_min"),
                                   depth_max=spec_kw.get("depth_max"))
               if spec_kw.get("far_percentile") is not None else None)
        rules = views.DepthRules(spec_kw.get("sky_min"), spec_kw.get("depth_max"), far, bg)
        new = views.crop_resize(rgb, d, K, res, rng, zoom=zoom, masks={"dynamic_mask": fg})
        assert new.depth.dtype == np.float32
        got = rules.apply(new.depth.copy(), new.masks["dynamic_mask"])
        assert np.array_equal(got, old.depth), (spec_kw, res, bg)
        assert np.array_equal(new.K, old.K)


def test_make_view_never_writes_into_the_frame():
    rng = _rng(1)
    d = (rng.random((48, 64)) * 20 + 1).astype(np.float32)
    frame = type("F", (), {"rgb": np.zeros((48, 64, 3), np.uint8), "depth_m": d, "K": np.array(
        [[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]]), "cam_to_world": np.eye(4)})()
    before = d.copy()
    v = views.make_view(frame, (64, 48), rng, ref_cam_to_world=None, jitter=None, img_mask=True,
                        ray_mask=False, reset=False, aug_crop=1,
                        depth_rules=views.DepthRules(depth_max=10.0))
    assert np.array_equal(d, before)
    assert (v["depthmap"][before > 10.0] == 0).all() and (v["depthmap"] <= 10.0).all()


# ------------------------------------------------------------------------------ depth member decode


def _npy_zst(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return zstandard.ZstdCompressor(level=3, write_content_size=True).compress(buf.getvalue())


def test_decode_depth_is_the_stored_array_without_a_copy():
    d = (_rng(2).random((37, 53)) * 40).astype(np.float16)
    data = _npy_zst(d)
    got = schema.decode_depth(data)
    assert got.dtype == np.float16 and not got.flags.writeable and np.array_equal(got, d)
    assert np.array_equal(schema.decode_member(schema.DEPTH_MEMBER, data), d.astype(np.float32))
    # a second frame with the same header (the cached parse) decodes its own values
    d2 = d + np.float16(1)
    assert np.array_equal(schema.decode_depth(_npy_zst(d2)), d2)
    # a column-major file (np.save of a Fortran-order array) decodes to the same values, C-order
    f = schema.decode_depth(_npy_zst(np.asfortranarray(d)))
    assert f.flags.c_contiguous and np.array_equal(f, d)


@pytest.mark.parametrize("bad,match", [
    (lambda: b"not zstd at all", "does not decode"),
    (lambda: _npy_zst(np.zeros((4, 5), np.float32)), "must be 2-D float16"),
    (lambda: _npy_zst(np.zeros((4, 5, 2), np.float16)), "must be 2-D float16"),
    (lambda: zstandard.ZstdCompressor(write_content_size=True).compress(b"\x93NUMPY garbage here"),
     "does not decode"),
    (lambda: zstandard.ZstdCompressor(write_content_size=True).compress(
        _npy_zst_raw(np.zeros((4, 5), np.float16))[:-3]), "data bytes"),
])
def test_decode_depth_rejects_bad_members(bad, match):
    with pytest.raises(schema.SchemaError, match=match):
        schema.decode_depth(bad())


def _npy_zst_raw(arr):
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


# ------------------------------------------------------------------------------ jitter tables


@pytest.mark.parametrize("order", list(itertools.permutations(views.JITTER_OPS)))
def test_deferred_tables_equal_op_by_op_jitter(order):
    rng = _rng(4)
    x = cv2.GaussianBlur(rng.integers(0, 256, (40, 56, 3), dtype=np.uint8), (5, 5), 0)
    j = views.Jitter(1.31, 0.62, 1.4, 0.07, order)
    ref = x
    for op in order:  # one op at a time, each fully applied
        ref = views.apply_jitter(ref, views.Jitter(**{op: getattr(j, op)}))
    y, lut = views.jitter_deferred(x, j)
    got = y if lut is None else cv2.LUT(y, lut)
    assert np.array_equal(got, ref)
    assert np.array_equal(views.apply_jitter(x, j), ref)
    if order[-1] in ("brightness", "contrast"):
        assert lut is not None  # the trailing table is handed back, not applied


# ------------------------------------------------------------------------------ completion kernels


def _batch(B=3, H=37, W=53, seed=0):
    rng = _rng(seed)
    img = torch.from_numpy(rng.integers(0, 256, (B, H, W, 3), dtype=np.uint8))
    depth = rng.gamma(2.0, 3.0, (B, H, W)).astype(np.float32)
    depth[:, :4] = 0
    depth[:, 4:7] = -1
    depth[0, 10, :5] = [np.inf, np.nan, -np.inf, 1e-30, 3e38]
    K = np.stack([np.array([[40.0 + b, 0, 26.3], [0, 41.0, 18.1 - b], [0, 0, 1]]) for b in range(B)])
    T = np.stack([np.eye(4)] * B)
    for b in range(1, B):
        T[b, :3, :3] = cv2.Rodrigues(rng.normal(size=3) * 0.3)[0]
        T[b, :3, 3] = rng.normal(size=3)
    params = torch.tensor([[1.2, 0.8, 1.3, 0.05], [0.7, 1.4, 0.6, -0.08], [1.0, 1.0, 1.0, 0.0]][:B],
                          dtype=torch.float32)
    order = torch.tensor([[3, 1, 0, 2], [0, 2, 3, 1], [0, 1, 2, 3]][:B])
    return img, params, order, torch.from_numpy(depth), torch.from_numpy(K).float(), torch.from_numpy(T).float()


@pytest.mark.parametrize("convention", ["release", "correct"])
@pytest.mark.parametrize("with_ref", [False, True])
def test_cpu_kernels_equal_torch_kernels_bit_for_bit(convention, with_ref):
    img, params, order, depth, K, T = _batch()
    ref = T[1:2].expand(3, 4, 4).contiguous() if with_ref else None
    cpu = finish.complete_arrays(img, params, order, depth, K, T, ref, convention, backend="cpu")
    tt = finish.complete_arrays(img, params, order, depth, K, T, ref, convention, backend="torch")
    for k in ("pts3d", "valid_mask", "sky_mask", "ray_map"):
        assert cpu[k].dtype == tt[k].dtype and cpu[k].shape == tt[k].shape, k
        if k == "ray_map" and with_ref:
            # inv(ref) @ c2w: numpy's and torch's LAPACK / matmul may round float64 differently
            torch.testing.assert_close(cpu[k], tt[k], rtol=1e-6, atol=1e-7)
            continue
        assert torch.equal(cpu[k], tt[k]), (k, (cpu[k].float() - tt[k].float()).abs().max())
    # the model image: the OpenCV jitter (with its trailing table folded in) then the same scaling
    want = finish.model_image_torch(finish.jitter_torch(img, params, order, backend="opencv"))
    assert torch.equal(cpu["img"], want)
    assert cpu["valid_mask"][0, 10, :5].tolist() == [False, False, False, True, True]


def test_auto_backend_picks_the_cpu_kernels_on_cpu_tensors():
    img, params, order, depth, K, T = _batch(B=2, seed=5)
    auto = finish.complete_arrays(img, params, order, depth, K, T, None)
    cpu = finish.complete_arrays(img, params, order, depth, K, T, None, backend="cpu")
    assert all(torch.equal(auto[k], cpu[k]) for k in cpu)
    with pytest.raises(ValueError, match="backend"):
        finish.complete_arrays(img, params, order, depth, K, T, None, backend="numba")


# ------------------------------------------------------------------------------ reduced JPEG decode


def _textured(H0=480, W0=640, seed=0):
    rng = _rng(seed)
    base = cv2.GaussianBlur((rng.random((H0 // 8, W0 // 8, 3)) * 255).astype(np.uint8), (0, 0), 1.0)
    img = cv2.resize(base, (W0, H0), interpolation=cv2.INTER_CUBIC)
    cv2.circle(img, (W0 // 2 - 20, H0 // 2 - 40), 30, (255, 255, 255), -1)
    return imageio.encode_jpeg(img, 95)


def test_reduced_decode_scale():
    K = np.array([[320.0, 0, 320], [0, 320, 240], [0, 0, 1]])
    assert views.reduced_decode_scale((640, 480), K, (224, 224)) == 2
    assert views.reduced_decode_scale((640, 480), K, (512, 384)) == 1
    assert views.reduced_decode_scale((640, 480), K, (112, 80)) == 4
    assert views.reduced_decode_scale((640, 480), K, (79, 59), aug_crop=1) == 8
    # 7.5-10x below: 1/8 would enlarge at the largest zoom, 1/4 would leave > 1.5x to bilinear
    assert views.reduced_decode_scale((640, 480), K, (64, 48)) == 1
    assert views.reduced_decode_scale((640, 480), K, (224, 224), aug_crop=40) == 1  # a large zoom enlarges
    off = np.array([[320.0, 0, 150.0], [0, 320, 240], [0, 0, 1]])  # pp far off centre: small window
    assert views.reduced_decode_scale((640, 480), off, (224, 224)) == 1


def _shift(a, b):
    ga, gb = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float32) for x in (a, b))
    # cv2.phaseCorrelate reports a constant offset for identical images: subtract it
    return np.subtract(cv2.phaseCorrelate(ga, gb)[0], cv2.phaseCorrelate(ga, ga)[0])


@pytest.mark.parametrize("K,res", [
    (np.array([[500.0, 0, 319.5], [0, 500, 239.5], [0, 0, 1]]), (224, 224)),
    (np.array([[500.0, 0, 319.5], [0, 500, 239.5], [0, 0, 1]]), (160, 224)),  # rotated crop
    (np.array([[500.0, 0, 300.5], [0, 500, 239.5], [0, 0, 1]]), (112, 80)),   # 1/4
])
def test_reduced_decode_samples_the_same_grid(K, res):
    data = _textured()
    full = imageio.decode_rgb(data)
    depth = np.ones(full.shape[:2], np.float32)
    S = views.reduced_decode_scale(full.shape[1::-1], K, res)
    small = imageio.decode_rgb(data, S)
    assert S > 1 and small.shape[:2] == (-(-480 // S), -(-640 // S))
    for zoom in (0, 8, 15):
        a = views.crop_resize(full, depth, K, res, _rng(), zoom=zoom)
        b = views.crop_resize(small, depth, K, res, _rng(), zoom=zoom, rgb_scale=S)
        assert np.array_equal(a.K, b.K) and np.array_equal(a.depth, b.depth) and a.rotated == b.rotated
        assert b.rgb.shape == a.rgb.shape
        diff = np.abs(a.rgb.astype(np.float64) - b.rgb)
        assert diff.mean() < 1.5, diff.mean()
        assert np.abs(_shift(a.rgb, b.rgb)).max() < 0.15


def test_crop_resize_rejects_a_mismatched_reduced_image():
    K = np.array([[500.0, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])
    depth = np.ones((480, 640), np.float32)
    with pytest.raises(ValueError, match="1/2 decode"):
        views.crop_resize(np.zeros((200, 320, 3), np.uint8), depth, K, (224, 224), _rng(), rgb_scale=2)
    with pytest.raises(ValueError, match="rgb_scale"):
        views.crop_resize(np.zeros((160, 214, 3), np.uint8), depth, K, (224, 224), _rng(), rgb_scale=3)
    with pytest.raises(ValueError, match="full size"):
        views.crop_resize(np.zeros((240, 320, 3), np.uint8), None, K, (224, 224), _rng(), rgb_scale=2)
    with pytest.raises(ValueError, match="reduce"):
        imageio.decode_rgb(_textured(), 3)


def test_reader_float16_depth_and_reduced_rgb(tmp_path):
    from cut3r_data import open_processed
    from cut3r_data.store import shards
    from tests.conftest import make_frame

    rng = _rng(9)
    meta = schema.SceneMeta(slug="synthetic", split="train", scene_id="s0", is_metric=True, is_dynamic=False,
                            is_video=True, depth_source="render")
    shards.write_frames(tmp_path / "synthetic", "synthetic", [(meta, [make_frame(rng, i, 48, 64) for i in range(3)])])
    ds = open_processed(tmp_path / "synthetic")
    sid = ds.scene_ids()[0]
    full = ds.read_frame(sid, 1)
    f16 = ds.read_frame(sid, 1, depth_float16=True, rgb_reduce=2)
    assert f16.depth_m.dtype == np.float16 and np.array_equal(f16.depth_m.astype(np.float32), full.depth_m)
    assert f16.rgb.shape == (24, 32, 3) and full.rgb.shape == (48, 64, 3)
    K, wh = ds.frame_geometry(sid, 1)
    assert wh == (64, 48) and np.array_equal(K, full.K)


def test_kernels_compile_without_a_cache_where_numba_cannot_place_one(monkeypatch, caplog):
    import numba

    real = numba.njit

    def refusing(*args, **kw):
        if kw.get("cache"):
            raise RuntimeError("cannot cache function 'f': no locator available for file 'x'")
        return real(*args, **kw)

    monkeypatch.setattr(numba, "njit", refusing)

    def twice(a):
        return a * 2

    f = kernels._njit(twice)
    assert f(21) == 42 and "compiling it in every process" in caplog.text
