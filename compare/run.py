"""``wam4d compare EXPERIMENT.yaml``: arms x training seeds, the same demos and evaluation, one report.

The experiment (see :mod:`wam4d.compare.plan` for the file) expands to a plan
of steps: collect the demos once, extract every distinct feature cache once,
then for every training seed and arm: train, evaluate clean + every
perturbation dimension, and run the analyses (probes, layer similarity,
video prediction). Seeds are the outer loop, so after the first seed every arm
has a finished, paired run.

Resumable: ``<work_dir>/compare_state.json`` records each finished step with
its fingerprint. A re-run skips the finished steps, continues an interrupted
one from what it left (training from its last checkpoint, evaluation from its
finished episodes, extraction from its done markers) and redoes a step whose
settings changed. Raising the episode counts of a finished evaluation only
runs the added episodes.

After every step the step's results are copied into ``<results_dir>/data`` and
the report is rebuilt from that folder alone, so it always shows exactly the
finished runs and lists the missing ones. That folder also lets an experiment
continue on a machine without the work folder (a fresh clone): a run whose
every step is recorded there with the current fingerprint, data included, is
not redone; the dataset and caches are rebuilt (they are deterministic) only
when a run still needs them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import time
from pathlib import Path
from typing import Any

from wam4d import writer_lock
from wam4d.code_version import version
from wam4d.compare.plan import (
    Experiment,
    Plan,
    Step,
    arm_config,
    code_stage,
    control_caveat,
    digest,
    finished_keys,
    load_experiment,
    reference_extract,
    run_key,
    shuffled_source,
    step_fingerprint,
    step_status,
    with_source,
)
from wam4d.configtools import to_dict
from wam4d.errors import Wam4dError
from wam4d.progress import get_logger
from wam4d.provenance import write_json_atomic

log = get_logger("wam4d.compare")

STATE_FILE = "compare_state.json"


# -- stage calls ---------------------------------------------------------------------

def _collect(cfg: Any, resume: bool, overwrite: bool) -> None:
    from wam4d.collect.job import collect

    collect(cfg, resume=resume, overwrite=overwrite)


def _extract(cfg: Any, store: Any, resume: bool, overwrite: bool) -> None:
    from wam4d.extract.job import extract, report

    summary = extract(cfg, store=store, resume=resume, overwrite=overwrite)
    if summary.failed:
        raise Wam4dError(f"extraction into {cfg.output} failed for {len(summary.failed)} episode(s):\n"
                         + report(summary, cfg.output))


def _train(cfg: Any, store: Any, resume: bool, overwrite: bool) -> None:
    from wam4d.train.trainer import train

    train(cfg, store=store, resume=resume, overwrite=overwrite)


def _evaluate(kind: str, cfg: Any, resume: bool, overwrite: bool) -> None:
    from wam4d.analysis.run import evaluate

    feature = reference_feature(cfg.cache) if kind in ("probe", "similarity") else ""
    evaluate(cfg, kind, resume=resume, overwrite=overwrite, feature=feature)


def reference_feature(cache_path: str) -> str:
    """The feature every arm's token analyses read: the reference cache's own.

    Arms trained on another teacher (e.g. ``random``) name a feature in their
    checkpoint that the reference cache lacks; every arm alike reads the
    reference teacher's feature (its first, the only one of every teacher here).
    """
    from wam4d.store.cache import FeatureCache

    if not cache_path:
        return ""
    cache = FeatureCache.open(cache_path)
    return next(iter(cache.features(cache.views[0])), "")


# -- the plan ------------------------------------------------------------------------

def dataset_identity(root: Path) -> str:
    """Fingerprint of an existing dataset: its metadata (layout, episodes, provenance)."""
    meta = root / "meta"
    if not (meta / "info.json").exists():
        raise Wam4dError(f"dataset {root}: no meta/info.json; give the root of a LeRobotDataset v3")
    parts = {p.name: p.read_text() for p in sorted(meta.glob("*.json"))}
    return digest({"dataset": parts})


def _full(*sections: Any, drop: tuple[str, ...] = ()) -> str:
    docs = []
    for s in sections:
        d = to_dict(s)
        docs.append({k: v for k, v in d.items() if k not in drop} if isinstance(d, dict) else d)
    return digest(docs)


def build_plan(exp: Experiment) -> Plan:
    """Every step of the experiment, in execution order, with its fingerprint."""
    work = exp.work_dir
    cfgs = {a.name: arm_config(exp, a) for a in exp.arms}
    control = cfgs[exp.control]
    steps: list[Step] = []
    if exp.dataset:
        root = Path(exp.dataset)
        ds_fp = dataset_identity(root)
    else:
        root = work / "dataset"
        col = dataclasses.replace(control.collect, output=str(root))
        ds_fp = step_fingerprint("collect", [col], [])
        steps.append(Step("collect", "collect", ds_fp, _full(col),
                          lambda r, o, c=col: _collect(c, r, o), col, output=str(root)))
    caches: dict[str, str] = {}
    cache_fp: dict[str, str] = {}

    def cache_for(extract: Any, store: Any) -> str:
        upstream, run_extract, source = [ds_fp], extract, shuffled_source(extract)
        if source is not None:  # a null arm reading a sibling cache: that cache comes first
            src = cache_for(source, store)
            upstream, run_extract = [ds_fp, cache_fp[src]], with_source(extract, src)
        fp = step_fingerprint("extract", [extract, store], upstream)
        path = str(work / "caches" / f"{extract.teacher}-{fp[:8]}")
        if path not in caches:
            ex = dataclasses.replace(run_extract, dataset=str(root), output=path)
            key = f"extract/{extract.teacher}-{fp[:8]}"
            steps.append(Step(key, "extract", fp, _full(ex, store),
                              lambda r, o, c=ex, st=store: _extract(c, st, r, o), ex, output=path))
            caches[path], cache_fp[path] = key, fp
        return path

    arm_cache = {n: cache_for(c.extract, c.store) for n, c in cfgs.items()
                 if c.train.mode != "baseline" and c.train.trainer != "lerobot"}
    ref = ""
    if {"probe", "similarity"} & set(exp.analyses):
        ref = cache_for(reference_extract(exp, control), control.store)
    runs, sections = [], {}
    for seed in exp.seeds:
        for arm in exp.arms:
            if not exp.trains(arm, seed):
                continue
            cfg = cfgs[arm.name]
            name = run_key(arm.name, seed)
            cache = arm_cache.get(arm.name, "")
            tr = dataclasses.replace(cfg.train, dataset=str(root), cache=cache, seed=seed,
                                     output=str(work / "train" / arm.name / f"s{seed}"))
            tr_fp = step_fingerprint("train", [tr], [ds_fp, cache_fp.get(cache, "")])
            steps.append(Step(f"train/{arm.name}/s{seed}", "train", tr_fp, _full(tr),
                              lambda r, o, c=tr, st=cfg.store: _train(c, st, r, o), tr,
                              arm=arm.name, seed=seed, output=tr.output))
            # the dataset is given, not read from the checkpoint's record: a moved work folder
            # still evaluates (the record holds the absolute path it was trained on)
            ev = dataclasses.replace(cfg.eval, checkpoint=tr.output, output=str(work / "eval"),
                                     name=name, dataset=str(root), cache="")
            # the analyses read a wam4d checkpoint's layers and video: a LeRobot anchor has the suite
            kinds = ["suite"] + [a for a in ("probe", "similarity", "videopred")
                                 if a in exp.analyses and cfg.train.trainer != "lerobot"]
            for kind in kinds:
                e = dataclasses.replace(ev, cache=ref) if kind in ("probe", "similarity") else ev
                up = [tr_fp, cache_fp[ref]] if kind in ("probe", "similarity") else [tr_fp]
                grow = {"suite": {"episodes_per_task": e.episodes_per_task},
                        "videopred": {"videopred_episodes": e.videopred_episodes}}.get(kind, {})
                steps.append(Step(f"{kind}/{arm.name}/s{seed}", kind, step_fingerprint(kind, [e], up),
                                  _full(e, drop=tuple(grow)) + digest(up),
                                  lambda r, o, k=kind, c=e: _evaluate(k, c, r, o), e, grow,
                                  arm.name, seed, str(work / "eval" / kind / name)))
            runs.append((arm.name, seed))
            sections[name] = {"train": to_dict(tr), "eval": to_dict(ev),
                              "extract": to_dict(cfg.extract) if cache else None,
                              "cache": cache}
    for step in steps:  # a step resumes only when its identity is unchanged too (e.g. IMAGE_DRAWS)
        step.full = digest([step.full, step.fingerprint])
    return Plan(exp, steps, str(root), caches, ref, runs, sections)


# -- state ---------------------------------------------------------------------------

def load_state(work: Path) -> dict[str, Any]:
    path = work / STATE_FILE
    state = json.loads(path.read_text()) if path.exists() else {}
    state.setdefault("steps", {})
    state.setdefault("started", {})
    return state


def save_state(work: Path, state: dict[str, Any]) -> None:
    write_json_atomic(work / STATE_FILE, state)


def run_finished(plan: Plan, state: dict[str, Any], step: Step) -> bool:
    """True when ``step`` completes its (arm, seed) run, or is a shared step (data, caches)."""
    if not step.arm:
        return True
    return all(step_status(s, state) == "done" for s in plan.steps
               if s.arm == step.arm and s.seed == step.seed)


def adopt_kept_runs(plan: Plan, state: dict[str, Any]) -> list[str]:
    """Mark as done the runs finished in an earlier sitting whose work folder is gone.

    A run is adopted when none of its steps is in the work state and every one is
    recorded in the results folder with the current fingerprint and its data file
    present. Shared steps (dataset, caches) are adopted only when no run is left
    that needs them. Returns the adopted step keys.
    """
    from wam4d.compare.data import KEPT_FILES, RUN_DIR, data_dir

    data = data_dir(plan)
    kept_path, manifest_path = data / "state.json", data / "manifest.json"
    if not kept_path.exists() or not manifest_path.exists():
        return []
    kept = json.loads(kept_path.read_text()).get("steps", {})
    manifest = json.loads(manifest_path.read_text())

    def keepable(step: Step) -> bool:
        rec = kept.get(step.key) or {}
        return (rec.get("fingerprint") == step.fingerprint == manifest.get(step.key)
                and rec.get("grow", {}) == step.grow)

    adopted: list[str] = []
    for arm, seed in plan.runs:
        steps = [s for s in plan.steps if s.arm == arm and s.seed == seed]
        if any(s.key in state["steps"] for s in steps):
            continue
        folder = data / RUN_DIR / run_key(arm, seed)
        if all(keepable(s) and (folder / KEPT_FILES[s.kind]).exists() for s in steps):
            adopted += [s.key for s in steps]
    shared = [s for s in plan.steps if not s.arm]
    runs_left = any(s.key not in state["steps"] and s.key not in adopted for s in plan.steps if s.arm)
    if not runs_left:
        adopted += [s.key for s in shared if s.key not in state["steps"] and keepable(s)]
    for key in adopted:
        state["steps"][key] = {**kept[key], "kept": True}
    return adopted


# -- running -------------------------------------------------------------------------

def cpu_seconds() -> float:
    """CPU time of this process and of its finished children (worker pools), user + system."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def commit_results(results: Path, message: str) -> None:
    """Commit the results folder alone (other staged files are left out of the commit)."""
    for attempt in range(10):
        add = subprocess.run(["git", "add", "--", str(results)], capture_output=True, text=True)
        if add.returncode == 0:
            done = subprocess.run(["git", "commit", "-q", "-m", message, "--", str(results)],
                                  capture_output=True, text=True)
            if done.returncode == 0 or "nothing" in (done.stdout + done.stderr):
                return
            err = done.stderr
        else:
            err = add.stderr
        if "index.lock" not in err:
            log.warning("could not commit %s: %s", results, err.strip())
            return
        time.sleep(3 + attempt)
    log.warning("could not commit %s: git index stayed locked", results)


def run_experiment(exp: Experiment, *, command: str, commit: bool = False) -> dict[str, Any]:
    """Run every unfinished step; after each, harvest its data and rebuild the report."""
    from wam4d.compare.data import harvest
    from wam4d.compare.report import write_report

    plan = build_plan(exp)
    caveat = control_caveat(exp, {arm.name: plan.sections[exp.first_run(arm)]["train"] for arm in exp.arms})
    if caveat:
        log.warning("%s: %s", exp.path, caveat)
    work = exp.work_dir
    writer_lock.hold(work, "compare work folder")  # one compare per work folder (compare_state.json)
    state = load_state(work)
    state["command"] = command
    adopted = adopt_kept_runs(plan, state)
    if adopted:
        save_state(work, state)
        print(f"[compare] {len(adopted)} steps of runs finished in an earlier sitting are taken from "
              f"{exp.results_dir / 'data'}", flush=True)
    todo = [s for s in plan.steps if step_status(s, state) != "done"]
    print(f"[compare] {exp.name}: {len(plan.steps) - len(todo)} of {len(plan.steps)} steps finished; "
          f"{len(todo)} to run", flush=True)
    for s in plan.steps:  # data of steps finished earlier (e.g. a results folder started afresh)
        if s not in todo and not state["steps"][s.key].get("kept"):
            harvest(plan, s, state)
    write_report(plan, state)
    for i, step in enumerate(todo):
        status = step_status(step, state)
        print(f"[compare] ({i + 1}/{len(todo)}) {step.key}: {'resuming' if status == 'resume' else 'running'}",
              flush=True)
        state["started"][step.key] = step.full
        save_state(work, state)
        start, cpu0 = time.time(), cpu_seconds()
        step.action(status == "resume", status == "fresh")
        seconds, cpu = time.time() - start, cpu_seconds() - cpu0
        prev = state["steps"].get(step.key, {})
        if status == "resume" and prev.get("fingerprint") == step.fingerprint:
            seconds += float(prev.get("seconds", 0.0))  # grown evaluation: time of both sittings
            cpu += float(prev.get("cpu_seconds", 0.0))
        stage = code_stage(step.kind)
        state["steps"][step.key] = {"fingerprint": step.fingerprint, "grow": step.grow,
                                    "code": {stage: version(stage)},
                                    "seconds": round(seconds, 1), "cpu_seconds": round(cpu, 1),
                                    "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        save_state(work, state)
        harvest(plan, step, state)
        print(f"[compare] {step.key} done in {seconds:.0f} s", flush=True)
        if run_finished(plan, state, step):  # the report follows every finished run
            report = write_report(plan, state)
            print(f"[compare] report {report}", flush=True)
            if commit and step.arm:
                done = len(finished_keys(plan, state))
                commit_results(exp.results_dir, f"results: {exp.name}: run {step.arm}-s{step.seed} "
                                                f"finished ({done}/{len(plan.steps)} steps)")
    if todo:
        write_report(plan, state)
        if commit:
            commit_results(exp.results_dir, f"results: {exp.name}: all {len(plan.steps)} steps finished")
    print(f"[compare] {exp.name}: every step finished; report {exp.results_dir / 'report.md'}")
    return state


def print_plan(plan: Plan, state: dict[str, Any]) -> None:
    for s in plan.steps:
        rec = state["steps"].get(s.key, {})
        status = step_status(s, state)
        took = f" ({rec['seconds']:.0f} s{', kept' if rec.get('kept') else ''})" if status == "done" else ""
        print(f"{status:7s} {s.key}{took}")
    done = finished_keys(plan, state)
    print(f"{len(done)} of {len(plan.steps)} steps finished")


def command_line(args: argparse.Namespace) -> str:
    parts = ["wam4d", "compare", str(args.experiment)]
    if getattr(args, "out", None):
        parts += ["--out", str(args.out)]
    return " ".join(parts)


def reproduce_command(experiment: str | Path) -> str:
    """What a rebuilt report tells a reader to run: the experiment file given (relative to the
    working folder when inside it), without ``--out``: the experiment's own results folder."""
    path = Path(experiment)
    try:
        path = path.resolve().relative_to(Path.cwd().resolve())
    except ValueError:
        pass
    return f"wam4d compare {path}"


def cli_compare(section: Any, args: argparse.Namespace) -> int:
    """Handler of ``wam4d compare EXPERIMENT.yaml [--out DIR] [--dry-run | --report-only |
    --power-from RESULTS_DIR [--effect POINTS] [--stand-in ARM OTHER]]``."""
    from wam4d.compare.data import harvest
    from wam4d.compare.report import write_report

    exp = load_experiment(args.experiment, getattr(args, "out", None))
    command = command_line(args)
    if getattr(args, "stand_in", None) and not getattr(args, "power_from", None):
        raise Wam4dError("--stand-in sizes a design from a source's runs: give --power-from RESULTS_DIR too")
    if getattr(args, "power_from", None):
        from wam4d.compare.power import power_report

        stand_in = getattr(args, "stand_in", None)
        print(power_report(exp, args.power_from, float(args.effect),
                           tuple(stand_in) if stand_in else None))
        return 0
    if getattr(args, "dry_run", False):
        plan, state = build_plan(exp), load_state(exp.work_dir)
        adopt_kept_runs(plan, state)  # what a run would take from the results folder (nothing saved)
        print_plan(plan, state)
        return 0
    if getattr(args, "report_only", False):
        from wam4d.compare.kept import redo_count

        plan, shown = build_plan(exp), reproduce_command(args.experiment)  # the file given here
        if (exp.work_dir / STATE_FILE).exists():
            state = {**load_state(exp.work_dir), "command": shown}
            for s in plan.steps:
                if step_status(s, state) == "done" and not state["steps"][s.key].get("kept"):
                    harvest(plan, s, state)
        else:  # no work folder: the kept data and its record of finished steps
            kept = exp.results_dir / "data" / "state.json"
            if not kept.exists():
                raise Wam4dError(f"{exp.work_dir / STATE_FILE} and {kept} are missing: nothing "
                                 f"to report; run `{command}` first")
            state = {"started": {}, **json.loads(kept.read_text()), "command": shown}
            stale = redo_count(plan, state)
            if stale:  # made by earlier code: report from the record, not from today's plan
                from wam4d.compare.kept import kept_plan

                log.warning("%s: %d kept steps would be redone by `%s` (made by earlier code); the "
                            "report is rebuilt from the record in %s", exp.path, stale, command,
                            exp.results_dir)
                plan = kept_plan(exp, stale)
        print(f"report: {write_report(plan, state)}")
        return 0
    run_experiment(exp, command=command, commit=bool(getattr(args, "commit", False)))
    return 0


__all__ = ["Plan", "Step", "build_plan", "cli_compare", "load_state", "run_experiment",
           "step_status"]
