"""``python -m bench.allocator`` end to end: the tuned side must take (almost) no page faults where
glibc's defaults take thousands per view (a property of the allocator settings, not a timing)."""
from __future__ import annotations

import json
import platform

import pytest

from preprocess import runner

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt tuning is glibc-only")]


def test_tuned_main_process_stops_the_page_faults(tmp_path, capsys):
    from bench import allocator

    assert runner.run("synthetic", ["--out", str(tmp_path), "--num-scenes", "2", "--frames", "12",
                                    "--hw", "480", "640", "--no-progress"]) == 0
    capsys.readouterr()
    assert allocator.main(["--data-root", str(tmp_path), "--slug", "synthetic", "--batch", "2",
                           "--batches", "2", "--rounds", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    tuned, default = out["tuned"], out["default"]
    # 512x384 outputs are 2400 pages per view; with the defaults they fault in on every batch
    assert default["minor_faults_per_view"]["median"] > 500
    assert tuned["minor_faults_per_view"]["median"] < default["minor_faults_per_view"]["median"] / 10
    assert tuned["ms_per_view"]["median"] > 0
