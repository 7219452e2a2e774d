"""Stage 0, ``wam4d collect``: scripted demonstrations as a LeRobotDataset.

``collect.benchmark`` chooses the simulator: Meta-World (``collect/metaworld.py``)
or LIBERO (``collect/libero.py``); each says how its tasks are named and checked,
which features the dataset has and how an episode is recorded. Everything
below is shared.

Work is cut into *slots*: slot ``k`` of task ``T`` is the k-th demonstration
of T. Attempt ``a`` of that slot uses seed ``seed + a * episodes_per_task + k``
(unique per task), so every episode is reproducible from (task, seed) and the
seeds are recorded for evaluation to avoid. A slot is recorded by one worker
process into its own one-episode LeRobotDataset under ``<output>.parts/``,
with its geometry sidecar and a done marker written last. When all slots are
settled, the parts are merged in slot order with lerobot's
``aggregate_datasets`` into ``<output>.assembling/dataset`` (a scratch folder
collect marks as its own; after checking that every
part's videos hold the codec they declare, ``store/video_codecs.py``: the merge
copies packets as they are); its image statistics are
recomputed in float over the decoded frames (``store/image_stats.py``), and
it is renamed to ``<output>``; the sidecar episodes move beside it. An
interrupted run resumed with ``--resume`` therefore ends with the same
dataset as an uninterrupted one.
The assembled dataset's content identity (``meta/wam4d_identity.json``, see
``store/dataset_id.py``) is recorded before the rename: caches extracted from
it keep it, and training refuses a cache of another (re-collected) dataset.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wam4d.collect.recording import Recording
from wam4d.config import CollectConfig
from wam4d.envs.simulators import STATE_CONVENTIONS, STATE_CONVENTIONS_BEFORE_RECORDED
from wam4d.errors import Wam4dError
from wam4d.outputs import (
    check_removable,
    check_scratch,
    claim_output,
    has_content,
    remove_output,
    remove_scratch,
)
from wam4d.progress import bar, get_logger
from wam4d.provenance import environment, write_json_atomic, write_resolved_config
from wam4d.store import dataset_id
from wam4d.store.dataset_meta import COLLECT_PROVENANCE, camera_key
from wam4d.store.geometry import SIDECAR_NAME
from wam4d.store.image_stats import rewrite_image_stats
from wam4d.store.sidecar import CameraFrames, EpisodeGeometry, Sidecar, episode_key
from wam4d.store.video_codecs import check_video_codecs
from wam4d.threads import usable_cores

log = get_logger("wam4d.collect")

BENCHMARKS = {"metaworld": "wam4d.collect.metaworld", "libero": "wam4d.collect.libero"}


def benchmark(cfg: CollectConfig) -> Any:
    """The benchmark module of ``cfg.benchmark`` (tasks, features, recording)."""
    import importlib

    return importlib.import_module(BENCHMARKS[cfg.benchmark])


@dataclass(frozen=True)
class Slot:
    index: int  # global slot order = final episode order (task-major)
    task: str
    k: int

    def seed(self, cfg: CollectConfig, attempt: int) -> int:
        return cfg.seed + attempt * cfg.episodes_per_task + self.k

    @property
    def name(self) -> str:
        return f"slot_{self.index:06d}"


def plan_slots(cfg: CollectConfig) -> list[Slot]:
    slots = []
    for task in cfg.tasks:
        for k in range(cfg.episodes_per_task):
            slots.append(Slot(len(slots), task, k))
    return slots


def dataset_features(cfg: CollectConfig) -> dict[str, Any]:
    return benchmark(cfg).features(cfg)


def write_slot(part_dir: Path, rec: Recording, task: Any, seed: int, cfg: CollectConfig) -> int:
    """Write a recorded episode as a one-episode LeRobotDataset plus its sidecar."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if part_dir.exists():
        shutil.rmtree(part_dir)
    vcodec = "h264" if cfg.codec == "png" else cfg.codec
    ds = LeRobotDataset.create(repo_id=cfg.repo_id, fps=task.fps, features=dataset_features(cfg),
                               root=part_dir / "dataset", robot_type=benchmark(cfg).ROBOT_TYPE,
                               use_videos=cfg.codec != "png", vcodec=vcodec)
    n = rec.length
    for i in range(n):
        frame = {camera_key(c): rec.images[c][i] for c in cfg.cameras}
        frame.update({key: values[i] for key, values in rec.columns.items()})
        frame["task"] = task.instruction
        ds.add_frame(frame)
    ds.save_episode(parallel_encoding=False)
    ds.finalize()
    if cfg.sidecar:
        side = Sidecar.create(part_dir / SIDECAR_NAME, cameras=list(cfg.cameras),
                              image_size=cfg.image_size, body_names=task.body_names())
        cams = {c: CameraFrames(depth=np.stack(rec.depth[c]), segmentation=np.stack(rec.segmentation[c]),
                                K=task.camera_geometry(c).K, T_world_cam=np.stack(rec.poses[c]))
                for c in cfg.cameras}
        side.write_episode("episode", EpisodeGeometry(task.task, seed, np.stack(rec.body_pos),
                                                      np.stack(rec.body_quat), cams))
    return n


def _worker(slots: list[Slot], cfg: CollectConfig, parts: str, queue: Any) -> None:
    """Record ``slots`` in order; report each settled slot on ``queue``."""
    os.environ.setdefault("LP_NUM_THREADS", "1")
    quiet_libraries()
    bench = benchmark(cfg)
    envs: dict[str, Any] = {}  # the current task's only: slots come task by task, a LIBERO scene holds ~1 GB
    try:
        for slot in slots:
            if slot.task not in envs:
                for env in envs.values():
                    env.close()
                envs = {slot.task: bench.open_task(slot.task, cfg)}
            task = envs[slot.task]
            part = Path(parts) / slot.name
            marker = {"slot": slot.index, "task": slot.task, "k": slot.k, "success": False,
                      "seed": None, "attempts": 0, "length": 0}
            for attempt in range(cfg.max_attempts_per_episode):
                seed = slot.seed(cfg, attempt)
                rec = bench.record(task, seed, cfg)
                marker["attempts"] = attempt + 1
                if rec.success:
                    marker.update(rec.info)
                    marker.update(success=True, seed=seed, length=write_slot(part, rec, task, seed, cfg))
                    break
            write_json_atomic(part / "done.json", marker)
            queue.put(("slot", marker))
    except Exception as err:  # noqa: BLE001 - reported to the parent, which fails loudly
        queue.put(("error", f"{type(err).__name__}: {err}"))
        raise
    finally:
        for env in envs.values():
            env.close()


def quiet_libraries() -> None:
    """Silence per-episode chatter of the encoder and datasets libraries."""
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")
    import av
    import datasets

    datasets.disable_progress_bars()
    av.logging.set_level(av.logging.ERROR)
    av.logging.set_libav_level(av.logging.ERROR)  # ffmpeg's own printing (encoder stats)


def _read_marker(parts: Path, slot: Slot) -> dict[str, Any] | None:
    path = parts / slot.name / "done.json"
    if not path.exists():
        return None
    marker = json.loads(path.read_text())
    if marker.get("task") != slot.task or marker.get("k") != slot.k:
        return None
    return marker


def _prepare_output(cfg: CollectConfig, resume: bool, overwrite: bool) -> tuple[Path, Path]:
    out = Path(cfg.output)
    parts = out.with_name(out.name + ".parts")
    if overwrite:
        remove_outputs(cfg)
    elif (out.exists() or parts.exists()) and not resume:
        raise Wam4dError(f"{out}: output already exists; pass --resume to add the missing episodes "
                         "or --overwrite to start again")
    check_scratch(scratch_path(out), "collect", out)  # refused now, not after the episodes
    if resume and parts.exists():
        previous = parts / "collect_config.json"
        if previous.exists():
            old = json.loads(previous.read_text())
            old.setdefault("benchmark", "metaworld")  # recorded before there was a choice
            mine = _parts_config(cfg)
            keys = ("benchmark", "image_size", "cameras", "codec", "sidecar", "seed", "horizon", "repo_id")
            diff = [k for k in keys if json.dumps(old.get(k)) != json.dumps(mine.get(k))]
            if diff:
                raise Wam4dError(f"{parts}: cannot resume, collect.{diff[0]} changed "
                                 f"({old.get(diff[0])!r} -> {mine.get(diff[0])!r}); use --overwrite")
            _check_recorded(parts, old, mine)
    if not has_content(parts):
        claim_output(parts, "collect")
    write_json_atomic(parts / "collect_config.json", _parts_config(cfg))
    return out, parts


def _parts_config(cfg: CollectConfig) -> dict[str, Any]:
    """What the parts folder records about how its episodes were made (checked on resume)."""
    bench = benchmark(cfg)
    return {**asdict(cfg), "demo_scenes": bench.DEMO_SCENES, **_state_record(bench.NAME)}


def _state_record(name: str) -> dict[str, str]:
    """The state convention, recorded where it is not what an unrecorded dataset of the benchmark
    has (so Meta-World datasets stay byte-identical to those made before the field existed)."""
    mine = STATE_CONVENTIONS[name]
    return {"state_convention": mine} if mine != STATE_CONVENTIONS_BEFORE_RECORDED[name] else {}


# What parts recorded before a field existed did: Meta-World has always used one scene per
# seed; LIBERO parts that old started in the fixed evaluation scenes. The states' conventions
# are envs/simulators.py's.
_DEMO_SCENES_BEFORE_RECORDED = {"metaworld": "seeded", "libero": "init"}


def _check_recorded(parts: Path, old: dict[str, Any], mine: dict[str, Any]) -> None:
    """Refuse to resume parts whose episodes were made otherwise than new ones would be (where
    they started, how their state is computed): the assembled dataset records one value of
    each for all of its episodes."""
    before = {"demo_scenes": _DEMO_SCENES_BEFORE_RECORDED,
              "state_convention": STATE_CONVENTIONS_BEFORE_RECORDED}
    for field, assumed in before.items():
        recorded = field in old
        theirs = old[field] if recorded else assumed.get(old["benchmark"])
        new = mine.get(field, assumed.get(mine["benchmark"]))
        if theirs != new:
            where = (f"its episodes have {field} {theirs!r}" if recorded else
                     f"its collect_config.json does not record {field} ({old['benchmark']} parts that "
                     f"old have {theirs!r})")
            raise Wam4dError(f"{parts}: cannot resume, {where} and new ones would have {new!r} (a "
                             f"dataset records one {field} for all episodes); use --overwrite to record "
                             "them all again")


def remove_outputs(cfg: CollectConfig) -> None:
    """Delete what collect wrote (``--overwrite``): the dataset and its ``.parts`` folder.

    Both must carry collect's output marker, and the leftover ``<output>.assembling``
    of an interrupted merge the marker collect writes into it (:func:`assemble`):
    everything is checked before anything is deleted, and nothing else is.
    """
    out = Path(cfg.output)
    marked = (out, out.with_name(out.name + ".parts"))
    for path in marked:
        check_removable(path, "collect")
    check_scratch(scratch_path(out), "collect", out)
    for path in marked:
        remove_output(path, "collect")
    remove_scratch(scratch_path(out), "collect", out)


def scratch_path(out: Path) -> Path:
    """Where :func:`assemble` merges the parts before the dataset is renamed to ``out``."""
    return out.with_name(out.name + ".assembling")


def assemble(cfg: CollectConfig, parts: Path, out: Path, markers: list[dict[str, Any]],
             seconds: float) -> dict[str, Any]:
    """Merge the successful parts in slot order into ``out``; write provenance last."""
    from lerobot.datasets.aggregate import aggregate_datasets

    quiet_libraries()
    kept = [m for m in markers if m["success"]]
    if not kept:
        tried = ", ".join(f"{t} ({sum(m['attempts'] for m in markers if m['task'] == t)} attempts)"
                          for t in cfg.tasks)
        raise Wam4dError(f"no demonstration succeeded: {tried}; nothing to write (check collect.horizon)")
    scratch = scratch_path(out)
    remove_scratch(scratch, "collect", out)  # an interrupted merge's, if collect marked it
    roots = [parts / f"slot_{m['slot']:06d}" / "dataset" for m in kept]
    check_video_codecs(roots, f"delete that part's folder ({parts}/slot_NNNNNN, as in the path) and "
                       "run `wam4d collect --resume` to record it again")
    claim_output(scratch, "collect", final=out)
    tmp = scratch / "dataset"  # lerobot creates it: marked once complete
    aggregate_datasets([cfg.repo_id] * len(roots), cfg.repo_id, roots=roots, aggr_root=tmp)
    rewrite_image_stats(tmp)  # lerobot 0.4.4 computes them on uint8 (std ~100x too small)
    episodes = []
    if cfg.sidecar:
        side = Sidecar.create(tmp / SIDECAR_NAME, cameras=list(cfg.cameras), image_size=cfg.image_size,
                              body_names=_body_names(parts, kept[0]))
    for i, m in enumerate(kept):
        if cfg.sidecar:
            src = parts / f"slot_{m['slot']:06d}" / SIDECAR_NAME / "episode"
            shutil.copytree(src, tmp / SIDECAR_NAME / episode_key(i))
            side.set_episode_body_names(i, _body_names(parts, m))  # scenes differ between LIBERO tasks
        episodes.append({"episode_index": i, "task": m["task"], "seed": m["seed"],
                         "attempts": m["attempts"], "length": m["length"]})
    prov = provenance(cfg, markers, episodes, seconds)
    prov["identity"] = dataset_id.summary(dataset_id.record(tmp))  # what caches are checked against
    write_json_atomic(tmp / COLLECT_PROVENANCE, prov)
    write_resolved_config(tmp, "collect", cfg)
    claim_output(tmp, "collect", final=out)
    remove_output(out, "collect")  # a dataset assembled before, from fewer parts
    os.replace(tmp, out)
    remove_scratch(scratch, "collect", out)
    return prov


def _body_names(parts: Path, marker: dict[str, Any]) -> list[str]:
    return Sidecar.open(parts / f"slot_{marker['slot']:06d}" / SIDECAR_NAME).body_names


def provenance(cfg: CollectConfig, markers: list[dict[str, Any]], episodes: list[dict[str, Any]],
               seconds: float) -> dict[str, Any]:
    """What the dataset records about itself for later stages (and the expert's success per task)."""
    bench = benchmark(cfg)
    cams, fps = bench.cameras_and_fps(cfg, [m for m in markers if m["success"]])
    demo_seeds: dict[str, list[int]] = {t: [] for t in cfg.tasks}
    tried_seeds: dict[str, list[int]] = {t: [] for t in cfg.tasks}
    failed = {t: 0 for t in cfg.tasks}
    slot_of = {s.index: s for s in plan_slots(cfg)}
    for m in markers:
        slot = slot_of[m["slot"]]
        tried_seeds[m["task"]] += [slot.seed(cfg, a) for a in range(m["attempts"])]
        failed[m["task"]] += m["attempts"] - (1 if m["success"] else 0)
        if m["success"]:
            demo_seeds[m["task"]].append(m["seed"])
    expert = {t: {"successes": len(demo_seeds[t]), "attempts": len(tried_seeds[t]),
                  "rate": round(len(demo_seeds[t]) / max(len(tried_seeds[t]), 1), 4)} for t in cfg.tasks}
    return {
        "schema": 1, "source": bench.NAME, "tasks": list(cfg.tasks),
        "instructions": {t: bench.instruction(t) for t in cfg.tasks},
        "cameras": cams, "image_size": cfg.image_size, "codec": cfg.codec, "fps": fps,
        "image_orientation": bench.ORIENTATION, "state": bench.STATE_DOC,
        "episodes": episodes, "demo_seeds": demo_seeds, "tried_seeds": tried_seeds,
        "demo_scenes": bench.DEMO_SCENES, **_state_record(bench.NAME),
        "failed_attempts": failed, "expert_success": expert,
        "unsolved_tasks": [t for t in cfg.tasks if not demo_seeds[t]],
        "sidecar": SIDECAR_NAME if cfg.sidecar else None,
        "collect_seconds": round(seconds, 1), "config": asdict(cfg), "environment": environment(),
    }


def collect(cfg: CollectConfig, *, resume: bool = False, overwrite: bool = False) -> dict[str, Any]:
    """Run stage 0; returns the dataset provenance (also written into the dataset)."""
    benchmark(cfg).check(cfg)
    out, parts = _prepare_output(cfg, resume, overwrite)
    slots = plan_slots(cfg)
    markers = {s.index: m for s in slots if (m := _read_marker(parts, s)) is not None}
    todo = [s for s in slots if s.index not in markers]
    workers = min(cfg.workers or usable_cores(), max(len(todo), 1))
    start = time.time()
    if todo:
        log.info("recording %d episodes (%d already done) with %d worker(s)", len(todo),
                 len(markers), workers)
        _run_workers(todo, cfg, parts, workers, markers)
    prov = assemble(cfg, parts, out, [markers[s.index] for s in slots], time.time() - start)
    _print_summary(out, prov)
    short = [t for t in cfg.tasks if len(prov["demo_seeds"][t]) < cfg.episodes_per_task]
    if short:
        log.warning("fewer demonstrations than asked for: %s (raise collect.max_attempts_per_episode "
                    "or collect.horizon)", ", ".join(short))
    return prov


def _run_workers(todo: list[Slot], cfg: CollectConfig, parts: Path, workers: int,
                 markers: dict[int, dict[str, Any]]) -> None:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    shares = [list(chunk) for chunk in np.array_split(np.array(todo, dtype=object), workers) if len(chunk)]
    procs = [ctx.Process(target=_worker, args=(share, cfg, str(parts), queue), daemon=True)
             for share in shares]
    for p in procs:
        p.start()
    progress = bar(total=len(todo), desc="collect", unit="ep")
    try:
        while progress.n < len(todo):
            try:
                kind, payload = queue.get(timeout=1.0)
            except Exception:  # noqa: BLE001 - queue.Empty: stop once every worker is gone
                if not any(p.is_alive() for p in procs):
                    break
                continue
            if kind == "error":
                raise Wam4dError(f"a recording worker failed ({payload}); fix the cause and re-run "
                                 "with --resume")
            markers[payload["slot"]] = payload
            progress.update(1)
            progress.set_postfix(task=payload["task"], ok=payload["success"])
    finally:
        progress.close()
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
    missing = [s.name for s in todo if s.index not in markers]
    if missing:
        raise Wam4dError(f"collect workers exited before finishing {len(missing)} episode(s) "
                         f"({missing[0]}, ...); re-run with --resume")


def _print_summary(out: Path, prov: dict[str, Any]) -> None:
    per_task: dict[str, int] = {}
    frames = 0
    for ep in prov["episodes"]:
        per_task[ep["task"]] = per_task.get(ep["task"], 0) + 1
        frames += ep["length"]
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    lines = [f"dataset: {out.resolve()}",
             f"  episodes: {len(prov['episodes'])}, frames: {frames}, fps: {prov['fps']}, "
             f"cameras: {', '.join(prov['cameras'])} at {prov['image_size']} px, codec {prov['codec']}",
             f"  size on disk: {size / 2**20:.1f} MiB, time: {prov['collect_seconds']:.0f} s"]
    for task in prov["tasks"]:
        ex = prov["expert_success"][task]
        lines.append(f"  {task:28s} {per_task.get(task, 0):4d} episodes, {prov['failed_attempts'][task]} "
                     f"failed attempts (expert success {ex['successes']}/{ex['attempts']})")
    if prov["unsolved_tasks"]:
        lines.append(f"  unsolved (no demonstration): {', '.join(prov['unsolved_tasks'])}")
    print("\n".join(lines))


def cli_collect(cfg: CollectConfig, args: Any) -> int:
    if getattr(args, "list_tasks", False):
        for name, text in benchmark(cfg).task_list():
            print(f"{name:30s} {text}")
        return 0
    collect(cfg, resume=args.resume, overwrite=args.overwrite)
    return 0
