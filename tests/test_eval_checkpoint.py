"""A tiny trained checkpoint through every eval analysis: the perturbation suite,
clean->randomised, video prediction, probes and layer similarity."""

import json
from pathlib import Path

import numpy as np
import pytest

from wam4d.analysis.probes import run_probe
from wam4d.analysis.similarity import run_similarity
from wam4d.analysis.videopred import run_videopred
from wam4d.config import EvalConfig
from wam4d.errors import Wam4dError
from wam4d.eval.analyses import clean2rand, suite
from wam4d.eval.perturb import DIMENSIONS
from wam4d.eval.rollout import read_episodes
from wam4d.eval.runner import prepare
from wam4d.store.dataset_meta import read_collect_provenance


def ckpt_cfg(tmp_path, ckpt, **kw):
    base = dict(checkpoint=str(ckpt), output=str(tmp_path / "eval"), episodes_per_task=2, horizon=8,
                workers=1, videos_per_condition=1, name="tiny", analysis_windows=8, probe_steps=30,
                probe_hidden=32)
    base.update(kw)
    return EvalConfig(**base)


def test_suite_runs_clean_and_every_perturbation(tmp_path, tiny_checkpoint, tiny_dataset):
    ctx = prepare(ckpt_cfg(tmp_path, tiny_checkpoint))
    assert ctx.tasks == ("reach-v3", "button-press-v3") and ctx.info.image_size == 128
    assert ctx.info.dataset_root and ctx.info.codec  # found through the checkpoint's provenance
    table = suite(ctx, resume=False, overwrite=False)
    assert table["columns"] == list(DIMENSIONS) and list(table["rows"]) == ["tiny"]
    root = tmp_path / "eval" / "suite"
    md = (root / "suite.md").read_text()
    assert "| Model | Camera | Robot | Language | Light | Background | Noise | Layout | Average |" in md
    assert (root / "suite.png").stat().st_size > 0
    demo = read_collect_provenance(tiny_dataset)["demo_seeds"]
    clean = read_episodes(root / "tiny" / "clean")
    for cond in ("clean", *DIMENSIONS):
        eps = read_episodes(root / "tiny" / cond)
        assert sorted((e["task"], e["episode"]) for e in eps) == sorted(
            (t, k) for t in ctx.tasks for k in range(2))
        assert all(0 < e["length"] <= 8 and 0.0 <= e["progress"] <= 1.0 for e in eps)
        assert not {e["seed"] for e in eps} & {s for v in demo.values() for s in v}
        assert [e["seed"] for e in eps] == [e["seed"] for e in clean]  # paired across conditions
        if cond != "clean":
            assert eps[0]["perturbations"][0]["name"] == cond and eps[0]["perturbations"][0]["level"] == 2
    lang = read_episodes(root / "tiny" / "language")
    assert all(a["instruction"] != b["instruction"] for a, b in zip(lang, clean, strict=True))
    assert any(e.get("video") for e in read_episodes(root / "tiny" / "camera"))
    cfg_text = (root / "tiny" / "eval_config.yaml").read_text()
    assert "codec_gap" in cfg_text and "eval_seeds" in cfg_text

    table = clean2rand(ctx, resume=False, overwrite=False)
    assert table["columns"] == ["clean", "rand."]
    rand = read_episodes(tmp_path / "eval" / "clean2rand" / "tiny" / "rand")
    assert [p["name"] for p in rand[0]["perturbations"]] == list(DIMENSIONS)


def test_checkpoint_mismatches_are_clear_errors(tmp_path, tiny_checkpoint):
    with pytest.raises(Wam4dError, match="trained on reach-v3, button-press-v3, not on push-v3"):
        prepare(ckpt_cfg(tmp_path, tiny_checkpoint, tasks=("push-v3",)))
    with pytest.raises(Wam4dError, match="sees camera 'observation.images.corner3', not 'corner2'"):
        prepare(ckpt_cfg(tmp_path, tiny_checkpoint, camera="corner2"))
    with pytest.raises(Wam4dError, match="checkpoint not found"):
        prepare(ckpt_cfg(tmp_path, tmp_path / "nowhere"))
    with pytest.raises(Wam4dError, match="needs a policy that predicts video"):
        run_videopred(prepare(EvalConfig(policy="expert", tasks=("reach-v3",), output=str(tmp_path))),
                      resume=False, overwrite=False)


def test_video_prediction_scores(tmp_path, tiny_checkpoint):
    ctx = prepare(ckpt_cfg(tmp_path, tiny_checkpoint, suite=("noise",), videopred_episodes=1,
                            horizon=12))
    doc = run_videopred(ctx, resume=False, overwrite=False)
    assert set(doc["conditions"]) == {"clean", "noise"}
    for res in doc["conditions"].values():
        assert sum(res["pairs"]) > 0 and len(res["pairs"]) == 2  # two predicted frames
        assert 0.0 < res["psnr"] < 100.0 and -1.0 <= res["ssim"] <= 1.0
    out = tmp_path / "eval" / "videopred"
    assert (out / "tiny" / "psnr_by_horizon.png").exists() and "| tiny |" in (out / "videopred.md").read_text()
    assert list((out / "tiny" / "clean" / "pictures").glob("*.png"))
    demos = run_videopred(prepare(ckpt_cfg(tmp_path, tiny_checkpoint, videopred_source="dataset")),
                          resume=False, overwrite=False)
    res = demos["conditions"]["held-out demos"]
    assert sum(res["pairs"]) > 0 and 0.0 < res["psnr"] < 100.0
    table = (tmp_path / "eval" / "videopred-demos" / "videopred.md").read_text()
    assert "| tiny | dataset |" in table and "| ↳ copy current frame | dataset |" in table
    assert "| ↳ training mean frame | dataset |" in table
    # the copy-current-frame row equals an independent computation on the same frames
    copy = res["baselines"]["copy"]
    expected = _copy_frame_psnr(ctx.policy, ckpt_cfg(tmp_path, tiny_checkpoint).analysis_windows)
    assert copy["pairs"] == res["pairs"] == [len(v) for v in expected]
    for k, values in enumerate(expected):
        assert copy["psnr_by_horizon"][k] == pytest.approx(np.mean(values), abs=1e-9)
    assert res["margin_vs_copy_db"] == pytest.approx(
        [m - c for m, c in zip(res["psnr_by_horizon"], copy["psnr_by_horizon"], strict=True)])
    mean = res["baselines"]["mean"]
    assert sum(mean["pairs"]) == sum(res["pairs"]) and 0.0 < mean["psnr"] < 100.0


def test_gate_on_a_fresh_collection(tmp_path, tiny_checkpoint, tiny_dataset):
    """``eval.videopred_dataset``: every episode of another collection, an interval over episodes,
    and gate.json; the training dataset itself is refused."""
    import shutil

    with pytest.raises(Wam4dError, match="is the dataset tiny was trained on"):
        run_videopred(prepare(ckpt_cfg(tmp_path, tiny_checkpoint, videopred_source="dataset",
                                       videopred_dataset=str(tiny_dataset))), resume=False, overwrite=False)
    fresh = tmp_path / "fresh"
    shutil.copytree(tiny_dataset, fresh)  # stands in for a collection with another seed
    doc = run_videopred(prepare(ckpt_cfg(tmp_path, tiny_checkpoint, videopred_source="dataset",
                                         videopred_dataset=str(fresh))), resume=False, overwrite=False)
    assert doc["dataset"] == str(fresh) and set(doc["conditions"]) == {"fresh demos"}
    out = tmp_path / "eval" / "videopred-fresh" / "tiny"
    gate = json.loads((out / "gate.json").read_text())
    stride = doc["frame_stride"]
    assert set(gate["horizons"]) == {str(stride), str(2 * stride)}
    by_episode = doc["overall"]["margin_by_episode"]
    for k, h in enumerate(gate["horizons"].values()):
        lo, hi = h["ci"]
        assert lo <= h["margin_db"] <= hi and h["episodes"] == by_episode["episodes"][k] >= 2
    assert gate["passes"] == all(h["ci"][0] > 0 for h in gate["horizons"].values())
    assert len(gate["checkpoint_sha256"]) == 64 and gate["dataset"] == str(fresh)


def test_episode_margins_against_scipy():
    """The interval is a t interval over per-episode mean margins, not over pooled pairs."""
    from scipy import stats as sps

    from wam4d.analysis.videopred import episode_margins, gate_document

    rng = np.random.default_rng(0)
    records, expected = [], []
    for ep in range(6):
        diffs = []
        for _ in range(int(rng.integers(1, 4))):  # windows of this episode, one pair per horizon
            model, copy = rng.normal(27, 1, 2), rng.normal(26.8, 1, 2)
            records.append({"episode": ep, "videopred": {"pairs": [1, 1], "psnr_sum": list(model),
                                                           "copy_psnr_sum": list(copy)}})
            diffs.append(model - copy)
        expected.append(np.mean(diffs, axis=0))
    expected = np.array(expected)
    got = episode_margins(records)
    for k in range(2):
        x = expected[:, k]
        lo, hi = sps.t.interval(got["confidence"], len(x) - 1, loc=x.mean(), scale=sps.sem(x))
        assert got["margin_db"][k] == pytest.approx(x.mean())
        assert got["ci"][k] == pytest.approx([lo, hi], rel=1e-6)
        assert got["episodes"][k] == 6
    gate = gate_document(got, 8, dataset="d", model="m")
    assert set(gate["horizons"]) == {"8", "16"} and gate["horizons"]["16"]["episodes"] == 6


def _copy_frame_psnr(policy, max_windows: int) -> list[list[float]]:
    """PSNR of "the frame now" against the frame k strides later, on the held-out windows,
    with its own decoding, resizing and PSNR formula."""
    import av
    import cv2
    import pandas as pd

    from wam4d.store.episodes import inspect_dataset
    from wam4d.train.data import WindowSpec, build_windows, evenly

    info = inspect_dataset(policy.dataset_root, policy.camera, "observation.state", "action")
    spec = WindowSpec(policy.future_frames, policy.frame_stride, policy.action_chunk)
    windows = evenly(build_windows(policy.meta["split"]["val"], dict(enumerate(info.episode_lengths)),
                                   spec), max_windows)
    # every episode's frames, decoded straight from the dataset's video files
    root, key = Path(info.root), policy.camera
    eps = pd.concat([pd.read_parquet(f) for f in sorted((root / "meta" / "episodes").rglob("*.parquet"))])
    frames: dict[int, list[np.ndarray]] = {}
    for ep in sorted({e for e, _ in windows}):
        row = eps[eps["episode_index"] == ep].iloc[0]
        col = f"videos/{key}/"
        path = (root / "videos" / key / f"chunk-{int(row[col + 'chunk_index']):03d}"
                / f"file-{int(row[col + 'file_index']):03d}.mp4")
        t0, t1 = float(row[col + "from_timestamp"]), float(row[col + "to_timestamp"])
        with av.open(str(path)) as container:
            decoded = [(f.time, f.to_ndarray(format="rgb24")) for f in container.decode(video=0)]
        frames[ep] = [img for t, img in decoded if t0 - 1e-4 <= t < t1 - 1e-4]
    h, w = policy.model_hw
    out: list[list[float]] = [[] for _ in range(policy.future_frames)]
    for ep, t in windows:
        small = [cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
                 for f in frames[ep][t: t + spec.span + 1]]
        for k in range(policy.future_frames):
            mse = np.mean((small[0] - small[(k + 1) * policy.frame_stride]) ** 2)
            out[k].append(100.0 if mse == 0 else min(100.0, 10 * np.log10(255.0 ** 2 / mse)))
    return out


def test_probes_and_similarity_from_checkpoint_and_cache(tmp_path, tiny_checkpoint, tiny_cache):
    ctx = prepare(ckpt_cfg(tmp_path, tiny_checkpoint))
    summary = run_probe(ctx)
    assert summary["source"]["cache"] == str(tiny_cache.resolve())
    assert summary["block"] == int(ctx.policy.meta["align"]["block"].split(".")[1])
    assert summary["val_episodes"] and not set(summary["val_episodes"]) & set(summary["train_episodes"])
    # the geometric cache: targets are where each source token's points land
    assert summary["target"]["form"] == "landing" and summary["target"]["teacher"] == "geometric"
    assert summary["untrained_seed"] == 0
    for kind in ("f2f", "dest"):
        r = summary["probes"][kind]
        assert r["kl"] >= 0 and r["ce"] >= r["kl"] - 1e-9 and 1.0 <= r["rank"] <= 16
        assert 0 <= r["top1"] <= r["top5"] <= r["top10"] <= 1
        assert r["sources"]["all"] == r["pairs"]["val"] >= r["sources"]["moving"]
        base = {name: summary["baselines"][name][kind] for name in
                ("position_own", "position_prior", "untrained", "chance")}
        assert base["chance"]["top1"] == 1 / 16 and base["chance"]["rank"] == 8.5
        assert base["untrained"]["sources"] == r["sources"]
        assert base["untrained"]["top1"] != r["top1"] or base["untrained"]["kl"] != r["kl"]
    table = (tmp_path / "eval" / "probe" / "probe.md").read_text()
    assert "Destination prediction, moving sources" in table and "position only: train prior" in table
    assert "untrained WAM (initialisation), seed 0" in table and "_chance_" in table
    with pytest.raises(Wam4dError, match="--overwrite"):
        run_probe(ctx)
    assert run_probe(ctx, resume=True) == json.loads(
        (tmp_path / "eval" / "probe" / "tiny" / "summary.json").read_text())

    sim = run_similarity(ctx)
    depth = len(ctx.policy.model.blocks)
    assert sorted(int(b) for b in sim["layers"]) == list(range(depth))
    vals = np.array([[v["absolute"], v["difference"]] for v in sim["layers"].values()])
    assert np.isfinite(vals).all() and (np.abs(vals) <= 1 + 1e-9).all()
    assert (tmp_path / "eval" / "similarity" / "similarity.png").exists()


def test_resume_refuses_a_model_retrained_at_the_same_path_and_step(tmp_path, tiny_checkpoint):
    """A run trained again into the same folder (--overwrite) has the old path and step but other
    weights: the checkpoint's SHA-256 names the model, so its episodes are not mixed with the
    old model's, and every eval record carries it."""
    import shutil

    import torch

    from wam4d.eval.analyses import rollouts
    from wam4d.models import checkpoint as ck

    run = tmp_path / "run"
    shutil.copytree(tiny_checkpoint, run)
    cfg = ckpt_cfg(tmp_path, run, episodes_per_task=1, videos_per_condition=0, perturbations=())
    rollouts(prepare(cfg), resume=False, overwrite=False)
    out = tmp_path / "eval" / "rollouts" / "tiny"
    path = ck.resolve(run)
    recorded = json.loads((out / "run.json").read_text())["policy_identity"]
    assert recorded["sha256"] == ck.file_sha256(path) and recorded["step"] == 4
    assert f"sha256: {recorded['sha256']}" in (out / "eval_config.yaml").read_text()
    state = ck.load_checkpoint(path)
    with torch.no_grad():
        for weights in (state["model"], state["ema"]):
            weights["action_in.weight"] += 0.01  # what another training run gives
    for stale in path.parent.glob("step_*"):
        stale.unlink()
    assert ck.save_checkpoint(run, 4, state, 1) == path  # the same path and step
    with pytest.raises(Wam4dError, match="cannot resume, policy_identity changed"):
        rollouts(prepare(cfg), resume=True, overwrite=False)
    assert len(read_episodes(out / "clean")) == 2  # the old model's episodes, nothing added
