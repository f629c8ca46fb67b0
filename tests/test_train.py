"""Trainer on CPU with the tiny model: overfitting, DDP gradients, exact resume, non-finite skips, SIGTERM."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from cut3r_data.sampling.loader import Source, build_loader
from cut3r_data.sampling.mix import build_mix, write_mix
from cut3r_train import train as train_mod
from cut3r_train import losses, step
from cut3r_train.losses import criterion
from cut3r_train.model import CUT3R, get_config
from preprocess import runner

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "manifests" / "demo.toml"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_data")
    assert runner.run("synthetic", ["--out", str(root), "--num-scenes", "3",
                                     "--frames", "8", "--hw", "72", "96",
                                     "--no-progress"]) == 0
    mix_path = root / "mix.json"
    write_mix(build_mix(DEMO, root)[0], mix_path)
    return root, mix_path


def _batch(root, n=4, views=3, seed=0):
    loader = build_loader([Source("synthetic", str(root / "synthetic"), 16)], resolutions=[(64, 48)],
                          num_views=views, batch_size=n, seed=seed, aug_crop=1, color_jitter=False)
    return next(iter(loader))


def test_overfits_a_fixed_batch(data):
    root, _ = data
    torch.manual_seed(0)
    views = _batch(root)
    model = CUT3R(get_config("tiny"))
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    halved = None
    for k in range(120):  # until the loss has halved, then 10 steps more: it must stay there
        loss, _ = criterion(views, model(views))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if halved is None and losses[-1] < 0.5 * losses[0]:
            halved = k
        if halved is not None and k == halved + 10:
            break
    assert halved is not None and len(losses) == halved + 11, (losses[0], min(losses))
    assert max(losses[halved:]) < 0.5 * losses[0], losses[halved:]


def _ddp_worker(rank, world, init_file, batch, out):
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world))
    torch.distributed.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    torch.manual_seed(0)
    model = CUT3R(get_config("tiny").replace(always_add_masked_ray_token=True))
    ddp = torch.nn.parallel.DistributedDataParallel(train_mod.Runner(model), find_unused_parameters=True)
    half = batch[0]["img"].shape[0] // world
    part = [{k: (v[rank * half:(rank + 1) * half] if isinstance(v, torch.Tensor) else v[rank * half:(rank + 1) * half])
             for k, v in view.items()} for view in batch]
    outs, _ = ddp(part)
    loss, _ = criterion(part, outs)
    loss.backward()
    if rank == 0:
        torch.save({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}, out)
    torch.distributed.destroy_process_group()


def test_two_process_ddp_gradients_equal_one_process(data, tmp_path):
    root, _ = data
    # The release's masked-ray-token quirk makes a sample's output depend on whether *other* samples
    # of the batch carry ray maps (the release's ARCroco3DStereo quirk), which no data split can reproduce; the comparison
    # runs with the token always added, on a batch that has ray-map views.
    batch = _batch(root, n=4)
    assert any(bool(v["ray_mask"].any()) for v in batch)
    torch.manual_seed(0)
    model = CUT3R(get_config("tiny").replace(always_add_masked_ray_token=True))
    loss, _ = criterion(batch, model(batch))
    loss.backward()
    ref = {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
    out = tmp_path / "grads.pt"
    torch.multiprocessing.spawn(_ddp_worker, args=(2, str(tmp_path / "init"), batch, str(out)), nprocs=2)
    got = torch.load(out, weights_only=True)
    assert set(got) == set(ref)
    for n in ref:
        torch.testing.assert_close(got[n], ref[n], atol=2e-6, rtol=1e-4, msg=n)


def _train(mix, out, *extra):
    return train_mod.main(["--stage", str(DEMO), "--mix", str(mix), "--out", str(out), "--log-every", "1",
                           "--no-progress", "--save-every", "1000", *extra])


def _losses(run):
    """Training lines of metrics.jsonl (validation lines, ``{"iteration", "validation"}``, left out)."""
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [x for x in lines if "validation" not in x]


def test_exact_resume(data, tmp_path):
    _, mix = data
    assert _train(mix, tmp_path / "full", "--max-steps", "10") == 0
    assert _train(mix, tmp_path / "cut", "--max-steps", "4") == 0
    assert _train(mix, tmp_path / "cut", "--max-steps", "10") == 0
    full, cut = _losses(tmp_path / "full"), _losses(tmp_path / "cut")
    assert [r["iteration"] for r in cut] == list(range(1, 11))
    assert [r["loss"] for r in cut] == [r["loss"] for r in full]
    assert [r["lr"] for r in cut] == [r["lr"] for r in full]
    ck = torch.load(tmp_path / "cut" / "checkpoint-last.pt", weights_only=True)
    assert ck["iteration"] == 10 and set(ck) >= {"model", "optimizer", "scheduler", "loader", "rng"}


def test_nonfinite_losses_are_skipped_then_abort(data, tmp_path, monkeypatch):
    _, mix = data
    calls = {"n": 0}
    real = losses.criterion

    def flaky(views, preds, *a, **k):
        loss, parts = real(views, preds, *a, **k)
        calls["n"] += 1
        return (loss * float("nan"), parts) if calls["n"] in (2, 3) else (loss, parts)

    monkeypatch.setattr(losses, "criterion", flaky)
    assert _train(mix, tmp_path / "a", "--max-steps", "5") == 0
    assert _losses(tmp_path / "a")[-1]["nonfinite"] == 2
    monkeypatch.setattr(losses, "criterion", lambda v, p, *a, **k: (real(v, p)[0] * float("nan"), {}))
    with pytest.raises(FloatingPointError, match="non-finite"):
        _train(mix, tmp_path / "b", "--max-steps", "5", "--max-nonfinite", "2")


def test_sigterm_saves_and_exits_143(data, tmp_path):
    _, mix = data
    run = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "cut3r_train", "--stage", str(DEMO), "--mix", str(mix), "--out",
                          str(run), "--log-every", "1", "--no-progress", "--epochs", "50"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (run / "metrics.jsonl").exists():
        time.sleep(0.2)
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 143, err  # a preempted run must not look finished to a scheduler
    assert "SIGTERM" in err
    ck = torch.load(run / "checkpoint-last.pt", weights_only=True)
    assert ck["iteration"] == len(_losses(run)) > 0


def _grads(views, fn):
    torch.manual_seed(0)
    model = CUT3R(get_config("tiny"))
    for p in model.encoder_parameters():  # long-context stages freeze the encoder
        p.requires_grad_(False)
    loss = fn(train_mod.Runner(model), views)
    return loss, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def test_tbptt_single_chunk_equals_standard_and_chunks_detach(data):
    import contextlib

    from cut3r_train.losses import LossConfig

    root, _ = data
    views = _batch(root, n=2, views=4)
    none = contextlib.nullcontext
    kw = {"accum": 1, "sync": True, "autocast": none, "loss_cfg": LossConfig(), "dist": step.Dist()}
    l1, g1 = _grads(views, lambda r, v: step.standard_step(r, v, **kw).loss)
    l2, g2 = _grads(views, lambda r, v: step.tbptt_step(r, v, chunk=4, grad_chunks=4, **kw).loss)
    assert abs(l1 - l2) < 1e-6 and set(g1) == set(g2)
    for n in g1:
        torch.testing.assert_close(g1[n], g2[n], atol=1e-6, rtol=1e-5, msg=n)
    # Two chunks of two views, gradients from the last chunk only: the first chunk's views still
    # shape the state but send no gradient (the state is detached at the boundary).
    l3, g3 = _grads(views, lambda r, v: step.tbptt_step(r, v, chunk=2, grad_chunks=1, **kw).loss)
    assert torch.isfinite(torch.tensor(l3)) and g3 and set(g3) <= set(g1)
    assert any(not torch.equal(g3[n], g1[n]) for n in g3)


def test_metrics_logger_drops_lines_past_the_resumed_iteration(tmp_path):
    from cut3r_train.metrics_log import MetricsLogger

    m = MetricsLogger(tmp_path, enabled=True, tensorboard=False)
    for it in range(1, 8):
        m.log(it, {"loss": float(it)})
    m.close()
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 8, "lo')  # a line cut by kill -9
    m = MetricsLogger(tmp_path, enabled=True, resume_from=5, tensorboard=False)  # checkpoint at 5
    for it in range(6, 9):
        m.log(it, {"loss": float(it)})
    m.close()
    assert [r["iteration"] for r in _losses(tmp_path)] == list(range(1, 9))


def _sum_worker(rank, world, init_file, out):
    from types import SimpleNamespace

    torch.distributed.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    fake = SimpleNamespace(loader=SimpleNamespace(resampled=3 + 4 * rank), dist=step.Dist(rank, rank, world),
                           device=torch.device("cpu"))
    total = train_mod.Trainer.resampled_total(fake)
    signum, save = train_mod.Trainer.agree(fake, 15 if rank == 1 else 0, rank == 0)
    if rank == 0:
        torch.save({"total": total, "signum": signum, "save": save}, out)
    torch.distributed.destroy_process_group()


@pytest.mark.slow  # two spawned processes with a gloo group: ~30 s on a 2-core machine
def test_resampled_sum_and_stop_decision_are_agreed_over_ranks(tmp_path):
    out = tmp_path / "sum.pt"
    torch.multiprocessing.spawn(_sum_worker, args=(2, str(tmp_path / "init"), str(out)), nprocs=2)
    # rank 0 resampled 3 frames, rank 1 resampled 7; only rank 1 got SIGTERM, only rank 0's save was due
    assert torch.load(out, weights_only=True) == {"total": 10, "signum": 15, "save": True}


def test_find_unused_parameters_only_where_needed():
    tiny = get_config("tiny")
    assert not train_mod.needs_unused_parameters(long_context=False, encoder_frozen=False, model_cfg=tiny)
    assert not train_mod.needs_unused_parameters(long_context=True, encoder_frozen=True, model_cfg=tiny)
    assert train_mod.needs_unused_parameters(long_context=True, encoder_frozen=False, model_cfg=tiny)
    assert train_mod.needs_unused_parameters(long_context=False, encoder_frozen=False,
                                             model_cfg=tiny.replace(always_add_masked_ray_token=True))


@pytest.mark.parametrize("rays", [False, True])
def test_standard_step_reaches_every_parameter(data, rays):
    # Why DDP needs no find_unused_parameters for the standard rollout: every trainable parameter
    # gets a gradient, with and without ray-map inputs in the batch.
    root, _ = data
    views = _batch(root, n=2, views=3)
    for v in views[1:]:
        v["ray_mask"] = torch.full_like(v["ray_mask"], rays)
    model = CUT3R(get_config("tiny"))
    step.standard_step(train_mod.Runner(model), views, accum=1, sync=True, autocast=contextlib.nullcontext,
                       loss_cfg=losses.LossConfig(), dist=step.Dist())
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing[:10]
