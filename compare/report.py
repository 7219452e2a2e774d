"""The report of ``wam4d compare``: the paper's table shapes, paired statistics, claims.

Built from ``<results_dir>/data`` only (see :mod:`wam4d.compare.data`), after
every finished step, so it always says exactly which runs its numbers come
from and which are still missing. Tables: in-distribution success, the
perturbation suite (+ average), trajectory probes, video prediction,
layer similarity, and the paper's claims with a verdict each.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from wam4d import stats
from wam4d.compare.analysis import Analysis, diff_cell, md_table, num_cell, pct_cell
from wam4d.compare.data import (
    AVERAGE,
    data_dir,
    load_results,
    video_value,
)
from wam4d.compare.plan import control_caveat, finished_keys
from wam4d.compare.plots import difference_plot, similarity_plot, success_plot, training_plot
from wam4d.compare.primary import own_nulls, primary_section
from wam4d.compare.training import host_note, training_section
from wam4d.configtools import to_dict
from wam4d.provenance import environment, host_hardware, write_json_atomic

SATURATED = 0.95     # probe Top-1 at or above which the probe task is called saturated


def status_section(plan: Any, state: dict[str, Any], done: set[str]) -> tuple[str, bool]:
    missing = [s.key for s in plan.steps if s.key not in done]
    runs_done = [f"{a}-s{s}" for a, s in plan.runs
                 if all(st.key in done for st in plan.steps if st.arm == a and st.seed == s)]
    seconds: dict[str, list[float]] = {}
    cpu: dict[str, list[float]] = {}
    for s in plan.steps:
        if s.key in done:
            rec = state["steps"][s.key]
            seconds.setdefault(s.kind, []).append(float(rec["seconds"]))
            cpu.setdefault(s.kind, []).append(float(rec.get("cpu_seconds", float("nan"))))
    total = sum(sum(v) for v in seconds.values())
    lines = [f"**Status: {'complete' if not missing else 'PARTIAL'}** — {len(runs_done)} of "
             f"{len(plan.runs)} runs (arm x training seed) finished, {len(done)} of {len(plan.steps)} "
             f"steps. Every number below comes from the finished steps only."]
    if missing:
        lines.append(f"\nMissing steps ({len(missing)}): " + ", ".join(f"`{k}`" for k in missing[:40])
                     + (" ..." if len(missing) > 40 else ""))
    rows = [[k, len(v), f"{np.mean(v) / 60:.1f}", f"{np.mean(cpu[k]) / 60:.1f}", f"{sum(v) / 3600:.2f}"]
            for k, v in seconds.items()]
    lines.append("\nMeasured time of the finished steps on this machine (wall clock, and CPU time of "
                 "the process and its workers, of the sitting that finished each step; the machine "
                 "may have been shared):\n")
    lines.append(md_table(["step", "finished", "mean wall (min)", "mean CPU (min)", "total wall (h)"], rows))
    lines.append(f"Total wall time: {total / 3600:.2f} h.\n")
    return "\n".join(lines), not missing


def setup_section(a: Analysis) -> str:
    exp, res = a.exp, a.res
    rows = []
    for arm in exp.arms:
        over = json.dumps(arm.overrides, sort_keys=True) if arm.overrides else "(base)"
        role = "control" if arm.name == exp.control else ", ".join(
            [r for r, n in exp.roles.items() if n == arm.name]
            + [f"null of `{x.name}`" for x in exp.arms if x.null == arm.name])
        rows.append([f"`{arm.name}`", role, arm.about, f"`{over}`"])
    ds = res.dataset
    ev = a.plan.sections[next(iter(a.plan.sections))]["eval"]
    tr = {arm.name: a.plan.sections[exp.first_run(arm)]["train"] for arm in exp.arms}
    t0 = tr[exp.control]
    text = [md_table(["arm", "role", "what it is", "overrides of the base"], rows)]
    own = "; ".join(f"`{arm.name}` trains {list(arm.seeds)} only" for arm in exp.arms if arm.seeds)
    text.append(f"- Training seeds: {list(exp.seeds)} ({own or 'every arm'}; seed s also fixes "
                "initialisation, data order and noise, so arms with the same seed differ only by their "
                "settings).")
    caveat = control_caveat(exp, tr)
    if caveat:
        text.append(f"- **Caution:** {caveat}")
    if ds:
        text.append(f"- Demonstrations: {ds.get('episodes')} episodes, {ds.get('frames')} frames, "
                    f"tasks {', '.join(ds.get('tasks', []))}, {ds.get('image_size')} px, camera "
                    f"{', '.join(ds.get('cameras', []))}, codec {ds.get('codec')}.")
    text.append(f"- Model: `{t0['backbone']}` preset `{t0['preset']}`, {t0['image_size']} px, "
                f"{t0['future_frames']} future frames (stride {t0['frame_stride']}), action chunk "
                f"{t0['action_chunk']}; {t0['steps']} steps of batch {t0['batch_size']}, lr {t0['lr']}.")
    for name, t in tr.items():
        if t.get("trainer") == "lerobot":
            from wam4d.train.lerobot_anchor import anchor_options

            opts = ", ".join(f"{k.removeprefix('policy.')} {v}"
                             for k, v in anchor_options(t.get("lerobot_args")).items())
            text.append(f"- `{name}`: LeRobot's own policy trained by `lerobot-train` "
                        f"(`train.trainer: lerobot`, camera and `observation.state` as its only inputs), "
                        f"{t['steps']} steps of batch {t['batch_size']}; {opts}.")
    text.append(f"- Evaluation: {ev['episodes_per_task']} episodes per task per condition (seeds "
                f"{ev['seed']}..{ev['seed'] + ev['episodes_per_task'] - 1}, the same for every arm and "
                f"training seed), horizon {ev['horizon']}, {ev['flow_steps']} flow steps, "
                f"{ev['execute_steps']} actions executed per chunk; conditions: clean + "
                f"{', '.join(exp.perturbations) or 'none'} at level {exp.level}.")
    for name, c in res.caches.items():
        t = c.get("teacher") or {}
        text.append(f"- Cache `{name}`: teacher `{t.get('name')}`, features {c.get('features')}, grid "
                    f"{c.get('grid')}, {c.get('frames')} frames.")
    if a.plan.reference_cache:
        text.append(f"- Probes and layer similarity of every arm read the reference cache "
                    f"`{Path(a.plan.reference_cache).name}` (experiment `reference`: "
                    f"`{json.dumps(exp.reference)}`).")
    return "\n".join(text) + "\n"


def success_section(a: Analysis) -> str:
    exp = a.exp
    out = ["### In distribution (clean)\n",
           "Success rate over all finished training seeds and episodes, 95 % Wilson interval "
           "(episodes treated as independent); per-seed rates; the paired difference to the "
           f"control `{exp.control}` with its 95 % t interval over the training seeds' mean "
           "differences (S − 1 degrees of freedom; it carries the seed and the episode noise); "
           "**\\*** = distinguishable from zero. Secondary, deciding nothing: the crossed bootstrap "
           "(seeds x episodes resampled), too narrow at few seeds.\n"]
    rows = []
    tasks = sorted({r["task"] for rs in a.res.suite.values() for r in rs})
    for arm in a.arms:
        k, n, per_seed = a.rate(arm, "clean")
        if not n:
            continue
        lo, hi = stats.rate_interval(k, n)
        task_cells = []
        for t in tasks:
            kt = nt = 0
            for s in a.seeds(a.res.suite, arm):
                rs = [r for r in a.res.suite[f"{arm}-s{s}"] if r["condition"] == "clean" and r["task"] == t]
                kt += sum(r["success"] for r in rs)
                nt += len(rs)
            task_cells.append(pct_cell(kt / nt) if nt else "–")
        d = a.difference(arm, exp.control, "clean") if arm != exp.control else None
        b = a.bootstrap(arm, exp.control, "clean") if arm != exp.control else None
        rows.append([f"`{arm}`", f"{pct_cell(k / n)} [{pct_cell(lo)}, {pct_cell(hi)}]", f"{k}/{n}", *task_cells,
                     " / ".join(pct_cell(x) for x in per_seed), diff_cell(d) if d else "—",
                     diff_cell(b, mark=False) if b else "—"])
    out.append(md_table(["arm", "success % [95 % CI]", "successes", *tasks, "per seed", "Δ vs control (points)",
                         "crossed bootstrap (secondary)"], rows))
    if exp.perturbations:
        out.append(f"\n### Under perturbation (level {exp.level})\n")
        out.append("Success % per perturbation dimension (all finished seeds); Average = mean of the "
                   "dimensions.\n")
        rows = []
        for arm in a.arms:
            cells, vals = [], []
            for c in exp.perturbations:
                k, n, _ = a.rate(arm, c)
                vals.append(k / n if n else float("nan"))
                cells.append(pct_cell(vals[-1]))
            if all(not np.isfinite(v) for v in vals):
                continue
            rows.append([f"`{arm}`", *cells, pct_cell(float(np.nanmean(vals)))])
        out.append(md_table(["arm", *[c.capitalize() for c in exp.perturbations], "Average"], rows))
        out.append("\nPaired differences to the control (points, 95 % t interval over training "
                   "seeds, S − 1 df):\n")
        out.append(_contrast_table(a, a.others, exp.control))
        null = exp.roles.get("random_control", "")
        against = [x for x in a.others if x != null]
        if null in a.others and against:
            out.append(f"\nPaired differences to the null `{null}` (the random control; same "
                       "interval):\n")
            out.append(_contrast_table(a, against, null))
        for arm, own in own_nulls(exp):
            out.append(f"\nPaired differences of `{arm}` to its own null `{own}` (same interval):\n")
            out.append(_contrast_table(a, [arm], own))
    return "\n".join(out)


def _contrast_table(a: Analysis, arms: list[str], other: str) -> str:
    """Paired differences of ``arms`` to ``other`` on every condition, with Holm's adjustment
    over the table's per-condition p-values (the average is not a separate comparison)."""
    exp = a.exp
    rows, pvals, cells_at = [], [], []
    for arm in arms:
        row = [f"`{arm}` − `{other}`"]
        for c in ["clean", *exp.perturbations, AVERAGE]:
            d = a.difference(arm, other, c)
            row.append(diff_cell(d))
            if d is not None and c != AVERAGE:
                pvals.append(d.p)
                cells_at.append((arm, c))
        rows.append(row)
    out = [md_table(["comparison", "Clean", *[c.capitalize() for c in exp.perturbations], "Average"], rows)]
    keep = stats.holm(pvals)
    hits = [f"`{arm}` {c}" for (arm, c), k in zip(cells_at, keep, strict=True) if k]
    if pvals:
        best = min((p for p in pvals if np.isfinite(p)), default=float("nan"))
        out.append(f"\nAfter Holm's adjustment over these {len(pvals)} comparisons (t p-values; the "
                   f"smallest is {num_cell(best, 3)}), distinguishable from zero: "
                   f"{', '.join(hits) if hits else 'none'}.\n")
    else:
        out.append(f"\nNo paired comparison yet (an arm needs a finished run with the same training "
                   f"seed as `{other}`).\n")
    return "\n".join(out)


PROBE_METRICS = (("kl", "KL ↓", 4), ("ce", "CE ↓", 4), ("top1", "Top-1 ↑", 4), ("top5", "Top-5 ↑", 4),
                 ("top10", "Top-10 ↑", 4), ("rank", "Rank ↓", 2))


def _probe_result(r: dict[str, Any], kind: str, subset: str, baseline: str = "") -> dict[str, Any]:
    x = r["probes"][kind] if not baseline else r["baselines"][baseline][kind]
    return x if subset == "all" else x["moving"]


def _mean_cells(values: list[dict[str, Any]]) -> list[str]:
    return [f"{num_cell(mu, d)} ± {num_cell(sd, d)}" for mu, sd, d in
            ((*stats.mean_sd([v[m] for v in values]), d) for m, _, d in PROBE_METRICS)]


def moving_rule(a: Analysis) -> str:
    """How the probes' moving sources are defined in this experiment's runs."""
    shares = sorted({(sec.get("eval") or {}).get("probe_moving_share") for sec in a.plan.sections.values()}
                    - {None})
    share = "/".join(f"{x:g}" for x in shares) or "?"
    return (f"at least {share} of their landed points land outside their own cell "
            "(`eval.probe_moving_share`; cosine targets: the arg-max is not the own cell)")


def probe_section(a: Analysis) -> str:
    from wam4d.analysis.probe_baselines import BASELINES, LABELS

    if not a.res.probe:
        return "_no finished probe runs yet_\n"
    forms = sorted({str((r.get("target") or {}).get("form", "cosine")) for r in a.res.probe.values()})
    out = ["Frozen WAM, probe MLP trained on held-out-split tokens of the probed block; targets from "
           f"the reference cache ({', '.join(forms)}: see analysis/README.md). Mean ± sd over training seeds; "
           "Δ Top-1 to the control with the paired t interval over seeds. Moving sources: "
           f"{moving_rule(a)}. Baseline rows (italic) pool every finished run.\n"]
    for kind, title in (("f2f", "Frame-to-frame position prediction"), ("dest", "Destination prediction")):
        for subset in ("all", "moving"):
            rows = []
            for arm in a.arms:
                seeds = a.per_seed("probe", arm, lambda r, k=kind, s=subset: _probe_result(r, k, s)["top1"])
                runs = [a.res.probe[f"{arm}-s{seed}"] for seed in seeds]
                if not runs:
                    continue
                d = a.seed_difference("probe", arm, a.exp.control, lambda r, k=kind, s=subset:
                                      _probe_result(r, k, s)["top1"]) if arm != a.exp.control else None
                rows.append([f"`{arm}`", ",".join(map(str, sorted({r.get("block") for r in runs}))), len(runs),
                             *_mean_cells([_probe_result(r, kind, subset) for r in runs]),
                             diff_cell(d, 1.0, 4) if d else "—"])
            for name in BASELINES:
                vals_b = []
                for r in a.res.probe.values():
                    try:
                        vals_b.append(_probe_result(r, kind, subset, name))
                    except (KeyError, TypeError):
                        continue
                if vals_b and all(v is not None for v in vals_b):
                    rows.append([f"_{LABELS[name]}_", "", len(vals_b), *_mean_cells(vals_b), ""])
            out.append(f"\n#### {title}, {'all' if subset == 'all' else 'moving'} sources\n")
            out.append(md_table(["arm", "block", "runs", *[h for _, h, _ in PROBE_METRICS], "Δ Top-1"], rows))
    top = [r["probes"][k]["top1"] for r in a.res.probe.values() for k in ("f2f", "dest")]
    if top and min(top) >= SATURATED:
        out.append(f"\n**Every run's probe Top-1 is ≥ {SATURATED}**: the probe task saturates here (most "
                   "tokens' best match is their own position, which any block encodes), so differences "
                   "between arms in this table carry little information; compare with the position-only "
                   "rows and the moving sources.\n")
    return "\n".join(out)


def videopred_section(a: Analysis) -> str:
    if not a.res.videopred:
        return "_no finished video-prediction runs yet_\n"
    rows = []
    perturbed = list(a.exp.perturbations)
    for arm in a.arms:
        seeds = a.seeds(a.res.videopred, arm)
        if not seeds:
            continue
        cells = []
        for conds in (["clean"], perturbed):
            for metric, digits in (("psnr", 2), ("copy_psnr", 2), ("ssim", 3), ("copy_ssim", 3)):
                per = []
                for s in seeds:
                    rs = [r for r in a.res.videopred[f"{arm}-s{s}"]
                          if r["condition"] in conds and r["pairs"]
                          and not math.isnan(float(r.get(metric, "nan")))]
                    w = sum(r["pairs"] for r in rs)
                    per.append(sum(r[metric] * r["pairs"] for r in rs) / w if w else float("nan"))
                mu, sd = stats.mean_sd(per)
                cells.append(f"{num_cell(mu, digits)} ± {num_cell(sd, digits)}")
        d = (a.difference(arm, a.exp.control, AVERAGE if perturbed else "clean", "videopred",
                          video_value(a.res)) if arm != a.exp.control else None)
        rows.append([f"`{arm}`", len(seeds), *cells, diff_cell(d, 1.0, 2) if d else "—"])
    return ("Predicted future frames against the frames the simulator then rendered (closed loop), "
            "each beside *copy the current frame* on the same frame pairs (a model below it has "
            "learnt no motion). Mean ± sd over training seeds. Δ margin (perturbed): the arm's "
            "margin over copying minus the control's, per episode (each arm's rollouts visit its "
            "own states, so raw PSNR differences between arms also measure how predictable "
            "those states are), averaged per training seed, with the 95 % t interval over seeds "
            "(S − 1 df).\n\n"
            + md_table(["arm", "seeds", "PSNR clean", "copy PSNR clean", "SSIM clean", "copy SSIM clean",
                      "PSNR perturbed", "copy PSNR perturbed", "SSIM perturbed", "copy SSIM perturbed",
                      "Δ margin vs copy, perturbed (dB)"], rows))



def similarity_curves(a: Analysis) -> dict[str, dict[str, list[float]]]:
    """arm -> {"blocks", "absolute", "difference"} averaged over finished seeds."""
    out = {}
    for arm in a.arms:
        runs = [a.res.similarity[f"{arm}-s{s}"] for s in a.seeds(a.res.similarity, arm)]
        if not runs:
            continue
        blocks = sorted(int(b) for b in runs[0]["layers"])
        out[arm] = {"blocks": blocks, "seeds": len(runs)}
        for m in ("absolute", "difference"):
            out[arm][m] = [float(np.mean([r["layers"][str(b)][m] if str(b) in r["layers"] else r["layers"][b][m]
                                          for r in runs])) for b in blocks]
    return out


def similarity_section(a: Analysis, curves: dict[str, Any]) -> str:
    if not curves:
        return "_no finished similarity runs yet_\n"
    blocks = next(iter(curves.values()))["blocks"]
    rows = [[f"`{arm}`", c["seeds"], *[f"{x:+.3f} / {y:+.3f}" for x, y in zip(c["absolute"], c["difference"],
                                                                             strict=True)]]
            for arm, c in curves.items()]
    return ("Correlation of the token-similarity structure of each DiT block with the reference "
            "teacher's (features / frame-to-frame differences), mean over training seeds. See "
            "`plots/similarity.png`.\n\n"
            + md_table(["arm", "seeds", *[f"block {b}" for b in blocks]], rows))


def write_report(plan: Any, state: dict[str, Any]) -> Path:
    """Rebuild ``<results_dir>/report.md`` (+ plots, status, environment) from the data folder."""
    from wam4d.compare.claims import claims_section

    exp = plan.exp
    env = environment()  # before any output is rewritten, so the commit reads clean when it is
    results = Path(exp.results_dir)
    results.mkdir(parents=True, exist_ok=True)
    done = finished_keys(plan, state)
    res = load_results(plan, done)
    a = Analysis(plan, res)
    status, complete = status_section(plan, state, done)
    status += code_note(plan, state, done) + host_note(res.train)
    curves = similarity_curves(a)
    plots = results / "plots"
    success_plot(a, plots / "success.png")
    difference_plot(a, plots / "differences.png")
    similarity_plot(curves, plots / "similarity.png", list(a.arms))
    training_plot(res.train, plots / "training.png", list(a.arms))
    command = state.get("command") or f"wam4d compare {exp.path}"
    parts = [f"# {exp.name}: does the 4D-WAM alignment help?\n", exp.description + "\n", status,
             "\n## Reproduce / continue\n", *(_stale_note(plan, command, results) if plan.stale else [
             f"```bash\n{command}\n```\n",
             "The same command continues an interrupted experiment: finished steps are recognised by "
             "their fingerprints and skipped. In a fresh clone (no work folder) the runs kept in "
             f"`{results}/data` are not redone; the demonstrations and caches the missing runs need are "
             f"rebuilt first (deterministically). `{command} --report-only` rebuilds this report from "
             f"`{results}/data`; `{command} --dry-run` lists every step and whether it is finished. "
             "Experiment file: `experiment.yaml` (a copy), resolved sections of every run: "
             "`resolved.yaml`, software and hardware: `environment.json`.\n"]),
             "\n## Setup\n", setup_section(a),
             *(["\n## Primary contrasts\n", primary_section(a)] if exp.primary else []),
             "\n## Success rates\n", success_section(a),
             "\n![success](plots/success.png)\n\n![differences](plots/differences.png)\n",
             "\n## Trajectory probes\n", probe_section(a),
             "\n## Video prediction\n", videopred_section(a),
             "\n## Layer similarity to the teacher\n", similarity_section(a, curves),
             "\n![similarity](plots/similarity.png)\n",
             "\n## Training\n", training_section(a),
             "\nLoss curves of every finished run: `plots/training.png`.\n",
             "\n![training](plots/training.png)\n",
             "\n## The paper's claims\n", claims_section(a, complete)]
    if exp.notes:
        parts += ["\n## Budget and notes\n", exp.notes + "\n"]
    discussion = results / "discussion.md"
    if discussion.exists():
        parts += ["\n## Discussion\n", discussion.read_text()]
    (results / "report.md").write_text("\n".join(parts))
    _write_records(plan, state, done, results, env)
    return results / "report.md"


def code_note(plan: Any, state: dict[str, Any], done: set[str]) -> str:
    """Which code versions (wam4d/code_version.py) made the finished steps; a warning when one
    stage's steps come from more than one (a statistic over them would mix code)."""
    from wam4d.compare.plan import code_stage

    seen: dict[str, dict[int, int]] = {}
    for step in plan.steps:
        if step.key in done:
            stage = code_stage(step.kind)
            v = int((state["steps"].get(step.key, {}).get("code") or {}).get(stage, 1))  # before: 1
            seen.setdefault(stage, {}).setdefault(v, 0)
            seen[stage][v] += 1
    if not seen:
        return ""
    mixed = {s: vs for s, vs in seen.items() if len(vs) > 1}
    line = "Code versions of the finished steps: " + ", ".join(
        f"{s} {'/'.join(str(v) for v in sorted(vs))}" for s, vs in sorted(seen.items())) + ".\n"
    if mixed:
        line += ("\n**Mixed code.** " + "; ".join(
            f"{s} steps come from versions " + ", ".join(f"{v} ({n} steps)" for v, n in sorted(vs.items()))
            for s, vs in sorted(mixed.items())) + ": results made by different code are compared in "
            "one statistic here.\n")
    return "\n" + line


def _stale_note(plan: Any, command: str, results: Path) -> list[str]:
    """Reproduce section of a report rebuilt from the record of runs made by earlier code."""
    return [f"```bash\n{command} --report-only\n```\n",
            f"rebuilds this report from `{results}/data` and its record (`data/state.json`, "
            f"`resolved.yaml`: the sections every run was made with) in seconds, running nothing. "
            f"The runs were made by an earlier version of the code: {plan.stale} of their "
            f"{len(plan.steps)} steps fingerprint differently today, so `{command}` would redo them "
            "rather than continue (`--dry-run` lists them). Experiment file: `experiment.yaml` (a "
            "copy), software and hardware of this rebuild: `environment.json`.\n"]


def _write_plan_records(plan: Any, results: Path) -> None:
    """The experiment file's copy and the resolved sections of every run."""
    exp = plan.exp
    (results / "experiment.yaml").write_text(Path(exp.path).read_text())
    resolved = {"experiment": str(exp.path), "work_dir": str(exp.work_dir), "dataset": plan.dataset,
                "reference_cache": plan.reference_cache, "runs": plan.sections,
                "caches": {Path(p).name: to_dict(plan.step(k).section) for p, k in plan.caches.items()}}
    (results / "resolved.yaml").write_text(yaml.safe_dump(resolved, sort_keys=False))


def _write_records(plan: Any, state: dict[str, Any], done: set[str], results: Path,
                   env: dict[str, Any]) -> None:
    if not plan.stale:  # a plan read back from the record leaves the record as it is
        _write_plan_records(plan, results)
    env_path = results / "environment.json"
    env["cpu_model"] = host_hardware()["cpu_model"]
    try:
        mem = next(x for x in Path("/proc/meminfo").read_text().splitlines() if x.startswith("MemTotal"))
        env["memory_gib"] = round(int(mem.split()[1]) / 2**20, 1)
    except (OSError, StopIteration):
        pass
    write_json_atomic(env_path, env)
    steps = {s.key: {"done": s.key in done, "fingerprint": s.fingerprint,
                     **({"seconds": state["steps"][s.key]["seconds"]} if s.key in done else {})}
             for s in plan.steps}
    total = sum(v.get("seconds", 0.0) for v in steps.values())
    write_json_atomic(results / "status.json", {
        "command": state.get("command", ""), "complete": all(v["done"] for v in steps.values()),
        "finished_steps": sum(v["done"] for v in steps.values()), "steps_total": len(steps),
        "wall_time_h": round(total / 3600, 3), "steps": steps})


__all__ = ["AVERAGE", "Analysis", "data_dir", "write_report"]
