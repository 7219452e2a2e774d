"""The run report of ``wam4d run``: one markdown file and one HTML page.

It shows what each stage produced, read from the stages' own outputs under
``run.root``: the dataset summary (collect provenance), the teacher and cache
summary (cache provenance), training curves (``metrics.jsonl``), success
rates clean and perturbed (the eval suite's ``summary.json``) with rollout
videos (per task, the first success and failure of every condition, captioned
with task, condition, seed and outcome) and perturbation pictures, and the
cost table (``bench/cost.json``) with its goal and the hardware.

Warnings come from the stages' own checks, run again on their outputs (the
same text the stage logged): the training split and curves
(:func:`wam4d.train.checks.run_warnings`), videos whose replay differed from
the recorded episode, and a cost ratio too uncertain for its goal
(:func:`wam4d.bench.cost.cost_warnings`). They are listed at the top
(``#warnings``) and in their section.

The HTML page checks on load that each of its images and videos loads and
writes the outcome into ``#load-status`` (read by the test in Chromium).
"""

from __future__ import annotations

import html
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wam4d.config import PipelineConfig


@dataclass
class Section:
    title: str
    paragraphs: list[str] = field(default_factory=list)
    tables: list[tuple[list[str], list[list[str]], str]] = field(default_factory=list)  # header, rows, id
    images: list[tuple[str, str]] = field(default_factory=list)  # (relative path, caption)
    videos: list[tuple[str, str, str]] = field(default_factory=list)  # (relative path, caption, group)
    warnings: list[str] = field(default_factory=list)


def _rel(path: str | Path, root: Path) -> str:
    return os.path.relpath(Path(path).resolve(), root.resolve())


def dataset_section(root: Path) -> Section:
    from wam4d.store.dataset_meta import read_collect_provenance

    s = Section("Dataset")
    prov = read_collect_provenance(root / "dataset")
    if prov is None:
        s.paragraphs.append("No collected dataset found.")
        return s
    per_task: dict[str, list[int]] = {}
    for ep in prov["episodes"]:
        per_task.setdefault(ep["task"], []).append(ep["length"])
    rows = [[t, str(len(v)), str(sum(v)), str(prov["failed_attempts"].get(t, 0)), prov["instructions"][t]]
            for t, v in per_task.items()]
    s.tables.append((["task", "episodes", "frames", "failed attempts", "instruction"], rows, "dataset"))
    from wam4d.envs.simulators import LABELS, of_dataset

    bench = LABELS[of_dataset(prov, 0, str(root / "dataset"))]
    s.paragraphs.append(f"{bench} scripted experts; cameras {', '.join(prov['cameras'])} at "
                        f"{prov['image_size']} px, {prov['fps']} fps, codec {prov['codec']}; "
                        f"collected in {prov['collect_seconds']:.0f} s.")
    return s


def cache_section(root: Path) -> Section:
    from wam4d.store.cache import FeatureCache

    s = Section("Teacher and feature cache")
    try:
        cache = FeatureCache.open(root / "cache")
    except Exception as err:  # noqa: BLE001 - the report shows what is missing instead of failing
        s.paragraphs.append(f"No cache: {err}")
        return s
    teacher = cache.provenance.get("teacher", {})
    rows = []
    for view in cache.views:
        for name, dim in cache.features(view).items():
            rows.append([view, name, "x".join(map(str, cache.grid(view))), str(dim)])
    s.tables.append((["view", "feature", "token grid", "dim"], rows, "cache"))
    done = len(cache.done_episodes())
    s.paragraphs.append(f"Teacher <code>{html.escape(str(teacher.get('name')))}</code>; fingerprint "
                        f"<code>{cache.fingerprint}</code>; {done}/{cache.num_episodes} episodes done.")
    return s


def training_section(root: Path, out: Path) -> Section:
    from wam4d.figures import outside_legend
    from wam4d.train.checks import read_metrics, run_warnings

    s = Section("Training")
    path = root / "train" / "metrics.jsonl"
    if not path.exists():
        s.paragraphs.append("No training metrics found.")
        return s
    rows = read_metrics(path)
    s.warnings += run_warnings(root / "train")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({k for r in rows for k in r if k.startswith(("loss/", "val/"))})
    fig, ax = plt.subplots(figsize=(7, 4))
    for key in keys:
        pts = [(r["step"], r[key]) for r in rows if key in r and "step" in r]
        if pts:
            ax.plot(*zip(*pts, strict=True), label=key, marker="." if key.startswith("val/") else None)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    outside_legend(ax)
    ax.set_title("training curves")
    fig.tight_layout()
    img = out / "train_curves.png"
    fig.savefig(img, dpi=110, bbox_inches="tight")
    plt.close(fig)
    s.images.append((_rel(img, root), "losses by term (train) and validation"))
    last = rows[-1]
    s.paragraphs.append("Last logged step " + str(last.get("step")) + ": " + ", ".join(
        f"{k} {v:.4g}" for k, v in last.items() if k.startswith(("loss/", "val/"))))
    return s


def eval_section(root: Path) -> Section:
    s = Section("Evaluation: success clean and perturbed")
    summaries = sorted((root / "eval" / "suite").glob("*/summary.json"))
    if not summaries:
        s.paragraphs.append("No evaluation found.")
        return s
    summary = json.loads(summaries[0].read_text())
    rows = []
    for name, cond in summary["conditions"].items():
        o = cond["overall"]
        lo, hi = o["ci95"]
        rows.append([name, f"{100 * o['success_rate']:.1f} %", f"[{100 * lo:.0f}, {100 * hi:.0f}]",
                     f"{o['progress']:.2f}", str(o["episodes"])])
        add_videos(s, root, name, cond.get("videos", []))
    order = {t: i for i, t in enumerate(summary["tasks"])}
    s.videos.sort(key=lambda v: order.get(v[2], len(order)))  # by task, conditions in suite order
    s.tables.append((["condition", "success", "95 % CI", "progress", "episodes"], rows, "success"))
    s.paragraphs.append(f"Model {summary['model']}, {summary['episodes_per_task']} episodes per task "
                        f"per condition on {', '.join(summary['tasks'])}; `wam4d eval` refuses episodes that "
                        "start in a demonstration's scene wherever the dataset's provenance records them.")
    for png in (root / "eval" / "suite").glob("suite.png"):
        s.images.append((_rel(png, root), "success by perturbation dimension"))
    for png in sorted((root / "eval" / "viz-perturbations").rglob("all.png"))[:1]:
        s.images.append((_rel(png, root), "what each perturbation does"))
    return s


def clip_caption(clip: dict[str, Any], condition: str) -> str:
    """What a rollout video shows: task, condition, seed and outcome."""
    outcome = (f"success in {clip['length']} steps" if clip["success"] else
               f"failure after {clip['length']} steps (progress {100 * clip['progress']:.0f} %)")
    return f"{clip['task']} · {condition} · seed {clip['seed']} · {outcome}"


def add_videos(s: Section, root: Path, condition: str, clips: list[Any]) -> None:
    """The videos of one condition (a summary of an older version lists bare paths)."""
    for clip in clips:
        if isinstance(clip, str):
            clip = {"video": clip, "task": Path(clip).stem.rsplit("_ep", 1)[0]}
            caption = f"{clip['task']} · {condition} · {Path(clip['video']).stem}"
        else:
            caption = clip_caption(clip, condition)
        if not Path(clip["video"]).exists():
            s.warnings.append(f"eval: video {clip['video']} is listed in the summary but missing")
            continue
        if clip.get("same_as_record") is False:
            caption += " (replayed: differs from the recorded episode)"
            s.warnings.append(f"eval: {caption}: the replay filmed for this video differs from the "
                              "recorded episode; the policy or simulator is not deterministic here")
        s.videos.append((_rel(clip["video"], root), caption, clip["task"]))


def cost_section(root: Path) -> Section:
    from wam4d.bench.cost import cost_warnings, goal_line, judge
    from wam4d.provenance import describe_hardware

    s = Section("Training cost: baseline vs cached vs online")
    path = root / "bench" / "cost.json"
    if not path.exists():
        s.paragraphs.append("No cost benchmark found.")
        return s
    res = json.loads(path.read_text())
    rows = []
    for mode, m in res["modes"].items():
        mem = m["memory"].get("peak_gpu_mb", m["memory"].get("peak_rss_mb"))
        rows.append([mode, f"{m['step_s']['median']:.4f}", f"{mem:.0f}" if mem else "-",
                     f"{m['projected_total_h']:.2f}", f"{m['extra_trainable_mib']:.2f}",
                     f"{100 * m['data_wait_share']:.1f} %", f"{100 * m['teacher_share']:.1f} %"])
    s.tables.append((["mode", "s / step", "peak MiB", "projected h", "extra trainable MiB",
                      "data wait", "teacher share"], rows, "cost"))
    s.paragraphs.append("Ratios (paired over blocks), median [min-max]: " + ", ".join(
        f"{k} {v['median']:.3f} [{v['min']:.3f}-{v['max']:.3f}]" for k, v in res["ratios"].items()))
    goal = judge(res)
    if goal is not None:
        s.paragraphs.append(f"Goal: {html.escape(goal_line(goal))}: <b>{goal['verdict']}</b> "
                            f"over {goal['blocks'] or '?'} block(s).")
    s.paragraphs.append("Hardware: " + html.escape(describe_hardware(res.get("hardware", {}))) + ".")
    s.warnings += cost_warnings(res)
    return s


def _plain(text: str) -> str:
    """A paragraph's few HTML marks in markdown."""
    for tag, mark in (("code", "`"), ("b", "**")):
        text = text.replace(f"<{tag}>", mark).replace(f"</{tag}>", mark)
    return html.unescape(text)


def to_markdown(title: str, sections: list[Section]) -> str:
    out = [f"# {title}", ""]
    warnings = [w for s in sections for w in s.warnings]
    out += ["## Warnings", ""] + ([f"- {w}" for w in warnings] or ["None."]) + [""]
    for s in sections:
        out += [f"## {s.title}", ""]
        out += [f"> **Warning:** {w}\n" for w in s.warnings]
        out += [_plain(p) + "\n" for p in s.paragraphs]
        for header, rows, _ in s.tables:
            out.append("| " + " | ".join(header) + " |")
            out.append("|" + "---|" * len(header))
            out += ["| " + " | ".join(r) + " |" for r in rows]
            out.append("")
        out += [f"![{cap}]({src})\n" for src, cap in s.images]
        out += [f"[video: {cap}]({src})\n" for src, cap, _ in s.videos]
    return "\n".join(out)


_CHECK_SCRIPT = """
window.addEventListener('load', () => {
  const problems = [];
  document.querySelectorAll('img').forEach(i => {
    if (!i.complete || i.naturalWidth === 0) problems.push('image ' + i.getAttribute('src')); });
  const videos = Array.from(document.querySelectorAll('video'));
  const waits = videos.map(v => new Promise(done => {
    if (v.readyState >= 1 && v.videoWidth > 0) return done();
    v.addEventListener('loadedmetadata', () => done());
    v.addEventListener('error', () => { problems.push('video ' + v.getAttribute('src')); done(); });
    v.load();
  }));
  Promise.all(waits).then(() => {
    videos.forEach(v => { if (!(v.videoWidth > 0)) problems.push('video ' + v.getAttribute('src')); });
    const el = document.getElementById('load-status');
    el.textContent = problems.length ? 'errors: ' + problems.join(', ') :
      'ok: ' + document.images.length + ' images, ' + videos.length + ' videos';
  });
});
"""


def to_html(title: str, sections: list[Section]) -> str:
    e = html.escape
    out = ["<!doctype html><html><head><meta charset='utf-8'>", f"<title>{e(title)}</title>",
           "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
           "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px}"
           "th{background:#eee}figure{display:inline-block;margin:0.5em}img{max-width:100%}"
           "video{width:256px}figcaption{font-size:0.8em;max-width:256px}"
           ".warning{background:#fff3cd;border-left:4px solid #e0a800;padding:4px 8px;margin:4px 0}"
           "</style>",
           f"<script>{_CHECK_SCRIPT}</script></head><body>", f"<h1>{e(title)}</h1>",
           "<p>Load check: <span id='load-status'>pending</span></p>"]
    warnings = [w for s in sections for w in s.warnings]
    out.append(f"<h2>Warnings ({len(warnings)})</h2><ul id='warnings'>"
               + "".join(f"<li class='warning'>{e(w)}</li>" for w in warnings) + "</ul>"
               + ("" if warnings else "<p>None.</p>"))
    for s in sections:
        out.append(f"<h2>{e(s.title)}</h2>")
        out += [f"<p class='warning'>{e(w)}</p>" for w in s.warnings]
        out += [f"<p>{p}</p>" for p in s.paragraphs]
        for header, rows, table_id in s.tables:
            out.append(f"<table id='{table_id}'><tr>" + "".join(f"<th>{e(h)}</th>" for h in header) + "</tr>")
            out += ["<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in rows]
            out.append("</table>")
        out += [f"<figure><img src='{e(src)}' alt='{e(cap)}'><figcaption>{e(cap)}</figcaption></figure>"
                for src, cap in s.images]
        group = None
        for src, cap, task in s.videos:
            if task != group:
                out.append(f"<h3>Rollout videos: {e(task)}</h3>")
                group = task
            out.append(f"<figure class='rollout'><video controls muted loop preload='metadata' "
                       f"src='{e(src)}'></video><figcaption>{e(cap)}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out)


def write_report(cfg: PipelineConfig) -> Path:
    """Write ``<run.root>/report.md`` and ``report.html``; returns the HTML path."""
    root = Path(cfg.run.root)
    files = root / "report_files"
    files.mkdir(parents=True, exist_ok=True)
    sections = [dataset_section(root), cache_section(root), training_section(root, files),
                eval_section(root), cost_section(root)]
    title = f"wam4d run report ({cfg.run.profile} profile)"
    (root / "report.md").write_text(to_markdown(title, sections))
    page = root / "report.html"
    page.write_text(to_html(title, sections))
    return page
