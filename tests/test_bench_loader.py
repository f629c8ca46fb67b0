"""``python -m bench.loader`` runs end to end and reports every candidate the README quotes
(a smoke test of the measuring tool, not a timing: timings live in the benchmark's own output)."""
from __future__ import annotations

import json

import pytest

from preprocess import runner

pytestmark = pytest.mark.slow


def test_bench_loader_reports_every_candidate(tmp_path, capsys):
    from bench import loader

    for name, extra in (("root", []), ("root320", ["--max-side", "320"])):
        assert runner.run("synthetic", ["--out", str(tmp_path / name), "--num-scenes", "2", "--frames", "12",
                                        "--hw", "480", "640", "--no-progress", *extra]) == 0
    capsys.readouterr()
    assert loader.main(["--data-root", str(tmp_path / "root"), "--slug", "synthetic",
                        "--data-root-320", str(tmp_path / "root320"), "--seconds", "0.3", "--rounds", "1",
                        "--configs", "224x224_4views"]) == 0
    out = json.loads(capsys.readouterr().out)
    cfg = out["224x224_4views"]
    for cand in ("release", "lean", "lean_plus_finish", "complete", "decode_only", "lean_full_decode",
                 "complete_full_decode", "lean_stored_320", "complete_stored_320"):
        c = cfg["candidates"][cand]
        assert c["views_per_s"]["min"] > 0 and c["vs_release"]["min"] > 0, cand
        assert c["bytes_read_per_view"] > 0, cand
    assert cfg["reduced_decode_scale"] == 2
    assert set(cfg["finish_cpu_stages_ms_per_view"]) == {"jitter", "model_image", "pointmap_and_masks", "ray_map"}
    assert cfg["finish_ms_per_view"]["device"] == "cpu" and cfg["finish_ms_per_view"]["min"] > 0
    assert cfg["finish_view_by_view_ms_per_view"]["min"] > 0
    # one completion for the batch: the torch backend's op count no longer grows with the views
    ops = cfg["finish_torch_ops"]
    assert 0 < ops["batched"] < ops["view_by_view"] / 3
    assert set(cfg["targets_met_in_every_round"]) == {"complete_vs_release>=6.0", "lean_vs_release>=10.0"}
