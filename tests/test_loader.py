"""The training loader end to end on shards: views, resets, camera-only, failures, exact resume."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from cut3r_data.store import schema, shards
from cut3r_data.sampling.loader import LoaderFailureError, Source, build_loader
from preprocess import runner
from tests.conftest import make_frame

RES = [(64, 48), (48, 64)]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("mixroot")
    assert runner.run("synthetic", ["--out", str(root), "--num-scenes", "4",
                                     "--frames", "10", "--hw", "72", "96",
                                     "--no-progress"]) == 0
    rng = np.random.default_rng(0)
    sv = [(schema.SceneMeta(slug="eden", split="train", scene_id=f"img{k}", is_metric=True, is_dynamic=False,
                            is_video=False, single_view=True, depth_source="render"),
           [make_frame(rng, 0, 48, 64, masks=False)]) for k in range(6)]
    shards.write_frames(root / "eden", "eden", sv)
    co = [(schema.SceneMeta(slug="realestate10k", split="train", scene_id="seq0", is_metric=False,
                            is_dynamic=False, is_video=True, camera_only=True, depth_source="none"),
           [make_frame(rng, i, 48, 64, camera_only=True, masks=False) for i in range(8)])]
    shards.write_frames(root / "realestate10k", "realestate10k", co)
    return root


def _loader(root, slugs=("synthetic",), counts=(24,), **kw):
    args = dict(resolutions=RES, num_views=4, min_views=2, batch_size=2, seed=3, aug_crop=4)
    args.update(kw)
    return build_loader([Source(s, str(root / s), c) for s, c in zip(slugs, counts)], **args)


def test_batches_have_the_model_keys(root):
    loader = _loader(root)
    batches = list(loader)
    assert len(batches) == 12
    for b in batches:
        h, w = b[0]["img"].shape[-2:]
        assert (w, h) in RES and 2 <= len(b) <= 4
        for v, view in enumerate(b):
            assert view["img"].dtype == torch.float32 and view["img"].shape == (2, 3, h, w)
            assert view["pts3d"].shape == (2, h, w, 3) and view["ray_map"].shape == (2, h, w, 6)
            assert view["valid_mask"].dtype == torch.bool and view["camera_pose"].shape == (2, 4, 4)
            if v == 0:
                assert view["img_mask"].all() and not view["ray_mask"].any()
            assert (view["img_mask"] | view["ray_mask"]).all()
        # pointmaps in world coordinates agree with depth, K and pose
        v0 = b[0]
        d, K, T = v0["depthmap"][0].numpy(), v0["camera_intrinsics"][0].numpy(), v0["camera_pose"][0].numpy()
        vv, uu = np.nonzero(d > 0)
        x = (uu - K[0, 2]) * d[vv, uu] / K[0, 0]
        y = (vv - K[1, 2]) * d[vv, uu] / K[1, 1]
        pw = np.stack([x, y, d[vv, uu]], 1) @ T[:3, :3].T + T[:3, 3]
        np.testing.assert_allclose(v0["pts3d"][0].numpy()[vv, uu], pw, rtol=1e-4, atol=1e-4)
    ray_used = sum(bool(view["ray_mask"].any()) for b in batches for view in b[1:])
    assert ray_used > 0  # metric data does get raymap inputs


def test_single_view_stacks_reset_and_use_identity_poses(root):
    for b in _loader(root, ("eden",), (8,)):
        for view in b:
            assert view["reset"].all() and view["single_view"].all()
            assert torch.equal(view["camera_pose"], torch.eye(4).expand(2, 4, 4))


def test_camera_only_has_no_depth_and_no_raymaps(root):
    for b in _loader(root, ("realestate10k",), (8,)):
        for view in b:
            assert view["camera_only"].all() and not view["valid_mask"].any()
            assert not view["ray_mask"].any()  # non-metric


def test_exact_resume_mid_epoch_with_workers(root):
    full = list(_loader(root, ("synthetic", "eden"), (20, 8), num_workers=2))
    first = _loader(root, ("synthetic", "eden"), (20, 8), num_workers=2)
    it = iter(first)
    for _ in range(5):
        next(it)
    state = first.state_dict()
    resumed = _loader(root, ("synthetic", "eden"), (20, 8), num_workers=0)
    resumed.load_state_dict(state)
    rest = list(resumed)
    assert len(rest) == len(full) - 5
    for a, b in zip(rest, full[5:]):
        assert len(a) == len(b)
        for va, vb in zip(a, b):
            for k in ("img", "depthmap", "pts3d", "ray_map", "camera_pose", "img_mask", "ray_mask"):
                assert torch.equal(va[k], vb[k]), k


def test_raymap_convention_is_selectable(root):
    a = next(iter(_loader(root, raymap_convention="release")))
    b = next(iter(_loader(root, raymap_convention="correct")))
    assert torch.allclose(a[0]["ray_map"], b[0]["ray_map"], atol=1e-6)  # same for the reference view
    assert not torch.equal(a[-1]["ray_map"], b[-1]["ray_map"])


def _corrupt_depth(ds_dir, rows):
    import pyarrow.parquet as pq

    index = pq.read_table(ds_dir / "index.parquet").to_pylist()
    for r in rows:
        row = index[r]
        p = ds_dir / row["shard"]
        data = bytearray(p.read_bytes())
        data[row["depth_offset"]: row["depth_offset"] + row["depth_size"]] = b"\0" * row["depth_size"]
        p.write_bytes(bytes(data))


def test_corrupted_frame_is_resampled_and_counted(root, tmp_path):
    import shutil

    d = tmp_path / "synthetic"
    shutil.copytree(root / "synthetic", d)
    _corrupt_depth(d, [0, 1, 2, 3, 10, 11, 12])
    loader = build_loader([Source("synthetic", str(d), 40)], resolutions=RES, num_views=4, batch_size=2,
                          seed=1)
    n = sum(1 for _ in loader)
    assert n == 20 and loader.resampled > 0
    _corrupt_depth(d, range(40))
    with pytest.raises(LoaderFailureError, match="verify"):
        list(build_loader([Source("synthetic", str(d), 40)], resolutions=RES, num_views=4, batch_size=2))


def test_lean_views_finished_on_device_equal_full_views(root):
    from cut3r_data.sampling.finish import finish_views
    from cut3r_data.sampling.views import collate_views

    lean = _loader(root, ("synthetic",), (8,)).dataset
    full = _loader(root, ("synthetic",), (8,), lean=False).dataset
    assert lean.lean and not full.lean
    for key in [(0, 3, 0, 4, 11), (0, 17, 1, 3, 12)]:
        a = finish_views(collate_views([lean[key]]))
        b = collate_views([full[key]])
        for va, vb in zip(a, b):
            assert set(va) == set(vb)
            for k in ("img", "pts3d", "ray_map"):
                torch.testing.assert_close(va[k], vb[k], atol=2e-5, rtol=1e-5)
            for k in ("valid_mask", "sky_mask", "camera_pose", "depthmap", "img_mask"):
                assert torch.equal(va[k], vb[k]), k


@pytest.mark.parametrize("backend,per_call", [("cpu", 64), ("torch", 64), ("torch", 5)])
def test_one_completion_per_batch_equals_one_per_view(root, backend, per_call):
    from cut3r_data.sampling.finish import _LEAN_KEYS, complete_arrays, finish_views
    from cut3r_data.sampling.views import collate_views

    ds = _loader(root, ("synthetic",), (8,)).dataset
    batch = collate_views([ds[(0, 3, 0, 4, 11)], ds[(0, 5, 0, 4, 12)]])
    ref = batch[0]["camera_pose"]
    want = [complete_arrays(*(v[k] for k in _LEAN_KEYS), v["depthmap"], v["camera_intrinsics"],
                            v["camera_pose"], ref, "release", backend=backend) for v in batch]
    got = finish_views(batch, backend=backend, max_images_per_call=per_call)  # 5: calls of 2 views
    assert len(got) == 4 and all(g["img"].shape[0] == 2 for g in got)
    for g, w in zip(got, want):
        assert not set(_LEAN_KEYS) & set(g)
        for k, t in w.items():
            assert torch.equal(g[k], t), k
    calls = len({g["img"].untyped_storage().data_ptr() for g in got})  # one result storage per call
    assert calls == {("cpu", 64): 4, ("torch", 64): 1, ("torch", 5): 2}[backend, per_call]
    # the input batch is left as it was (lean keys still there, nothing added)
    assert all("img_u8" in v and "img" not in v for v in batch)


def test_posed_single_view_sources_are_sampled_as_videos(tmp_path):
    """A single-view source preprocessed with --poses (real poses, single_view off) is drawn as
    ordered sequences of one scene with its relative poses, not as independent resets."""
    rng = np.random.default_rng(5)
    posed = [(schema.SceneMeta(slug="smartportraits", split="train", scene_id=f"rec{k}", is_metric=True,
                               is_dynamic=False, is_video=True, single_view=False, depth_source="sensor"),
              [make_frame(rng, i, 48, 64, masks=False) for i in range(8)]) for k in range(2)]
    shards.write_frames(tmp_path / "smartportraits", "smartportraits", posed)
    loader = _loader(tmp_path, ("smartportraits",), (6,))
    assert loader.dataset.specs[0].mode == "video"
    n_batches = 0
    for b in loader:
        n_batches += 1
        assert not any(view["reset"].any() for view in b) and not b[0]["single_view"].any()
        assert any(not torch.allclose(view["camera_pose"][0], torch.eye(4, dtype=view["camera_pose"].dtype),
                                      atol=1e-4) for view in b[1:])
    assert n_batches == 3
    mixed = posed + [(schema.SceneMeta(slug="smartportraits", split="train", scene_id="one", is_metric=True,
                                       is_dynamic=False, is_video=False, single_view=True, depth_source="sensor"),
                      [make_frame(rng, 0, 48, 64, masks=False)])]
    shards.write_frames(tmp_path / "mixed" / "smartportraits", "smartportraits", mixed)
    with pytest.raises(ValueError, match="mixes single-view scenes and posed scenes"):
        _loader(tmp_path / "mixed", ("smartportraits",), (6,))


def test_reduced_jpeg_decode_changes_only_the_image(root):
    """Where the target is at most half the stored size the loader decodes the JPEG reduced
    (libjpeg DCT scaling): the geometry, depth and masks are those of the full decode, the image
    is close to it, and ``reduced_decode=False`` turns the lever off."""
    from cut3r_data.sampling import views

    res = [(40, 28)]  # 2.2-2.4x below the 96x72 frames: decoded at 1/2
    on = _loader(root, resolutions=res).dataset
    off = _loader(root, resolutions=res, reduced_decode=False).dataset
    ds = on._ds[0]
    K, wh = ds.frame_geometry(ds.scene_ids()[0], 0)
    assert views.reduced_decode_scale(wh, K, res[0], aug_crop=on.aug_crop) == 2
    changed = 0
    for key in [(0, 3, 0, 4, 11), (0, 17, 0, 3, 12), (0, 25, 0, 4, 13)]:
        for a, b in zip(on[key], off[key]):
            assert set(a) == set(b)
            for k, va in a.items():
                if k == "img_u8":
                    d = np.abs(va.astype(np.int16) - b[k])
                    assert d.mean() < 6, d.mean()
                    changed += int(d.any())
                elif isinstance(va, np.ndarray):
                    assert np.array_equal(va, b[k]), k
    assert changed > 0


def test_main_process_allocator_is_tuned_only_where_it_does_pixel_work(root, monkeypatch):
    from cut3r_data.sampling import loader as L

    calls = []
    monkeypatch.setattr(L, "tune_allocator", lambda: calls.append(1) or True)
    next(iter(_loader(root)))  # no workers, views completed on the CPU: this process works
    assert calls == [1]
    next(iter(_loader(root, tune_main_allocator=False)))
    assert calls == [1]
    assert _loader(root, num_workers=2, device="cpu").does_pixel_work_here()
    assert _loader(root, num_workers=2, device=None).does_pixel_work_here()
    assert not _loader(root, num_workers=2, device="cuda").does_pixel_work_here()
