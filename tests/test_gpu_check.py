"""``bench/gpu_check.sh``, the one-command GPU measurement, is ready to run where a GPU is lent:
its preflight names what is missing before any measurement starts, and its CPU run (the same
script, tiny model) prints the JSON the README describes."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp_path: Path, *args: str, env: dict[str, str] | None = None, timeout: float = 600):
    full = {**os.environ, "PYTHON": sys.executable, "WHEELS": str(tmp_path / "no-wheels"), **(env or {})}
    return subprocess.run(["bash", str(ROOT / "bench" / "gpu_check.sh"), *args], cwd=ROOT, env=full,
                          capture_output=True, text=True, timeout=timeout)


def test_preflight_names_a_missing_import_and_the_fix(tmp_path):
    stubs = tmp_path / "stubs"
    stubs.mkdir()
    (stubs / "zstandard.py").write_text("raise ImportError('no zstandard on this machine')\n")
    pp = os.pathsep.join([str(stubs), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    r = _run(tmp_path, "cpu", env={"PYTHONPATH": pp}, timeout=120)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "cannot import zstandard" in r.stderr and "bench/gpu_wheels.sh" in r.stderr
    assert r.stdout == ""  # nothing measured


def _stub_wheel(folder: Path, name: str) -> Path:
    """A minimal pure-Python wheel holding a module ``name`` that imports (files by PEP 427)."""
    import zipfile

    folder.mkdir(parents=True, exist_ok=True)
    whl = folder / f"{name}-0.0.1-py3-none-any.whl"
    info = f"{name}-0.0.1.dist-info"
    files = {f"{name}.py": "FROM_WHEEL = True\n",
             f"{info}/METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.0.1\n",
             f"{info}/WHEEL": "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n"}
    files[f"{info}/RECORD"] = "".join(f"{k},,\n" for k in [*files, f"{info}/RECORD"])
    with zipfile.ZipFile(whl, "w") as z:
        for k, v in files.items():
            z.writestr(k, v)
    return whl


def test_carried_wheels_are_installed_before_the_preflight(tmp_path):
    stubs = tmp_path / "stubs"
    stubs.mkdir()
    (stubs / "zstandard.py").write_text("raise ImportError('no zstandard on this machine')\n")
    pp = os.pathsep.join([str(stubs), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    _stub_wheel(tmp_path / "whl", "zstandard")  # the carried wheel shadows the machine's (missing) one
    r = _run(tmp_path, "cpu", env={"PYTHONPATH": pp, "WHEELS": str(tmp_path / "whl"), "PREFLIGHT_ONLY": "1"},
             timeout=180)
    assert r.returncode == 0 and "preflight: ok" in r.stderr, r.stderr
    r = _run(tmp_path, "cpu", env={"PYTHONPATH": pp, "PREFLIGHT_ONLY": "1"}, timeout=120)
    assert r.returncode == 2 and "cannot import zstandard" in r.stderr  # without the wheel


def test_preflight_refuses_cuda_without_a_device(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    r = _run(tmp_path, "cuda", timeout=120)
    assert r.returncode == 2 and "sees no CUDA device" in r.stderr, r.stderr


@pytest.mark.slow
def test_cpu_run_prints_the_finish_and_step_figures(tmp_path):
    r = _run(tmp_path, "cpu")
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["finish_ms_per_view"]["device"] == "cpu" and out["finish_ms_per_view"]["min"] > 0
    assert out["loader_candidates"]["lean_plus_finish"]["views_per_s"]["min"] > 0
    train = out["train"]
    assert train["finish_in_step"] is True and train["finish_ms_per_view"] > 0
    assert 0 < train["finish_share_of_step"] < 1
    # the full iteration, batches from the trainer's loader over the rendered data
    assert train["loader_workers"] >= 1 and len(train["loader_iteration_s_all"]) == 2
    assert 0 < train["loader_wait_s_median"] < train["loader_iteration_s_median"]
