"""From an eval config to finished conditions: policy facts, seeds, output folders, summaries.

Every analysis writes under ``<eval.output>/<analysis>/<model>/``: the resolved
config with provenance, ``run.json`` (what the results depend on; a resumed
run must match it), one folder per condition with ``episodes.jsonl`` and
videos, and ``summary.json`` / ``summary.md``. Tables across models are built
from every model folder present, so evaluating a second checkpoint into the
same output adds a row.
"""

from __future__ import annotations

import json
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from wam4d import writer_lock
from wam4d.code_version import code_identity
from wam4d.config import EvalConfig
from wam4d.configtools import path_component
from wam4d.errors import Wam4dError
from wam4d.eval import shards
from wam4d.eval.metrics import summarize
from wam4d.eval.policies import (
    PolicyInfo,
    PolicySpec,
    check_request,
    check_seeds,
    checkpoint_info,
    expert_info,
    lerobot_info,
    repeated_scenes,
)
from wam4d.eval.pool import policy_host
from wam4d.eval.rollout import (
    Condition,
    Job,
    Settings,
    condition_videos,
    plan_jobs,
    plan_video_jobs,
    read_episodes,
    run_jobs,
)
from wam4d.fingerprint import IMAGE_DRAWS, resume_checked
from wam4d.outputs import check_apart, claim_output, has_content, remove_output
from wam4d.progress import get_logger
from wam4d.provenance import write_json_atomic, write_resolved_config

log = get_logger("wam4d.eval")

# Settings a resumed run must share with the first one (episodes may be added).
@dataclass
class Context:
    """A policy ready to be evaluated: how to load it, what it is, where results go."""

    cfg: EvalConfig
    spec: PolicySpec
    info: PolicyInfo
    policy: Any
    model: str
    tasks: tuple[str, ...]
    feature: str = ""  # the cache feature the token analyses read; "" = the checkpoint's own

    def seeds(self, n: int | None = None) -> list[int]:
        return [self.cfg.seed + k for k in range(n or self.cfg.episodes_per_task)]

    def settings(self, videopred: bool = False) -> Settings:
        c = self.cfg
        return Settings(camera=self.info.camera, image_size=self.info.image_size, horizon=c.horizon,
                        execute_steps=c.execute_steps, flow_steps=c.flow_steps, videopred=videopred,
                        videopred_flow_steps=c.videopred_flow_steps or c.flow_steps,
                        videopred_samples=c.videopred_samples, benchmark=self.info.benchmark,
                        action_dim=self.info.action_dim, batch_envs=c.batch_envs,
                        policy_host=policy_host(c.policy, c.policy_host, c.device, videopred),
                        libero_budget=c.libero_budget)


def model_name(cfg: EvalConfig) -> str:
    """The model's folder name under every analysis (checked: one name, never a path)."""
    if cfg.name:
        return path_component(cfg.name, "eval.name")
    if cfg.policy == "expert":
        return "expert"
    path = Path(cfg.checkpoint)
    if cfg.policy == "lerobot":
        from wam4d.eval.lerobot_policy import model_folder_name

        name = model_folder_name(path)
    else:
        name = (path.parent.name if path.is_file() else path.name) or "model"
    return path_component(name, "eval.name (empty: the checkpoint's folder name, so set it)")


def prepare(cfg: EvalConfig) -> Context:
    """Load the policy, check tasks/camera/seeds against what it was trained on."""
    where = f"eval ({cfg.policy} {cfg.checkpoint if cfg.policy != 'expert' else ''})".replace(" )", ")")
    name = model_name(cfg)  # checked before the policy loads
    if cfg.policy == "expert":
        from wam4d.envs.simulators import looks_like

        named = "libero" if cfg.tasks and all(looks_like("libero", t) for t in cfg.tasks) else ""
        info = expert_info(cfg.dataset, cfg.camera, 128, cfg.benchmark or (named if not cfg.dataset else ""))
        spec = PolicySpec("expert", extra={"benchmark": info.benchmark})
        policy = spec.load()
    elif cfg.policy == "lerobot":
        spec = PolicySpec("lerobot", cfg.checkpoint, cfg.device)
        policy = spec.load()  # refuses a missing folder or privileged inputs before loading
        info = lerobot_info(policy, cfg.checkpoint, cfg.dataset)
    else:
        if not Path(cfg.checkpoint).exists():
            raise Wam4dError(f"{cfg.checkpoint}: checkpoint not found; train one with `wam4d train` "
                             "or set eval.checkpoint (or eval.policy=expert for the scripted expert)")
        spec = PolicySpec("checkpoint", cfg.checkpoint, cfg.device)
        policy = spec.load()
        info = checkpoint_info(policy, cfg.checkpoint, cfg.dataset)
    tasks = check_request(info, cfg.tasks, cfg.camera, where, cfg.benchmark)
    check_apart(cfg.output, "eval.output", {  # before anything is written
        "eval.checkpoint": cfg.checkpoint if cfg.policy != "expert" else "",
        "eval.dataset" if cfg.dataset else "the checkpoint's dataset (eval.dataset)":
            cfg.dataset or info.dataset_root or "", "eval.cache": cfg.cache})
    ctx = Context(cfg, spec, info, policy, name, tasks)
    check_seeds(info, tasks, ctx.seeds())
    if repeats := repeated_scenes(info, ctx.seeds()):
        log.warning("%s", repeats)
    if not info.demo_seeds and cfg.policy != "expert":
        log.warning("no collect provenance for the training data: cannot verify that evaluation "
                    "seeds differ from demonstration seeds")
        if info.benchmark == "libero":
            log.warning("no wam4d collect provenance for the LIBERO training data: if the dataset moved, "
                        "set eval.dataset to it; if wam4d did not collect it, note that LeRobot's own "
                        "LIBERO datasets hold robosuite's frames rotated by 180 degrees, which is wam4d's "
                        "upright rendering mirrored left-right (collect/README.md), so such a policy "
                        "would see mirrored images here")
    return ctx


def run_dir(ctx: Context, analysis: str) -> Path:
    return Path(ctx.cfg.output) / analysis / ctx.model


def _inputs(ctx: Context) -> list[str]:
    """What an evaluation reads: an ``--overwrite`` of its output must never delete these."""
    c = ctx.cfg
    paths = [c.dataset, c.cache, ctx.info.dataset_root]
    return [p for p in paths + ([c.checkpoint] if c.policy != "expert" else []) if p]


def _fingerprint(ctx: Context, analysis: str, conditions: list[Condition]) -> dict[str, Any]:
    c = asdict(ctx.cfg)
    return {"analysis": analysis, "model": ctx.model, "policy_identity": ctx.info.identity,
            **{k: c[k] for k in resume_checked(EvalConfig, analysis)}, "tasks": list(ctx.tasks),
            "image_draws": IMAGE_DRAWS, "code": code_identity("eval").get("code", {}),
            **({"benchmark": ctx.info.benchmark} if ctx.info.benchmark != "metaworld" else {}),
            "conditions": [asdict(x) for x in conditions]}


def open_run(ctx: Context, analysis: str, conditions: list[Condition], *, resume: bool,
             overwrite: bool, shard: shards.Shard | None = None) -> Path:
    """Create (or check, when resuming) ``<output>/<analysis>/<model>``; shard folders left
    there must match (:mod:`wam4d.eval.shards`)."""
    out = run_dir(ctx, analysis)
    meta = out / "run.json"
    fp = json.loads(json.dumps(_fingerprint(ctx, analysis, conditions)))
    if out.is_dir():  # results there: no second writer, and no delete under one
        writer_lock.hold(out, f"eval {analysis}")
    if overwrite:
        shards.idle(out)  # nor under a shard being written
        remove_output(out, "eval", _inputs(ctx))
    elif has_content(out):
        if not resume:
            raise Wam4dError(f"{out}: results already exist; pass --resume to add the missing episodes "
                             "or --overwrite to start again")
        if meta.exists():
            old = json.loads(meta.read_text())
            old.setdefault("image_draws", 1)  # runs from before image_draws was recorded
            old.setdefault("code", {})  # and before code versions were (all at version 1)
            if diff := shards.fingerprint_diff(old, fp):
                raise Wam4dError(f"{out}: cannot resume, {diff[0]} changed since the first run "
                                 f"(was {old.get(diff[0].split()[-1], '?')!r}); use --overwrite")
    writer_lock.hold(out, f"eval {analysis}")  # (again, when --overwrite made it anew)
    shards.check_shards(out, fp)
    if not has_content(out):
        claim_output(out, "eval")
    write_json_atomic(meta, fp)
    gap = None
    if ctx.info.codec and ctx.info.codec != "png":
        gap = (f"training frames were {ctx.info.codec}-compressed, rollouts feed uncompressed renders; "
               "collect with collect.codec=png for a lossless dataset")
    write_resolved_config(out, "eval", ctx.cfg, extra={
        "analysis": analysis, "model": ctx.model, "policy": ctx.info.identity,
        "dataset": ctx.info.dataset_root, "camera": ctx.info.camera_key,
        "image_size": ctx.info.image_size, "training_codec": ctx.info.codec, "codec_gap": gap,
        "eval_seeds": ctx.seeds(), "tasks": list(ctx.tasks),
        "world_size": (shard or shards.Shard()).world, "launcher": (shard or shards.Shard()).launcher})
    return out


def run_conditions(ctx: Context, analysis: str, conditions: list[Condition], *, resume: bool = False,
                   overwrite: bool = False, episodes: int | None = None,
                   videopred: bool = False) -> dict[str, Any]:
    """Run every missing episode of ``conditions``; write and return the summary. Under
    torchrun (or with ``eval.shard``) this process runs its share only: every rank but the
    owner raises :class:`~wam4d.eval.shards.ShardDone` once its share is recorded."""
    shard = shards.current(ctx.cfg.shard)
    seeds = ctx.seeds(episodes)
    videos = 0 if videopred else ctx.cfg.videos_per_condition
    if shard.world > 1:
        out = run_share(ctx, analysis, conditions, shard, seeds, videos, videopred,
                        resume=resume, overwrite=overwrite)
        dirs = {c.name: out / c.name for c in conditions}
    else:
        out = open_run(ctx, analysis, conditions, resume=resume, overwrite=overwrite)
        dirs = {c.name: out / c.name for c in conditions}
        if folded := shards.merge(out, list(dirs)):
            log.info("%s: %d episodes taken from the shard folders of an earlier run", analysis, folded)
        jobs = by_scene(plan_jobs(conditions, ctx.tasks, seeds, dirs, videos), ctx.info.benchmark)
        log.info("%s: %d episodes to run (%d conditions x %d tasks x %d seeds) into %s", analysis,
                 len(jobs), len(conditions), len(ctx.tasks), len(seeds), out)
        run_jobs(jobs, ctx.spec, ctx.settings(videopred), dirs, ctx.cfg.workers, desc=analysis,
                 policy=ctx.policy)
    if videos:  # outcomes are known now: replay the picked episodes that have no video yet
        replays = by_scene(plan_video_jobs(conditions, ctx.tasks, len(seeds), dirs, videos),
                           ctx.info.benchmark)
        log.info("%s: %d episodes replayed for their videos", analysis, len(replays))
        run_jobs(replays, ctx.spec, ctx.settings(), dirs, ctx.cfg.workers, desc=f"{analysis} videos",
                 policy=ctx.policy)
    summary = summarize_run(ctx, conditions, dirs, len(seeds), videos)
    write_json_atomic(out / "summary.json", summary)
    from wam4d.eval.perturb_libero import labels
    from wam4d.figures import rollout_table

    _, note = labels(sorted({n for c in conditions for n in c.perturbations}), ctx.info.benchmark)
    (out / "summary.md").write_text(f"# {analysis}: {ctx.model}\n\n" + rollout_table(summary)
                                    + (f"\n{note}\n" if note else ""))
    return summary


def run_share(ctx: Context, analysis: str, conditions: list[Condition], shard: shards.Shard,
              seeds: list[int], videos: int, videopred: bool, *, resume: bool, overwrite: bool) -> Path:
    """Run this rank's share of the episodes into its shard folder (:mod:`wam4d.eval.shards`);
    the owner (torchrun's rank 0) then waits for every rank and merges. Returns the run folder."""
    out = run_dir(ctx, analysis)
    fp = json.loads(json.dumps(_fingerprint(ctx, analysis, conditions)))
    names = [c.name for c in conditions]
    if shard.launcher == "torchrun":
        def own() -> str:
            open_run(ctx, analysis, conditions, resume=resume, overwrite=overwrite, shard=shard)
            shards.merge(out, names)
            return uuid.uuid4().hex

        round_id = shards.owner_first(shard, own)
    else:
        _check_explicit(ctx, out, fp, shard, resume=resume, overwrite=overwrite)
        round_id = "explicit"
    dirs = {n: out / n for n in names}
    full = plan_jobs(conditions, ctx.tasks, seeds, dirs, videos, recorded={})
    done = {n: {(r["task"], r["episode"]) for r in shards.recorded(out, n)} for n in names}
    ranks = shards.assign([(j.condition.name, j.task, j.episode) for j in full], shard.world,
                          ctx.info.benchmark)
    mine = [j for j, r in zip(full, ranks, strict=True)
            if r == shard.rank and (j.task, j.episode) not in done[j.condition.name]]
    root = shards.open_share(out, shard, fp)
    log.info("%s: rank %d of %d runs %d of the %d episodes (%d recorded) into %s", analysis, shard.rank,
             shard.world, len(mine), len(full), sum(map(len, done.values())), root)
    run_jobs(by_scene(mine, ctx.info.benchmark), ctx.spec, ctx.settings(videopred),
             {n: root / n for n in names}, shards.local_workers(ctx.cfg.workers, shard),
             desc=f"{analysis} [rank {shard.rank}/{shard.world}]", policy=ctx.policy)
    shards.close_share(out, shard, round_id, len(mine))
    if not shard.owner:
        then = ("rank 0 merges them" if shard.launcher == "torchrun" else
                "once every shard has finished, run the same command without eval.shard and with "
                "--resume: it merges the shards, replays the episodes picked for videos and writes "
                "the summary")
        raise shards.ShardDone(f"eval {analysis} shard {shard.rank}/{shard.world}: {len(mine)} episodes "
                               f"recorded in {root}; {then}")
    shards.wait_for_ranks(out, shard, round_id)
    shards.merge(out, names)
    return out


def _check_explicit(ctx: Context, out: Path, fp: dict[str, Any], shard: shards.Shard, *,
                    resume: bool, overwrite: bool) -> None:
    """An ``eval.shard`` process writes its shard folder only: the run's and the other shards'
    fingerprints must match its own, and finished results need ``--resume``."""
    if overwrite:
        raise Wam4dError(f"eval.shard={ctx.cfg.shard} with --overwrite: a shard would delete the "
                         "others' episodes; start again with one run without eval.shard and "
                         "--overwrite (or delete the folder), then launch the shards")
    mine = shards.shard_root(out, shard.rank)
    started = (out / "run.json").exists() or any(
        shards.read_jsonl(p) for p in mine.glob("*/episodes.jsonl"))
    if started and not resume:
        raise Wam4dError(f"{out}: results already exist; pass --resume to add the missing episodes")
    if (out / "run.json").exists() and (diff := shards.fingerprint_diff(
            json.loads((out / "run.json").read_text()), fp)):
        raise Wam4dError(f"{out}: cannot run shard {shard.rank}/{shard.world}, {diff[0]} differs from "
                         "the run's (run.json); every shard of a run must share its config")
    shards.check_shards(out, fp)
    if not has_content(out):
        claim_output(out, "eval")


def by_scene(jobs: list[Job], benchmark: str) -> list[Job]:
    """LIBERO jobs grouped by the scene they run in (the task's own first), so that a worker
    builds each LIBERO-Plus scene once; the order of other jobs is kept."""
    if benchmark != "libero":
        return jobs
    from wam4d.eval.perturb_libero import scene

    return sorted(jobs, key=lambda j: scene(j.condition.build(benchmark), j.task))


def summarize_run(ctx: Context, conditions: list[Condition], dirs: dict[str, Path],
                  n_seeds: int, videos: int = 0) -> dict[str, Any]:
    """Success per task and overall of every condition, and the videos picked of its episodes."""
    conds: dict[str, Any] = {}
    for cond in conditions:
        eps = [e for e in read_episodes(dirs[cond.name]) if e["episode"] < n_seeds and e["task"] in ctx.tasks]
        per_task = {t: summarize([e for e in eps if e["task"] == t]) for t in ctx.tasks}
        clips = condition_videos(dirs[cond.name], ctx.tasks, n_seeds, videos)
        for clip in clips:
            if not clip.get("same_as_record", True):
                log.warning("%s %s episode %d: the replay for its video differs from the recorded "
                            "episode (the video shows the replay); the policy or simulator is not "
                            "deterministic here", cond.name, clip["task"], clip["episode"])
        conds[cond.name] = {"condition": asdict(cond), "tasks": per_task, "overall": summarize(eps),
                            "videos": clips}
    return {"model": ctx.model, "policy": ctx.info.identity, "benchmark": ctx.info.benchmark,
            "tasks": list(ctx.tasks), **episode_limits(ctx),
            "episodes_per_task": n_seeds, "eval_seeds": ctx.seeds(n_seeds),
            "training_codec": ctx.info.codec, "conditions": conds}


def episode_limits(ctx: Context) -> dict[str, Any]:
    """LIBERO: the steps an episode of each task may take (the suite's budget, capped by
    eval.horizon) and which budget that is; nothing for Meta-World (eval.horizon)."""
    if ctx.info.benchmark != "libero":
        return {}
    from wam4d.envs.libero import max_steps

    budget = ctx.cfg.libero_budget
    limits = {t: min(ctx.cfg.horizon, max_steps(t.partition("/")[0], budget)) for t in ctx.tasks}
    return {"episode_budget": budget, "episode_limit": limits}


def collect_models(root: Path) -> dict[str, dict[str, Any]]:
    """``summary.json`` of every model evaluated into ``root`` (one analysis folder)."""
    out = {}
    for path in sorted(root.glob("*/summary.json")):
        out[path.parent.name] = json.loads(path.read_text())
    return out


def open_analysis(ctx: Context, analysis: str, result: str, *, resume: bool,
                  overwrite: bool) -> tuple[Path, dict[str, Any] | None]:
    """Output folder of a one-shot analysis; with --resume a finished result is returned as is."""
    out = run_dir(ctx, analysis)
    done = out / result
    shard = shards.current(ctx.cfg.shard)
    if shard.launcher == "explicit":
        raise Wam4dError(f"eval {analysis} is not sharded: run it without eval.shard")
    if not shard.owner:  # under torchrun rank 0 computes it alone
        raise shards.ShardDone(f"eval {analysis}: rank 0 computes it; rank {shard.rank} has nothing to do")
    if overwrite:
        remove_output(out, "eval", _inputs(ctx))
    elif done.exists():
        if resume:
            return out, json.loads(done.read_text())
        raise Wam4dError(f"{done}: already computed; pass --overwrite to compute it again "
                         "(or --resume to keep it)")
    if not has_content(out):
        claim_output(out, "eval")
    write_resolved_config(out, "eval", ctx.cfg, extra={"analysis": analysis, "model": ctx.model,
                                                       "policy": ctx.info.identity})
    return out, None


def aligned_block(ctx: Context, requested: int) -> int:
    """The block to probe: ``requested`` or the checkpoint's aligned block (or the default)."""
    from wam4d.models.blocks import default_layer

    depth = len(ctx.policy.model.blocks)
    if requested >= 0:
        if requested >= depth:
            raise Wam4dError(f"eval.probe_layer={requested}: the model has blocks 0..{depth - 1}")
        return requested
    name = ((getattr(ctx.policy, "meta", {}) or {}).get("align") or {}).get("block", "")
    if name.startswith("blocks."):
        return int(name.split(".")[1])
    return default_layer(depth)


def clean_condition() -> Condition:
    """The unperturbed condition."""
    return Condition("clean")


def single_conditions(cfg: EvalConfig, names: tuple[str, ...]) -> list[Condition]:
    """Clean plus one condition per perturbation name, at ``cfg.level``."""
    return [clean_condition()] + [Condition(n, (n,), cfg.level, cfg.perturbation_seed) for n in names]
