"""What the kept training records say, per arm: step time, final losses, the alignment terms'
share of the gradient, and the machines the runs trained on.

The alignment losses are logged (unweighted) by every arm, the baseline included, so the table
doubles as a manipulation check: an aligned arm should fit its teacher's targets better than the
baseline's untrained layer does, and a null's targets, which do not match the video, less well.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from wam4d.compare.analysis import Analysis, md_table, num_cell


def _spread(values: list[float], digits: int = 3) -> str:
    """``mean [min, max]`` over seeds ('–' when nothing was logged)."""
    v = [x for x in values if np.isfinite(x)]
    if not v:
        return "–"
    if len(v) == 1:
        return num_cell(v[0], digits)
    return f"{num_cell(float(np.mean(v)), digits)} [{num_cell(min(v), digits)}, {num_cell(max(v), digits)}]"


def _median(curve: list[dict[str, Any]], key: str, skip_first: bool = False) -> float:
    v = [c[key] for c in curve[1 if skip_first else 0:] if key in c]
    return float(np.median(v)) if v else float("nan")


def training_section(a: Analysis) -> str:
    """One row per arm: seeds, median step time, final validation losses, the final unweighted
    motion and destination losses, and the median alignment-gradient ratio."""
    rows = []
    for arm in a.arms:
        runs = [a.res.train[f"{arm}-s{s}"] for s in a.seeds(a.res.train, arm)]
        if not runs:
            continue
        final = [r.get("final", {}) for r in runs]
        ratio = [_median(r.get("curve", []), "grad/align_ratio") for r in runs]
        rows.append([f"`{arm}`", len(runs),
                     _spread([_median(r.get("curve", []), "time/step_s", skip_first=True) for r in runs]),
                     *(_spread([r.get("last_val", {}).get(f"val/{k}", float("nan")) for r in runs])
                       for k in ("latent", "action")),
                     _spread([f.get("loss/motion", float("nan")) for f in final]),
                     _spread([f.get("loss/dest", float("nan")) for f in final]),
                     _spread(ratio) if any(x > 0 for x in ratio if np.isfinite(x)) else "— (λ = 0)"])
    return ("Per arm, over its finished seeds: mean [lowest, highest]. Step time: the median of a "
            "run's logged steps (the first, which compiles, left out). Validation: the last "
            "validation's video (latent) and action losses, comparable across arms. Motion and "
            "destination: the final training batch's unweighted alignment losses, logged by every "
            "arm (the baseline's show how far an untrained layer is from the teacher). Gradient "
            "ratio: the median over the run of ‖∇(λ_m L_motion + λ_d L_dest)‖ / ‖∇L_main‖ over the "
            "blocks up to the aligned one.\n\n"
            + md_table(["arm", "seeds", "step (s)", "val latent", "val action", "motion loss",
                        "destination loss", "gradient ratio"], rows))


def host_note(train: dict[str, dict[str, Any]]) -> str:
    """Which machines the finished runs trained on (a study may span sittings on several); a
    warning when they differ, since float results differ across CPU generations."""
    from wam4d.provenance import describe_hardware

    if not train:
        return ""
    hosts: dict[str, int] = {}
    for record in train.values():
        host = record.get("host")
        name = describe_hardware(host) if host else "not recorded (runs harvested before hosts were)"
        hosts[name] = hosts.get(name, 0) + 1
    line = "\nTraining hosts of the finished runs: " + "; ".join(
        f"{h}: {n} run{'s' * (n != 1)}" for h, n in sorted(hosts.items())) + ".\n"
    if len(hosts) > 1:
        line += ("\n**Mixed hosts.** The same seed gives different floats on different CPU "
                 "generations, so one seed's arms may not share a machine; each run is still one draw "
                 "of its arm and seed.\n")
    return line
