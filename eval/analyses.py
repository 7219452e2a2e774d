"""The eval stage's analyses (rollouts, the perturbation suite, clean->randomised, pictures),
run by name through :func:`wam4d.analysis.run.evaluate`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from wam4d.eval.runner import (
    Context,
    clean_condition,
    collect_models,
    run_conditions,
    single_conditions,
)
from wam4d.progress import get_logger
from wam4d.provenance import write_json_atomic

log = get_logger("wam4d.eval")


def perturbation_listing() -> str:
    from wam4d.eval import PERTURBATIONS
    from wam4d.eval.perturb import DIMENSIONS, LEVELS, registry_name

    lines = [f"levels: {', '.join(map(str, LEVELS))} (1 mild ... 5 severe); draws seeded by "
             "eval.perturbation_seed and the episode seed"]
    for benchmark, title in (("metaworld", "Meta-World"), ("libero", "LIBERO (LIBERO-Plus)")):
        lines.append(f"\n{title}:")
        for name in DIMENSIONS:
            cls = PERTURBATIONS.get(registry_name(name, benchmark))
            origin = f" [{cls.origin}]" if cls.origin else ""
            lines.append(f"{name:11s} changes {cls.fields}{origin}\n{'':11s} {cls.levels_doc}")
    return "\n".join(lines)


def rollouts(ctx: Context, *, resume: bool, overwrite: bool) -> dict[str, Any]:
    """Clean plus one condition per ``eval.perturbations`` entry."""
    cfg = ctx.cfg
    summary = run_conditions(ctx, "rollouts", single_conditions(cfg, cfg.perturbations),
                             resume=resume, overwrite=overwrite)
    _print(summary)
    rename, note = labels(cfg.perturbations, ctx.info.benchmark)
    model_tables(Path(cfg.output) / "rollouts", "rollouts", ["clean", *cfg.perturbations],
                 f"Rollouts: clean and perturbed (level {cfg.level}), {len(ctx.tasks)} {_bench(ctx)}tasks",
                 rename=rename, average=False, note=note)
    return summary


def _rates(summary: dict[str, Any]) -> tuple[dict[str, float], dict[str, tuple[float, float]]]:
    conds = summary["conditions"]
    rates = {c: v["overall"]["success_rate"] for c, v in conds.items()}
    cis = {c: tuple(v["overall"]["ci95"]) for c, v in conds.items()}
    return rates, cis


def labels(names: tuple[str, ...] | list[str], benchmark: str) -> tuple[dict[str, str], str]:
    """Column labels and footnote saying which dimensions are native (LIBERO-Plus) or approximated."""
    from wam4d.eval.perturb_libero import labels as libero_labels

    return libero_labels(names, benchmark)


def _bench(ctx: Context) -> str:
    return "LIBERO " if ctx.info.benchmark == "libero" else ""


def model_tables(root: Path, analysis: str, columns: list[str], title: str,
                 rename: dict[str, str] | None = None, average: bool = True,
                 note: str = "") -> dict[str, Any]:
    """The table over every model evaluated into ``root`` (rows = models); ``note`` goes below it."""
    from wam4d.figures import bar_plot, model_table

    rename = rename or {}
    rows, errs = {}, {}
    for model, summary in collect_models(root).items():
        rates, cis = _rates(summary)
        rows[model] = {rename.get(c, c): v for c, v in rates.items()}
        errs[model] = {rename.get(c, c): v for c, v in cis.items()}
    cols = [rename.get(c, c) for c in columns]
    approx = [c for c in cols if c.endswith("(approx.)")]
    md = (f"# {title}\n\nSuccess rates (%), overall across tasks.\n\n"
          + model_table(rows, cols, average=average, approximated=approx))
    (root / f"{analysis}.md").write_text(md + (f"\n{note}\n" if note else ""))
    # where clean is no column of its own (the suite), each model's clean rate is a line
    reference = {m: r["clean"] for m, r in rows.items() if "clean" in r and "clean" not in cols}
    bar_plot(rows, cols, root / f"{analysis}.png", title=title, errors=errs, reference=reference)
    table = {"columns": cols, "rows": rows, "ci95": errs, **({"note": note} if note else {})}
    write_json_atomic(root / f"{analysis}.json", table)
    return table


def suite(ctx: Context, *, resume: bool, overwrite: bool) -> dict[str, Any]:
    """Every perturbation dimension at ``eval.level``: the LIBERO-Plus-style table."""
    cfg = ctx.cfg
    summary = run_conditions(ctx, "suite", single_conditions(cfg, cfg.suite), resume=resume,
                             overwrite=overwrite)
    root = Path(cfg.output) / "suite"
    rename, note = labels(cfg.suite, ctx.info.benchmark)
    name = "LIBERO-Plus perturbation suite" if ctx.info.benchmark == "libero" else "Perturbation suite"
    table = model_tables(root, "suite", list(cfg.suite),
                         f"{name} (level {cfg.level}), {len(ctx.tasks)} {_bench(ctx)}tasks",
                         rename=rename, note=note)
    rates, _ = _rates(summary)
    print((root / "suite.md").read_text())
    print(f"clean success: {100 * rates['clean']:.1f} %")
    return table


def clean2rand(ctx: Context, *, resume: bool, overwrite: bool) -> dict[str, Any]:
    """Trained on clean demos; evaluated clean and with every randomisation on at once."""
    from wam4d.eval.rollout import Condition

    cfg = ctx.cfg
    rand = Condition("rand", tuple(cfg.randomize), cfg.level, cfg.perturbation_seed)
    run_conditions(ctx, "clean2rand", [clean_condition(), rand], resume=resume, overwrite=overwrite)
    root = Path(cfg.output) / "clean2rand"
    rename, note = labels(cfg.randomize, ctx.info.benchmark)
    table = model_tables(root, "clean2rand", ["clean", "rand"],
                         f"Clean -> randomised ({', '.join(rename.get(n, n) for n in cfg.randomize)} "
                         f"at level {cfg.level})", rename={"clean": "clean", "rand": "rand."}, note=note)
    print((root / "clean2rand.md").read_text())
    return table


def viz_perturbations(ctx: Context, seeds: int = 4) -> Path:
    """One picture per dimension: rows = levels (clean first), columns = episode seeds."""
    from wam4d.envs.simulators import make_task
    from wam4d.eval.perturb import DIMENSIONS, LEVELS, build
    from wam4d.eval.perturb_libero import perturbed, scene
    from wam4d.figures import image_grid, text_tile

    out = Path(ctx.cfg.output) / "viz-perturbations"
    bench, task_name, cam = ctx.info.benchmark, ctx.tasks[0], ctx.info.camera
    tasks: dict[str, Any] = {}  # the scene last asked for (a LIBERO scene holds about 1.5 GB)

    def env_for(perts: list[Any]) -> Any:
        name = scene(perts, task_name) if bench == "libero" else ""
        if name not in tasks:
            for old in list(tasks):
                tasks.pop(old).close()
            tasks[name] = make_task(bench, task_name, ctx.info.image_size, (cam,), name)
        return perturbed(tasks[name], perts, bench)

    ep_seeds = ctx.seeds(seeds)
    overview: list[list[np.ndarray]] = []
    notes: dict[str, Any] = {}
    try:
        clean, plain = [], env_for([])
        for s in ep_seeds:
            plain.reset(s)
            clean.append(plain.render(cam))
        clean_text = plain.instruction
        for name in DIMENSIONS:
            rows, texts = [clean], {}
            for level in LEVELS:
                row = []
                for s in ep_seeds:
                    env = env_for([build(name, level, ctx.cfg.perturbation_seed, bench)])
                    env.reset(s)
                    image = env.render(cam)
                    if name == "language":  # show what changes: the words
                        image = text_tile(env.instruction, image.shape[0])
                    row.append(image)
                    texts.setdefault(level, env.instruction)
                rows.append(row)
            if name == "language":
                rows[0] = [text_tile(clean_text, clean[0].shape[0]) for _ in ep_seeds]
                notes["language"] = texts
            labels = ["clean"] + [f"level {lv}" for lv in LEVELS]
            image_grid(rows, labels, [f"seed {s}" for s in ep_seeds], out / f"{name}.png",
                       title=f"{name} on {task_name}")
            overview.append([r[0] for r in rows])
        image_grid(overview, list(DIMENSIONS), ["clean"] + [f"level {lv}" for lv in LEVELS],
                   out / "all.png", title=f"perturbations on {task_name} (seed {ep_seeds[0]})")
    finally:
        for t in tasks.values():
            t.close()
    write_json_atomic(out / "viz.json", {"task": task_name, "seeds": ep_seeds, **notes,
                                         "pictures": sorted(p.name for p in out.glob("*.png"))})
    print(f"pictures: {out.resolve()}")
    return out


def _print(summary: dict[str, Any]) -> None:
    from wam4d.figures import rollout_table

    print(rollout_table(summary))


def viz_pictures(ctx: Context, *, resume: bool, overwrite: bool) -> Path:
    """Pictures are cheap and redrawn every time; ``resume`` / ``overwrite`` do not apply."""
    return viz_perturbations(ctx)
