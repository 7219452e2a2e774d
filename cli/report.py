"""The run report of ``wam4d run``: one markdown file and one HTML page.

It shows what each stage produced, read from the stages' own outputs under
``run.root``: the dataset summary (collect provenance), the teacher and cache
summary (cache provenance), training curves (``metrics.jsonl``), success
rates clean and perturbed (the eval suite's ``summary.json``) with rollout
videos and perturbation pictures, and the cost table (``bench/cost.json``).
The HTML page checks on load that each of its images and videos loads and
writes the outcome into ``#load-status`` (read by the test in Chromium).
"""

from __future__ import annotations

import html
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from wam4d.config import PipelineConfig


@dataclass
class Section:
    title: str
    paragraphs: list[str] = field(default_factory=list)
    tables: list[tuple[list[str], list[list[str]], str]] = field(default_factory=list)  # header, rows, id
    images: list[tuple[str, str]] = field(default_factory=list)  # (relative path, caption)
    videos: list[tuple[str, str]] = field(default_factory=list)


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
    s.paragraphs.append(f"Meta-World scripted experts; cameras {', '.join(prov['cameras'])} at "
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
    s = Section("Training")
    path = root / "train" / "metrics.jsonl"
    if not path.exists():
        s.paragraphs.append("No training metrics found.")
        return s
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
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
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("training curves")
    fig.tight_layout()
    img = out / "train_curves.png"
    fig.savefig(img, dpi=110)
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
        for video in cond.get("videos", [])[:1]:
            if Path(video).exists():
                s.videos.append((_rel(video, root), f"{name}: {Path(video).stem}"))
    s.tables.append((["condition", "success", "95 % CI", "progress", "episodes"], rows, "success"))
    s.paragraphs.append(f"Model {summary['model']}, {summary['episodes_per_task']} episodes per task "
                        f"per condition on {', '.join(summary['tasks'])}; evaluation seeds are disjoint "
                        "from the demonstration seeds.")
    for png in (root / "eval" / "suite").glob("suite.png"):
        s.images.append((_rel(png, root), "success by perturbation dimension"))
    for png in sorted((root / "eval" / "viz-perturbations").rglob("all.png"))[:1]:
        s.images.append((_rel(png, root), "what each perturbation does"))
    return s


def cost_section(root: Path) -> Section:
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
    s.paragraphs.append("Ratios (paired over blocks): " + ", ".join(
        f"{k} {v['median']:.3f} [{v['min']:.3f}-{v['max']:.3f}]" for k, v in res["ratios"].items()))
    return s


def to_markdown(title: str, sections: list[Section]) -> str:
    out = [f"# {title}", ""]
    for s in sections:
        out += [f"## {s.title}", ""]
        out += [p.replace("<code>", "`").replace("</code>", "`") + "\n" for p in s.paragraphs]
        for header, rows, _ in s.tables:
            out.append("| " + " | ".join(header) + " |")
            out.append("|" + "---|" * len(header))
            out += ["| " + " | ".join(r) + " |" for r in rows]
            out.append("")
        out += [f"![{cap}]({src})\n" for src, cap in s.images]
        out += [f"[video: {cap}]({src})\n" for src, cap in s.videos]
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
           "video{width:256px}</style>",
           f"<script>{_CHECK_SCRIPT}</script></head><body>", f"<h1>{e(title)}</h1>",
           "<p>Load check: <span id='load-status'>pending</span></p>"]
    for s in sections:
        out.append(f"<h2>{e(s.title)}</h2>")
        out += [f"<p>{p}</p>" for p in s.paragraphs]
        for header, rows, table_id in s.tables:
            out.append(f"<table id='{table_id}'><tr>" + "".join(f"<th>{e(h)}</th>" for h in header) + "</tr>")
            out += ["<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in rows]
            out.append("</table>")
        out += [f"<figure><img src='{e(src)}' alt='{e(cap)}'><figcaption>{e(cap)}</figcaption></figure>"
                for src, cap in s.images]
        out += [f"<figure><video controls muted preload='auto' src='{e(src)}'></video>"
                f"<figcaption>{e(cap)}</figcaption></figure>" for src, cap in s.videos]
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
