"""The trainer: determinism, exact resume, checkpoints, logs, bad input, sweeps."""

import dataclasses
import json
import logging
import math
import shutil
from pathlib import Path

import pytest
import torch
from fixtures_train import tiny_train_config

from wam4d.config import AlignConfig
from wam4d.configtools import ConfigError
from wam4d.errors import Wam4dError
from wam4d.models import checkpoint as ck
from wam4d.outputs import claim_output
from wam4d.store.cache import FeatureCache
from wam4d.store.episodes import split_episodes
from wam4d.store.reader import CorruptCacheError
from wam4d.train.cli import sweep_configs
from wam4d.train.logs import interrupts_deferred
from wam4d.train.trainer import Trainer, lr_factor, train

LOSS_KEYS = ("loss/total", "loss/latent", "loss/action", "loss/motion", "loss/dest", "grad_norm")


def curve(run_dir):
    lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [(m["step"], tuple(m.get(k) for k in LOSS_KEYS)) for m in lines]


@pytest.fixture(scope="module")
def cached_run(tmp_path_factory, tiny_dataset, train_cache):
    out = tmp_path_factory.mktemp("cached") / "run"
    cfg = tiny_train_config(out, tiny_dataset, train_cache, steps=4, keep_last=1, log_every=2)
    train(cfg)
    return out, cfg


def test_checkpoint_logs_and_provenance_of_a_cached_run(cached_run, train_cache):
    out, cfg = cached_run
    assert [s for s, _ in ck.list_checkpoints(out)] == [4]  # keep_last = 1 pruned step 2
    state = ck.load_checkpoint(out)  # weights_only=True
    assert state["step"] == 4 and state["config"]["mode"] == "cached"
    assert {"model", "ema", "aligner", "optimizer", "scheduler", "rng", "meta"} <= set(state)
    meta = state["meta"]
    assert meta["cache"]["fingerprint"] == FeatureCache.open(train_cache).fingerprint
    assert meta["align"]["block"] == "blocks.1"  # floor(2/3 * 2)
    assert meta["cache"]["grid"] == [8, 8] and meta["model_hw"] == [32, 32]  # pooled 2x2
    assert set(meta["split"]["val"]).isdisjoint(meta["split"]["train"]) and meta["split"]["val"]
    assert len(meta["stats"]["action_mean"]) == 4
    from wam4d.train.align import frozen_projector, module_hash

    pz = frozen_projector(16, cfg.align.teacher_hidden, cfg.align.proj_dim, cfg.align.projector_seed)
    assert module_hash(pz) == meta["align"]["p_z_hash"]
    saved_pz = {k.removeprefix("p_z."): v for k, v in state["aligner"].items() if k.startswith("p_z.")}
    assert all(torch.equal(saved_pz[k], v) for k, v in pz.state_dict().items())
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == [2, 4]
    last = lines[-1]
    for key in ("loss/motion", "loss/dest", "lr", "grad_norm", "time/data_wait_share",
                "samples_per_s", "memory/peak_mb", "val/total", "val/motion"):
        assert math.isfinite(last[key]), key
    assert last["teacher_calls"] == 0
    assert list((out / "tb").glob("events.out.tfevents.*"))
    assert (out / "train_config.yaml").exists()


def test_same_seed_same_loss_curve(tmp_path, tiny_dataset):
    runs = []
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        cfg = tiny_train_config(tmp_path / name, tiny_dataset, steps=3, log_every=1, seed=seed)
        train(cfg)
        runs.append(curve(tmp_path / name))
    assert runs[0] == runs[1] and len(runs[0]) == 3
    assert runs[0] != runs[2]


@pytest.mark.parametrize("workers,accum,steps", [(2, 1, 6), (0, 2, 4)])
def test_resume_is_bit_exact_mid_epoch(tmp_path, tiny_dataset, train_cache, workers, accum, steps):
    half = steps // 2
    kw = dict(steps=steps, num_workers=workers, grad_accum=accum, log_every=1, ckpt_every=half,
              val_every=half)
    straight = Trainer(tiny_train_config(tmp_path / "straight", tiny_dataset, train_cache, **kw))
    assert steps * accum < straight.sampler.per_epoch  # the interruption falls mid-epoch
    straight.fit()
    cfg = tiny_train_config(tmp_path / "split", tiny_dataset, train_cache, **kw)
    Trainer(cfg).fit(until=half)
    assert [s for s, _ in ck.list_checkpoints(tmp_path / "split")] == [half]
    resumed = Trainer(cfg, resume=True)
    assert resumed.step_idx == half and resumed.sampler.start == half * accum
    resumed.fit()
    a, b = ck.load_checkpoint(tmp_path / "straight"), ck.load_checkpoint(tmp_path / "split")
    for part in ("model", "ema", "aligner"):
        assert all(torch.equal(a[part][k], b[part][k]) for k in a[part]), part
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert all(torch.equal(sa[i]["exp_avg"], sb[i]["exp_avg"]) for i in sa)
    assert curve(tmp_path / "straight") == curve(tmp_path / "split")


def test_run_dir_protection_overwrite_and_nan_loss(cached_run, tmp_path, tiny_dataset):
    out, cfg = cached_run
    with pytest.raises(Wam4dError, match="already holds a run; pass --resume"):
        Trainer(cfg)
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    with pytest.raises(Wam4dError, match="was written for .*copied or moved here"):
        Trainer(tiny_train_config(copy, tiny_dataset, steps=2), overwrite=True)  # its marker is out's
    claim_output(copy, "train")
    trainer = Trainer(tiny_train_config(copy, tiny_dataset, steps=2), overwrite=True)
    assert not (copy / "checkpoints").exists() and trainer.step_idx == 0
    with torch.no_grad():
        trainer.model.action_in.weight[0, 0] = float("nan")  # a diverged weight
    with pytest.raises(Wam4dError, match="step 0: non-finite loss \\(.*action.*lower train.lr"):
        trainer.step()


def test_resume_drops_a_torn_last_metrics_line(cached_run, tmp_path, caplog):
    out, cfg = cached_run
    run = tmp_path / "run"
    shutil.copytree(out, run)
    metrics = run / "metrics.jsonl"
    whole = metrics.read_text()
    metrics.write_text(whole + '{"step": 6, "loss/tot')  # the run was killed while writing it
    trainer = Trainer(dataclasses.replace(cfg, output=str(run)), resume=True)
    logger = logging.getLogger("wam4d")
    logger.addHandler(caplog.handler)
    try:
        trainer.fit(until=trainer.step_idx)  # the resume bookkeeping, no step
    finally:
        logger.removeHandler(caplog.handler)
    assert metrics.read_text() == whole
    assert "dropped its torn last line 3" in caplog.text
    assert ck.load_checkpoint(run)["threads"] == cfg.threads == 1
    assert "thread(s) per process" not in caplog.text  # resumed on the threads it had
    logger.addHandler(caplog.handler)
    try:
        Trainer(dataclasses.replace(cfg, output=str(run), threads=2), resume=True)
    finally:
        logger.removeHandler(caplog.handler)
        torch.set_num_threads(1)
    assert "trained on 1 thread(s) per process, this run has 2" in caplog.text
    assert "--train.threads=1 to keep it bitwise" in caplog.text
    metrics.write_text('{"step": 2}\n{"step": 3, "lo\n{"step": 4}\n')  # damage before the end
    with pytest.raises(Wam4dError, match=r"metrics.jsonl: line 2 is not a metrics record.*delete that line"):
        ck.trim_metrics(metrics, 4)


def test_bad_cache_inputs_fail_before_training(tmp_path, tiny_dataset, train_cache):
    cfg = tiny_train_config(tmp_path / "r1", tiny_dataset, train_cache, cache_fingerprint="0" * 20)
    with pytest.raises(Wam4dError, match="cache_fingerprint.*does not match"):
        Trainer(cfg)
    holed = tmp_path / "holed"
    shutil.copytree(train_cache, holed)
    FeatureCache.open(holed).marker_path(2).unlink()
    with pytest.raises(Wam4dError, match=r"lacks episode\(s\) \[2\].*wam4d extract --resume"):
        Trainer(tiny_train_config(tmp_path / "r2", tiny_dataset, holed))
    with pytest.raises(Wam4dError, match="does not exist; build it with `wam4d extract`"):
        Trainer(tiny_train_config(tmp_path / "r3", tiny_dataset, tmp_path / "nope"))
    with pytest.raises(ConfigError, match="train.align.layer: 5 is out of range.*blocks.0, blocks.1"):
        Trainer(tiny_train_config(tmp_path / "r4", tiny_dataset, train_cache,
                                  align=AlignConfig(layer=5)))


def test_corrupt_shards_are_refused_before_the_first_step(tmp_path, tiny_dataset, train_cache):
    damaged = tmp_path / "cache"
    shutil.copytree(train_cache, damaged)
    cache = FeatureCache.open(damaged)
    train_eps, val_eps = split_episodes(range(4), 0.25, 0)  # the split of tiny_train_config
    key = next(iter(cache.specs))
    shards = {ep: cache.specs[key].shard(damaged, ep) for ep in (train_eps[0], val_eps[0])}
    for ep, n in ((train_eps[0], 2500), (val_eps[0], 8)):  # many bits of a training episode, 8 bytes of val
        raw = bytearray(shards[ep].read_bytes())
        raw[100:100 + n] = bytes(b ^ 0x5A for b in raw[100:100 + n])
        shards[ep].write_bytes(bytes(raw))
    out = tmp_path / "run"
    with pytest.raises(CorruptCacheError) as err:
        Trainer(tiny_train_config(out, tiny_dataset, damaged))
    msg = str(err.value)
    assert isinstance(err.value, Wam4dError)  # the CLI prints it and exits 2, no traceback
    for ep, shard in shards.items():
        assert f"episode {ep}, {key}: {shard}:" in msg
    assert f"wam4d cache verify {damaged} --drop-corrupt" in msg and "wam4d extract --resume" in msg
    assert not (out / "checkpoints").exists() and not (out / "metrics.jsonl").exists()  # nothing trained


def test_cache_of_another_dataset_is_refused_and_one_without_identity_warns(
        tmp_path, tiny_dataset, recollected_dataset, train_cache, caplog):
    with pytest.raises(Wam4dError, match="was extracted from another dataset") as err:
        Trainer(tiny_train_config(tmp_path / "r1", recollected_dataset, train_cache))
    recorded = json.loads((train_cache / "dataset_identity.json").read_text())["digest"]
    assert str(tiny_dataset.resolve()) in str(err.value) and str(recollected_dataset) in str(err.value)
    assert recorded in str(err.value)
    old = tmp_path / "old_cache"
    shutil.copytree(train_cache, old)
    (old / "dataset_identity.json").unlink()  # as caches were before identities were recorded
    logging.getLogger("wam4d").addHandler(caplog.handler)
    try:
        trainer = Trainer(tiny_train_config(tmp_path / "r2", tiny_dataset, old, steps=1))
    finally:
        logging.getLogger("wam4d").removeHandler(caplog.handler)
    assert "extracted before wam4d recorded dataset identities" in caplog.text
    assert trainer.step_idx == 0 and trainer.parts.cache.path == old


def test_lr_schedule_warms_up_then_decays_to_the_floor():
    f = [lr_factor(s, 100, 0.05, 0.01) for s in range(100)]
    assert f[0] == pytest.approx(0.2) and f[4] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(f[4:], f[5:], strict=False))
    assert lr_factor(100, 100, 0.05, 0.01) == pytest.approx(0.01)


def test_sweeps_from_the_cli(tmp_path, tiny_dataset):
    from wam4d.cli.commands import main
    from wam4d.config import TrainConfig

    base = TrainConfig(output=str(tmp_path / "sw"))
    combos = sweep_configs(base, ["align.layer=1,2", "align.lambda_dest=0,0.01"])
    assert [n for n, _ in combos] == ["layer=1_lambda_dest=0", "layer=1_lambda_dest=0.01",
                                      "layer=2_lambda_dest=0", "layer=2_lambda_dest=0.01"]
    assert combos[1][1].align.lambda_dest == 0.01 and combos[2][1].align.layer == 2
    assert combos[3][1].output == str(tmp_path / "sw" / "layer=2_lambda_dest=0.01")
    with pytest.raises(ConfigError, match="the run folder.*holds a path separator"):
        sweep_configs(base, ["cache=../../elsewhere,x"])  # a value would put a run outside train.output
    cfg = tiny_train_config(tmp_path / "cli", tiny_dataset, steps=1)
    args = [f"--train.{k}={v}" for k, v in (("dataset", cfg.dataset), ("output", cfg.output),
                                              ("mode", "baseline"), ("preset", "tiny"),
                                              ("image_size", 32), ("steps", 1), ("batch_size", 4),
                                              ("frame_stride", 2), ("action_chunk", 4),
                                              ("num_workers", 0), ("threads", 1))]
    assert main(["train", "--sweep", "latent_weight=0,1", *args]) == 0
    for name in ("latent_weight=0", "latent_weight=1"):
        state = ck.load_checkpoint(tmp_path / "cli" / name)
        assert state["config"]["latent_weight"] == float(name[-1])
    assert main(["train", *args]) == 2  # the run directory exists: refused without --resume


def test_ctrl_c_during_logging_is_held_until_the_log_is_written():
    # a KeyboardInterrupt inside TensorBoard's writer leaves its close() hanging forever
    import os
    import signal

    done = []
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # even if SIGINT is ignored
    try:
        with pytest.raises(KeyboardInterrupt):
            with interrupts_deferred():
                os.kill(os.getpid(), signal.SIGINT)
                done.append("logged")
        assert done == ["logged"]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        with interrupts_deferred():  # no interrupt: nothing raised
            done.append("again")
        assert done == ["logged", "again"]
    finally:
        signal.signal(signal.SIGINT, before)


def test_interrupted_run_checkpoints_and_resumes(tmp_path, tiny_dataset):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    args = [sys.executable, "-m", "wam4d.cli", "train", f"--train.dataset={tiny_dataset}",
            f"--train.output={out}", "--train.mode=baseline", "--train.preset=tiny",
            "--train.image_size=32", "--train.frame_stride=2", "--train.action_chunk=4",
            "--train.batch_size=4", "--train.num_workers=0", "--train.threads=1",
            "--train.log_every=1", "--train.ckpt_every=100000", "--train.val_every=100000"]
    env = {**os.environ, "WAM4D_QUIET": "1"}
    # A suite started in the background by a non-interactive shell has SIGINT ignored, and a
    # child inherits that: start the trainer as an interactive shell would, SIGINT at default.
    proc = subprocess.Popen([*args, "--train.steps=100000"], env=env, stdout=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
                            stderr=subprocess.PIPE, text=True)
    metrics = out / "metrics.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and (not metrics.exists() or len(metrics.read_text().splitlines()) < 2):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert "re-run with --resume" in err
    (step, _), = ck.list_checkpoints(out)
    assert step >= 2
    res = subprocess.run([*args, f"--train.steps={step + 1}", "--resume"], env=env,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert ck.load_checkpoint(out)["step"] == step + 1


def test_bf16_autocast_path(tmp_path, tiny_dataset, train_cache):
    # the GPU default (precision auto -> bf16) exercised on CPU: finite losses, fp32 alignment terms
    trainer = Trainer(tiny_train_config(tmp_path / "bf16", tiny_dataset, train_cache, steps=1,
                                        precision="bf16"))
    m = trainer.step()
    assert all(math.isfinite(m[k]) for k in LOSS_KEYS)
    assert trainer.model.blocks[0].qkv.weight.dtype == torch.float32  # master weights stay fp32


def test_resume_refuses_a_changed_video_target_scale(cached_run, tmp_path):
    out, cfg = cached_run
    run = tmp_path / "run"
    shutil.copytree(out, run)
    path = ck.resolve(run)
    state = ck.load_checkpoint(path)
    had = state["meta"]["model_config"]["target_scale"]
    state["meta"]["model_config"]["target_scale"] = 2.0 * had  # as if measured on other data
    ck.save_checkpoint(run, state["step"], state, 1)
    with pytest.raises(Wam4dError, match="video target scale .* the data it was trained on"):
        Trainer(dataclasses.replace(cfg, output=str(run)), resume=True)


def test_compiled_step_follows_the_eager_one(tmp_path, tiny_dataset, train_cache):
    """train.compile: the step runs compiled (validation stays eager); from the same weights its
    losses and gradient norm are the eager step's to float rounding; the checkpoint keeps the
    eager keys. L_motion compares frame differences of nearly equal student features (a tiny
    model at initialisation on near-static frames), which turn rounding into 0.1 % of the loss,
    so it gets a looser bound; later steps part further (Adam scales rounding-sized gradient
    differences up)."""
    runs = {}
    for name, on in (("eager", False), ("compiled", True)):
        trainer = Trainer(tiny_train_config(tmp_path / name, tiny_dataset, train_cache, steps=2,
                                            compile=on))
        assert (trainer.forward is trainer.net) != on
        runs[name] = [trainer.step() for _ in range(2)]
        trainer.save()
    first_e, first_c = runs["eager"][0], runs["compiled"][0]
    loose = {"loss/motion": 1e-2, "loss/total": 1e-3}
    for k in LOSS_KEYS:
        assert first_c[k] == pytest.approx(first_e[k], rel=loose.get(k, 1e-4), abs=1e-6), k
    assert all(math.isfinite(runs["compiled"][1][k]) for k in LOSS_KEYS)
    eager, compiled = (ck.load_checkpoint(tmp_path / n)["model"] for n in ("eager", "compiled"))
    assert list(compiled) == list(eager)


def test_bf16_on_a_cpu_without_bf16_units_warns(tmp_path, tiny_dataset, monkeypatch, caplog):
    """The probe agrees with the kernel's CPU flags; bf16 where it is emulated is named slower."""
    from wam4d.train import trainer as trainer_module

    flags = Path("/proc/cpuinfo").read_text().split()
    assert trainer_module.cpu_has_bf16() == ("avx512_bf16" in flags or "amx_bf16" in flags)
    for native in (False, True):
        monkeypatch.setattr(trainer_module, "cpu_has_bf16", lambda native=native: native)
        caplog.clear()
        with caplog.at_level("WARNING", logger="wam4d.train"):
            Trainer(tiny_train_config(tmp_path / f"bf16_{native}", tiny_dataset, precision="bf16"))
        assert ("without bf16 instructions" in caplog.text) != native
