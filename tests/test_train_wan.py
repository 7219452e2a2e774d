"""The ``wan`` backbone: diffusers' Wan transformer + VAE through the one trainer (tiny random
configs, real diffusers classes)."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from fixtures_train import TINY_WAN_ARGS, tiny_wan_config

from wam4d.configtools import ConfigError
from wam4d.errors import Wam4dError
from wam4d.models import BACKBONES
from wam4d.models import checkpoint as ck
from wam4d.store.cache import FeatureCache
from wam4d.train.align import Aligner, LossOptions, latent_frame_groups
from wam4d.train.step import Objective, Weights, draw_noise
from wam4d.train.trainer import Trainer, train

DATA = dict(image_h=64, image_w=64, future_frames=4, action_dim=4, action_chunk=4, state_dim=8,
            text_dim=512)


def tiny_wan(**fields):
    torch.manual_seed(0)
    return BACKBONES.get("wan")("default", **{**DATA, **fields}, **TINY_WAN_ARGS)


def window_batch(b=2, frames=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"frames": torch.randint(0, 256, (b, frames, 64, 64, 3), generator=g, dtype=torch.uint8),
            "actions": torch.randn(b, 4, 4, generator=g), "state": torch.randn(b, 8, generator=g),
            "text": torch.randn(b, 512, generator=g)}


@pytest.fixture(scope="module")
def cached_run(tmp_path_factory, tiny_dataset, train_cache):
    out = tmp_path_factory.mktemp("wan") / "cached"
    cfg = tiny_wan_config(out, tiny_dataset, train_cache)
    Trainer(cfg).fit()
    return out, cfg


def test_cached_run_trains_aligns_the_default_block_and_records_wan(cached_run, train_cache):
    out, _ = cached_run
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == [1, 2, 3]
    for key in ("loss/latent", "loss/action", "loss/motion", "loss/dest", "val/motion", "grad_norm"):
        assert all(math.isfinite(m[key]) for m in lines if key in m), key
    assert lines[0]["loss/total"] != lines[-1]["loss/total"]
    state = ck.load_checkpoint(out)
    meta = state["meta"]
    assert meta["backbone"] == "wan" and meta["align"]["block"] == "transformer.blocks.1"  # floor(2/3*2)
    assert meta["cache"]["grid"] == [8, 8] and meta["cache"]["fingerprint"] == FeatureCache.open(
        train_cache).fingerprint
    mc = meta["model_config"]
    assert mc["init"] == "random" and mc["vae"]["is_residual"] and mc["transformer"]["num_layers"] == 2
    # the frozen VAE did not move; the transformer did
    first = tiny_wan(target_scale=mc["target_scale"])  # the same seed as the run (seed 0)
    vae = {k: v for k, v in state["model"].items() if k.startswith("latent.")}
    assert vae and all(torch.equal(v, first.state_dict()[k]) for k, v in vae.items())
    assert not torch.equal(state["model"]["transformer.blocks.0.attn1.to_q.weight"],
                           first.state_dict()["transformer.blocks.0.attn1.to_q.weight"])


@pytest.mark.parametrize("mode", ["baseline", "online"])
def test_three_steps_in_baseline_and_online_mode(tmp_path, tiny_dataset, tiny_cache, mode):
    cfg = tiny_wan_config(tmp_path / mode, tiny_dataset, tiny_cache if mode == "online" else "", mode=mode,
                     ema=0.0, val_windows=1)
    last = train(cfg)
    assert math.isfinite(last["loss/total"]) and math.isfinite(last["loss/action"])
    assert ("loss/motion" in last) == (mode == "online")
    assert (last["teacher_calls"] >= 1) == (mode == "online")
    assert [s for s, _ in ck.list_checkpoints(tmp_path / mode)] == [2, 3]


def test_alignment_gradient_reaches_the_blocks_up_to_the_hooked_one_only():
    model = tiny_wan()
    aligner = Aligner(model.cfg.width, 6, proj_dim=8, student_hidden=8, teacher_hidden=8,
                      projector_seed=0, options=LossOptions())
    obj = Objective(model, aligner, "transformer.blocks.0", Weights(), teacher_grid=(8, 8))
    batch = window_batch()
    losses = obj(batch, draw_noise(model, 2, 0, torch.device("cpu")), torch.randn(2, 5, 64, 6))
    (losses["motion"] + losses["dest"]).backward()

    def reached(module):
        return any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())

    assert [reached(b) for b in model.transformer.blocks] == [True, False]
    assert not reached(model.action) and not reached(model.transformer.proj_out)
    assert reached(model.transformer.patch_embedding) and reached(aligner.p_h)
    assert all(p.grad is None for p in model.latent.parameters())  # the VAE is frozen
    obj.zero_grad()
    torch.nn.init.normal_(model.action.out.weight)  # zero at init: as after a first update
    losses = obj(batch, draw_noise(model, 2, 0, torch.device("cpu")), torch.randn(2, 5, 64, 6))
    losses["action"].backward()  # the action head trains the backbone too (joint training)
    assert reached(model.transformer.blocks[1]) and reached(model.action)


def test_latent_frames_are_the_vaes_own_frame_groups():
    """The VAE's latent j >= 1 depends on window frames 4(j-1)+1 .. 4j, which is what
    ``latent_frame_groups`` averages the teacher over."""
    model = tiny_wan(future_frames=8)
    frames = torch.rand(1, 9, 3, 64, 64) * 2 - 1
    base = model.encode_frames(frames)
    assert base.shape == (1, 3, 16, 8)
    groups = latent_frame_groups(9, model.latent.temporal_factor)
    assert groups == [[0], [1, 2, 3, 4], [5, 6, 7, 8]]
    for f in range(9):
        moved = frames.clone()
        moved[:, f] = -moved[:, f]
        changed = (model.encode_frames(moved) - base).abs().flatten(2).amax(-1)[0] > 1e-6
        owner = next(j for j, g in enumerate(groups) if f in g)
        # a frame changes its own latent and (the VAE is causal) later ones, never earlier ones
        assert changed.tolist() == [j >= owner for j in range(3)], (f, changed)
    with pytest.raises(Wam4dError, match="1 \\+ 4m frames"):
        model.encode_frames(frames[:, :8])


def test_cached_teacher_frames_are_matched_to_latent_frames_by_frame_id(cached_run, train_cache):
    out, cfg = cached_run
    trainer = Trainer(dataclasses.replace(cfg, output=str(out.with_name("probe"))))
    batch = trainer._next_batch()
    ids = batch["frame_ids"].numpy()
    assert (ids[:, 1:] - ids[:, :-1] == 1).all() and ids.shape == (2, 5)
    cache = FeatureCache.open(train_cache)
    reader, p = cache.reader(), trainer.parts
    from wam4d.train.build import target_rms

    # the video target's scale was measured on the VAE's latents, not on pixels
    assert p.model.cfg.target_scale != pytest.approx(target_rms(p.arrays, p.train_windows, p.spec,
                                                                "residual"), rel=1e-3)
    matched = trainer.objective.match_teacher(batch["teacher"].float())
    assert matched.shape == (2, 2, 16, 16)  # 2 latent frames on the 4x4 token grid

    def pooled(ep, frame_ids):  # the cache read by frame id, pooled 8x8 -> 4x4 by hand
        z = torch.from_numpy(reader.read(p.view, p.feature, int(ep), frame_ids)).float()
        return z.reshape(len(frame_ids), 4, 2, 4, 2, -1).mean(dim=(2, 4)).reshape(len(frame_ids), 16, -1)

    for i, (ep, f) in enumerate(zip(batch["episode"].numpy(), ids, strict=True)):
        assert torch.allclose(matched[i, 0], pooled(ep, f[:1])[0], atol=1e-6)
        assert torch.allclose(matched[i, 1], pooled(ep, f[1:5]).mean(0), atol=1e-6)
        # one frame off (latent 1 = frames 0..3) is a different target
        assert not torch.allclose(matched[i, 1], pooled(ep, f[0:4]).mean(0), atol=1e-4)


def test_resume_is_bit_exact(cached_run, tmp_path):
    straight, cfg = cached_run
    split = dataclasses.replace(cfg, output=str(tmp_path / "split"))
    Trainer(split).fit(until=2)
    resumed = Trainer(split, resume=True)
    assert resumed.step_idx == 2
    resumed.fit()
    a, b = ck.load_checkpoint(straight), ck.load_checkpoint(tmp_path / "split")
    assert a["step"] == b["step"] == 3
    for part in ("model", "ema", "aligner"):
        assert all(torch.equal(a[part][k], b[part][k]) for k in a[part]), part


def test_checkpoint_round_trip_through_load_policy(cached_run, tiny_dataset):
    from wam4d.models.policy import load_policy
    from wam4d.models.wan import WanWam

    out, _ = cached_run
    policy = load_policy(out)
    state = ck.load_checkpoint(out)
    assert isinstance(policy.model, WanWam) and policy.step == 3
    assert all(torch.equal(v, state["ema"][k]) for k, v in policy.model.state_dict().items())
    from wam4d.store.episodes import DatasetSource

    image = DatasetSource(tiny_dataset).frames(0, policy.camera, np.arange(1))[0]
    s = np.zeros(policy.state_dim, np.float32)
    chunk = policy.act(image, s, policy.instructions[0], flow_steps=2, seed=3)
    assert chunk.shape == (4, 4) and np.isfinite(chunk).all()
    assert np.array_equal(chunk, policy.act(image, s, policy.instructions[0], flow_steps=2, seed=3))
    feats = policy.block_features(image, s, policy.instructions[0], [0, 1])
    assert feats[1].shape == (2, 16, policy.model.cfg.width)  # latent frames x tokens x width
    video = policy.predict_video(image, s, policy.instructions[0], flow_steps=1)
    assert video.shape == (4, 64, 64, 3) and video.dtype == np.uint8  # the 4 decoded future frames


def test_pretrained_folder_loads_locally_and_random_init_must_be_asked_for(tmp_path, caplog):
    model = tiny_wan()
    model.transformer.save_pretrained(tmp_path / "wan" / "transformer")
    model.latent.vae.save_pretrained(tmp_path / "wan" / "vae")
    build = BACKBONES.get("wan")
    with caplog.at_level("WARNING", logger="wam4d.train"):
        loaded = build("default", **DATA, video_target="residual", pretrained=str(tmp_path / "wan"))
    assert "predicts the velocity of whole latents" in caplog.text
    assert loaded.cfg.init == "pretrained" and loaded.cfg.transformer["patch_size"] == [1, 1, 1]
    ref = model.state_dict()
    assert all(torch.equal(v, ref[k]) for k, v in loaded.state_dict().items()
               if k.startswith(("transformer.", "latent.")))
    with pytest.raises(ConfigError, match="init: random"):
        build("default", **DATA, transformer={"num_layers": 2})
    with pytest.raises(Wam4dError, match="no transformer/config.json"):
        build("default", **DATA, pretrained=str(tmp_path))
    with pytest.raises(ConfigError, match="unknown transformer option"):
        build("default", **DATA, init="random", transformer={"layers": 2})
    with pytest.raises(ConfigError, match="attention_head_dim 16"):
        build("default", **DATA, init="random", transformer={"attention_head_dim": 16})
    with pytest.raises(ConfigError, match="train.future_frames 2"):
        build("default", **{**DATA, "future_frames": 2}, init="random")
    with pytest.raises(ConfigError, match="no presets"):
        build("tiny", **DATA, init="random")


def test_fsdp_with_activation_checkpointing_matches_the_plain_run(cached_run, tmp_path):
    import torch.distributed as dist

    from wam4d.models.policy import load_policy

    straight, cfg = cached_run
    run = dataclasses.replace(cfg, output=str(tmp_path / "fsdp"), parallel="fsdp",
                              activation_checkpointing=True)
    trainer = Trainer(run)  # one process: a one-rank group, the blocks sharded and recomputed
    try:
        trainer.fit()
    finally:
        if trainer.owns_group and dist.is_initialized():
            dist.destroy_process_group()
    assert list((tmp_path / "fsdp" / "checkpoints").glob("step_*.dcp"))

    def losses(path):
        lines = [json.loads(x) for x in (path / "metrics.jsonl").read_text().splitlines()]
        return [[m[k] for k in ("loss/total", "loss/latent", "loss/action", "loss/motion")]
                for m in lines]

    assert np.allclose(losses(tmp_path / "fsdp"), losses(straight), rtol=1e-5, atol=0)
    policy = load_policy(tmp_path / "fsdp")
    ref = ck.load_checkpoint(straight)["ema"]
    assert all(torch.allclose(v, ref[k], rtol=1e-4, atol=1e-6)
               for k, v in policy.model.state_dict().items())


def test_bf16_autocast_step(tmp_path, tiny_dataset, train_cache):
    """What a GPU runs by default (precision auto = bf16): Wan keeps its norms in float32."""
    last = train(tiny_wan_config(tmp_path / "bf16", tiny_dataset, train_cache, precision="bf16", steps=2,
                            val_every=2, ema=0.0, val_windows=1))
    assert all(math.isfinite(last[k]) for k in ("loss/total", "loss/motion", "val/total"))


def test_one_eval_episode_on_metaworld_with_video_decoded_through_the_vae(cached_run, tmp_path):
    """``wam4d eval`` on a ``wan`` checkpoint: a clean rollout and its video prediction."""
    from wam4d.analysis.run import evaluate
    from wam4d.config import EvalConfig
    from wam4d.eval.rollout import read_episodes

    out, _ = cached_run
    cfg = EvalConfig(checkpoint=str(out), output=str(tmp_path / "eval"), tasks=("reach-v3",),
                     episodes_per_task=1, horizon=8, workers=1, videos_per_condition=0,
                     perturbations=(), suite=(), videopred_episodes=1, videopred_samples=2,
                     flow_steps=2, name="wan")
    summary = evaluate(cfg, "rollouts")
    [episode] = read_episodes(tmp_path / "eval" / "rollouts" / "wan" / "clean")
    assert episode["task"] == "reach-v3" and 0 < episode["length"] <= 8
    assert 0.0 <= summary["conditions"]["clean"]["overall"]["success_rate"] <= 1.0
    doc = evaluate(cfg, "videopred")
    clean = doc["conditions"]["clean"]
    # 4 future frames per prediction (one latent frame decoded by the causal VAE), scored
    # against the simulator's frames 1..4 steps ahead that the 8-step episode reached
    assert len(clean["pairs"]) == 4 and clean["pairs"][0] > 0
    assert 0.0 < clean["psnr"] < 100.0 and -1.0 <= clean["ssim"] <= 1.0
    assert clean["baselines"]["copy"]["pairs"] == clean["pairs"]


def test_latents_encoded_once_train_as_per_batch_and_are_verified(cached_run, tmp_path,
                                                                     tiny_dataset):
    """store.latents: the VAE runs once per window before training, the curve is the per-batch
    one, a second run reuses the files, another window gets another folder, damage is refused."""
    from wam4d.config import StoreConfig
    from wam4d.models.inputs import normalise_frames
    from wam4d.train.data import window_starts
    from wam4d.train.latents import prepare_latents

    straight, cfg = cached_run
    store = StoreConfig(latents=True, latents_dir=str(tmp_path / "latents"))
    trainer = Trainer(dataclasses.replace(cfg, output=str(tmp_path / "run")), store=store)
    trainer.fit()

    def losses(path):
        lines = [json.loads(x) for x in (path / "metrics.jsonl").read_text().splitlines()]
        return [m[k] for m in lines for k in ("loss/total", "loss/latent", "loss/action",
                                              "loss/motion", "val/total") if k in m]

    assert np.allclose(losses(tmp_path / "run"), losses(straight), rtol=1e-5, atol=0)
    p, lat = trainer.parts, trainer.latents
    assert lat.path.parent == tmp_path / "latents" and (lat.path / "identity.json").is_file()
    assert ck.load_checkpoint(tmp_path / "run")["meta"]["latents"]["digest"] == lat.digest
    ep, t = p.train_windows[len(p.train_windows) // 2]
    frames = normalise_frames(torch.from_numpy(p.arrays.frames[ep][t + p.spec.offsets]))[None]
    assert lat.window(ep, t).shape == (2, 16, 8)  # 1 + 1 latent frames, 4x4 positions, z = 8
    assert torch.allclose(torch.from_numpy(lat.window(ep, t)), p.model.encode_frames(frames)[0],
                          atol=1e-6)
    episodes = p.train_eps + p.val_eps
    digest = p.meta["dataset"]["identity"]["digest"]
    files = sorted(lat.path.glob("episode_*"))
    assert len(files) == 2 * len(episodes)  # one array and one marker per episode
    stamps = [f.stat().st_mtime_ns for f in files]
    again = prepare_latents(p.model, p.info, digest, p.arrays, p.spec, p.hw, p.starts, tmp_path / "latents")
    assert again.digest == lat.digest and [f.stat().st_mtime_ns for f in files] == stamps
    spec2 = dataclasses.replace(p.spec, frame_stride=2)
    starts2 = {ep: window_starts(p.info.episode_lengths[ep], spec2) for ep in episodes[:1]}
    other = prepare_latents(p.model, p.info, digest, p.arrays, spec2, p.hw, starts2, tmp_path / "latents")
    assert other.digest != lat.digest
    damaged = lat.file(episodes[0])
    data = bytearray(damaged.read_bytes())
    data[-5] ^= 0xFF
    damaged.write_bytes(bytes(data))
    with pytest.raises(Wam4dError, match=rf"(?s){damaged.name}: content differs.*delete each named file"):
        prepare_latents(p.model, p.info, digest, p.arrays, p.spec, p.hw, p.starts, tmp_path / "latents")
    with pytest.raises(ConfigError, match="store.latents: the WamDiT backbone has no learnt latent"):
        from wam4d.models.wam_dit import build_wam_dit

        prepare_latents(build_wam_dit("tiny", image_h=16, image_w=16), p.info, digest, p.arrays,
                        p.spec, p.hw, p.starts, tmp_path / "latents")


def test_paper_gpu_has_the_fastwam_shaped_arms_on_the_trace_anything_cache(tmp_path):
    """experiments/paper_gpu.yaml: the pretrained Wan2.2-TI2V-5B aligned at block 20 of 30 with
    the official projectors and weights, beside its unaligned control; store.latents does not
    split the teacher cache (it is no part of a result)."""
    from pathlib import Path

    from wam4d.compare.plan import arm_config, load_experiment
    from wam4d.compare.run import build_plan

    exp = load_experiment(Path(__file__).parent.parent / "experiments" / "paper_gpu.yaml",
                          results_dir=tmp_path / "results")
    arms = {a.name: arm_config(exp, a) for a in exp.arms}
    wan, control = arms["wan_fastwam"], arms["wan_baseline"]
    t, a = wan.train, wan.train.align
    assert t.backbone == "wan" and "Wan2.2-TI2V-5B" in t.backbone_args["pretrained"]
    assert wan.store.latents and t.preset == "default" and t.image_size // t.patch == 8
    assert (a.layer, a.variant, a.proj_dim, a.student_hidden, a.teacher_hidden) == (
        20, "official_fastwam", 2048, 2048, 3072)
    assert (a.lambda_motion, a.lambda_dest) == (0.005, 0.01)  # 0.01 (1.0 L_dest + 0.5 L_motion)
    assert (t.video_target, t.video_prediction, t.latent_loss) == ("frame", "velocity", "velocity")
    assert control.train.align.lambda_motion == control.train.align.lambda_dest == 0.0
    assert dataclasses.replace(control.train, align=a) == t
    plan = build_plan(exp)
    caches = {s.arm: s.section.cache for s in plan.steps if s.kind == "train" and s.seed == 0}
    assert caches["wan_fastwam"] == caches["wan_baseline"] == caches["trace_anything"]
