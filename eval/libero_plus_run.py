"""``wam4d eval libero-plus``: LIBERO-Plus run as its authors run it, with their table.

The variants come from the user's ``task_classification.json``
(``eval.libero_plus_classification``, read by
:mod:`wam4d.envs.libero_plus_protocol`): every classified variant of the policy's
LIBERO tasks and of ``eval.suite``'s dimensions once (``eval.libero_plus_protocol``
``upstream``), or ``eval.libero_plus_per_cell`` of each (dimension, level) drawn
with ``eval.perturbation_seed`` (``stratified``). Each variant is one episode
from its first initial scene (episode seed ``eval.seed``: fixed scene ``eval.seed
mod 50``, scene 0 by default, as upstream's one trial per variant).

- light and background variants run natively when LIBERO-Plus's assets.zip is
  installed (:func:`wam4d.envs.libero_plus.assets_present`); otherwise as this
  project's approximations at the variant's level (level 1 where unrated),
  labelled ``approx.``;
- added- and swapped-object layouts need those assets; without them they are
  left out and counted as such;
- the table gives success per dimension, per difficulty level and in total, and
  the average over the dimensions with and without the approximated ones;
- ``eval.videos_per_condition`` videos per dimension, the first success and the first
  failure (in the table's order) before the second of each, replayed once the outcomes are
  known, as the rollouts' are per task.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from wam4d.errors import Wam4dError
from wam4d.eval.perturb import Perturbation
from wam4d.eval.rollout import Job, pick_videos, read_episodes, run_jobs, video_path, videos_path
from wam4d.eval.runner import Context, by_scene, episode_limits, open_run
from wam4d.eval.shards import read_jsonl
from wam4d.eval.worker import Condition
from wam4d.progress import get_logger
from wam4d.provenance import write_json_atomic

log = get_logger("wam4d.eval")
ANALYSIS = "libero-plus"
SCENE_DIMENSIONS = ("light", "background")  # native only with assets.zip


@dataclass(frozen=True)
class VariantCondition(Condition):
    """One LIBERO-Plus variant of one task: ``perturbations`` holds its dimension, ``level`` its
    difficulty level (1 where unrated), ``instruction`` the text fed ('' = the perturbation's)."""

    task: str = ""
    variant: str = ""
    native: bool = True
    instruction: str = ""

    def build(self, benchmark: str = "libero") -> list[Any]:
        from wam4d.envs import libero as lib
        from wam4d.envs import libero_plus as lp
        from wam4d.eval.perturb import build
        from wam4d.eval.perturb_libero import NATIVE_SCENES

        dim = self.perturbations[0]
        suite, _, tid = self.task.partition("/")
        pinned = lp.parse(suite, lib.suite_tasks(suite)[int(tid)][0], self.variant, dim)
        p = (NATIVE_SCENES[dim](self.level, self.seed) if dim in SCENE_DIMENSIONS and self.native
             else build(dim, self.level, self.seed, benchmark))
        p.pinned = pinned
        return [p] + ([FixedInstruction(self.instruction)] if self.instruction else [])


class FixedInstruction(Perturbation):
    """Feeds one given instruction (upstream's Task.language of a variant)."""

    name = "instruction"
    fields = "the instruction, as LIBERO-Plus's Task.language gives it"

    def __init__(self, text: str):
        super().__init__(1, 0)
        self.text = text

    def instruction(self, text: str, rng: Any) -> str:
        self.applied = {"instruction": self.text}
        return self.text


def upstream_instruction(v: Any) -> str:
    """LIBERO-Plus's ``Task.language`` of variant ``v``: a language variant's rewritten
    instruction, else the words of its file name (suffixes included)."""
    from wam4d.envs.libero_plus import variant_instruction

    return variant_instruction(v) if v.dimension == "language" else " ".join(v.name.split("_"))


def plan(ctx: Context) -> tuple[list[tuple[Any, VariantCondition]], dict[str, Any]]:
    """The (entry, condition) pairs to run and what was selected and left out."""
    from wam4d.envs import libero as lib
    from wam4d.envs import libero_plus as lp
    from wam4d.envs import libero_plus_protocol as proto

    cfg = ctx.cfg
    if ctx.info.benchmark != "libero":
        raise Wam4dError(f"eval {ANALYSIS}: the policy was trained on Meta-World; LIBERO-Plus runs LIBERO "
                         "policies (use `wam4d eval suite` for Meta-World's perturbations)")
    if not cfg.libero_plus_classification:
        raise Wam4dError(f"eval {ANALYSIS}: set eval.libero_plus_classification to LIBERO-Plus's "
                         f"task_classification.json; {proto.WHERE_TO_FIND}")
    table = proto.read_classification(cfg.libero_plus_classification)
    suites = tuple(dict.fromkeys(t.partition("/")[0] for t in ctx.tasks))
    assets = lp.assets_present()
    mine: dict[str, list[Any]] = {s: [] for s in suites}
    resolved: dict[int, tuple[str, Any]] = {}
    for suite in suites:
        tasks = lib.suite_tasks(suite)
        for e in table.get(suite, ()):
            tid, v = proto.resolve(e, tasks)
            if f"{suite}/{tid}" in ctx.tasks:
                mine[suite].append(e)
                resolved[id(e)] = (f"{suite}/{tid}", v)
    chosen, report = proto.select(mine, suites, tuple(cfg.suite), cfg.libero_plus_protocol,
                                  cfg.libero_plus_per_cell, cfg.perturbation_seed)
    pairs, left_out = [], []
    for e in chosen:
        task, v = resolved[id(e)]
        if v.needs_assets and not assets and e.dimension not in SCENE_DIMENSIONS:
            left_out.append(e.name)
            continue
        text = upstream_instruction(v) if cfg.libero_plus_instruction == "upstream" else ""
        cond = VariantCondition(f"{e.dimension}-L{e.level}-{e.suite}-{e.id}", (e.dimension,),
                                max(e.level, 1), cfg.perturbation_seed, task=task, variant=e.name,
                                native=assets or e.dimension not in SCENE_DIMENSIONS, instruction=text)
        pairs.append((e, cond))
    report.update(assets=assets, left_out_needing_assets=len(left_out), instruction=cfg.libero_plus_instruction,
                  approximated=[] if assets else [d for d in SCENE_DIMENSIONS if d in cfg.suite])
    return pairs, report


def run_libero_plus(ctx: Context, *, resume: bool, overwrite: bool) -> dict[str, Any]:
    """Run every selected variant once; write ``summary.json`` and the table."""
    from wam4d.envs import libero_plus_protocol as proto

    pairs, report = plan(ctx)
    conditions = [c for _, c in pairs]
    out = open_run(ctx, ANALYSIS, conditions, resume=resume, overwrite=overwrite)
    dirs = {c.name: out / c.name for c in conditions}
    for d in dirs.values():
        d.mkdir(parents=True, exist_ok=True)
    todo = [Job(c, c.task, 0, ctx.cfg.seed, "", str(dirs[c.name])) for c in conditions
            if not read_episodes(dirs[c.name])]
    log.info("%s: %d of %d variants to run (%s protocol) into %s", ANALYSIS, len(todo), len(conditions),
             report["protocol"], out)
    run_jobs(by_scene(todo, "libero"), ctx.spec, ctx.settings(), dirs, ctx.cfg.workers, desc=ANALYSIS,
             policy=ctx.policy)
    rows = [(e, bool(read_episodes(dirs[c.name])[0]["success"])) for e, c in pairs]
    videos = []
    if ctx.cfg.videos_per_condition:  # outcomes are known now: replay the picked variants
        videos = pick_variant_videos(pairs, rows, ctx.cfg.videos_per_condition)
        replays = [Job(c, c.task, 0, ctx.cfg.seed, str(video_path(dirs[c.name], c.task, 0)),
                       str(dirs[c.name]), replay=True) for c in videos if not _replay(dirs[c.name])]
        log.info("%s: %d variants replayed for their videos", ANALYSIS, len(replays))
        run_jobs(by_scene(replays, "libero"), ctx.spec, ctx.settings(), dirs, ctx.cfg.workers,
                 desc=f"{ANALYSIS} videos", policy=ctx.policy)
    summary = {"model": ctx.model, "policy": ctx.info.identity, "tasks": list(ctx.tasks),
               "episode_seed": ctx.cfg.seed, **episode_limits(ctx), "selection": report, **proto.summarise(rows),
               "variants": [{"name": e.name, "id": e.id, "dimension": e.dimension, "level": e.level,
                             "task": c.task, "native": c.native, "success": ok}
                            for (e, c), (_, ok) in zip(pairs, rows, strict=True)],
               "videos": [shown_video(dirs[c.name], c.task) for c in videos]}
    write_json_atomic(out / "summary.json", summary)
    (out / "libero_plus.md").write_text(table_md(summary))
    print((out / "libero_plus.md").read_text())
    return summary


def pick_variant_videos(pairs: list[tuple[Any, VariantCondition]], rows: list[tuple[Any, bool]],
                        per_dimension: int) -> list[VariantCondition]:
    """The variants that get a video: ``per_dimension`` of each dimension, picked as the rollouts
    pick theirs per task (:func:`~wam4d.eval.rollout.pick_videos`), in the table's order."""
    records, order = [], {}
    for (e, c), (_, ok) in zip(pairs, rows, strict=True):
        order[e.dimension] = order.get(e.dimension, -1) + 1
        records.append({"task": e.dimension, "episode": order[e.dimension], "success": ok, "cond": c})
    return [r["cond"] for picked in pick_videos(records, per_dimension).values() for r in picked]


def _replay(cond_dir: Any) -> dict[str, Any] | None:
    """The variant's replay record that wrote its video, if any."""
    return next((v for v in read_jsonl(videos_path(cond_dir)) if v.get("video")), None)


def shown_video(cond_dir: Any, task: str) -> dict[str, Any]:
    """A picked variant's video and what it shows; ``same_as_record``: the replay's outcome and
    length are the recorded episode's."""
    rec, replay = read_episodes(cond_dir)[0], _replay(cond_dir)
    return {"video": str(video_path(cond_dir, task, 0)), "variant": rec["condition"],
            "success": rec["success"], "length": rec["length"], "made": replay is not None,
            "same_as_record": replay is not None and all(replay[k] == rec[k] for k in ("success", "length"))}


def table_md(summary: dict[str, Any]) -> str:
    """The paper's table shape (success % per dimension and the average), then per level."""
    sel = summary["selection"]
    approx = set(sel["approximated"])
    dims = summary["by_dimension"]
    head = [f"{d} (approx.)" if d in approx else d for d in dims]

    def pct(r: dict[str, Any]) -> str:
        return "–" if r["rate"] is None else f"{100 * r['rate']:.1f} ({r['successes']}/{r['runs']})"

    rates = {d: r["rate"] for d, r in dims.items() if r["rate"] is not None}
    native = [v for d, v in rates.items() if d not in approx]
    avg = f"{100 * sum(rates.values()) / len(rates):.1f}" if rates else "–"
    avg_native = f"{100 * sum(native) / len(native):.1f}" if native else "–"
    lines = [f"# LIBERO-Plus ({sel['protocol']} protocol): {summary['model']}", "",
             f"{sel['variants']} variants of {len(summary['tasks'])} tasks, one episode each "
             f"(episode seed {summary['episode_seed']}); instruction: {sel['instruction']}; episode "
             f"budget: {summary['episode_budget']} ({_steps(summary['episode_limit'])})." +
             (f" Stratified: {sel['per_cell']} per (dimension, level), seed {sel['seed']}." if sel["per_cell"] else ""),
             "", "Success % (successes / runs).", "",
             "| " + " | ".join([*head, "total", "dimension average", "average without approx."]) + " |",
             "|" + "---|" * (len(head) + 3),
             "| " + " | ".join([*(pct(r) for r in dims.values()), pct(summary["total"]), avg, avg_native]) + " |",
             "", "| level | " + " | ".join(str(lv) if lv else "unrated" for lv in summary["by_level"]) + " |",
             "|---|" + "---|" * len(summary["by_level"]),
             "| success % | " + " | ".join(pct(r) for r in summary["by_level"].values()) + " |", ""]
    if approx:
        lines.append(f"approx.: {', '.join(sorted(approx))} ran as this project's runtime edits at the "
                     "variant's level; LIBERO-Plus's own need its assets.zip (envs/libero_plus.py).")
    if summary.get("videos"):
        same = sum(v["same_as_record"] for v in summary["videos"])
        lines.append(f"Videos: {len(summary['videos'])}, per dimension chosen as the rollouts choose theirs per "
                     f"task (first success and first failure before the second of each); {same} replays kept "
                     "the recorded outcome and length; `<variant>/videos/`.")
    if sel["left_out_needing_assets"]:
        lines.append(f"Left out: {sel['left_out_needing_assets']} added- or swapped-object layout variants, "
                     "which need LIBERO-Plus's assets.zip.")
    return "\n".join(lines) + "\n"


def _steps(limits: dict[str, int]) -> str:
    values = sorted(set(limits.values()))
    return " / ".join(map(str, values)) + " steps at most"
