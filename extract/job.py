"""The batch job ``wam4d extract``: a frozen teacher over every episode into the feature cache.

For each episode (this rank's share: ``episode % WORLD_SIZE == RANK``), the
clip policy cuts the episode's frames into clips; every clip of every camera
view is decoded with lerobot, encoded by the teacher, and the whole episode is
written through :class:`wam4d.store.cache.FeatureCache` (done marker last).
Finished episodes are skipped on ``--resume``; a failure (undecodable video,
teacher error, non-finite output) is recorded with its reason, the job goes on
with the other episodes, prints a table of failures and exits non-zero.
Everything that can be checked from metadata (dataset, camera keys, sidecar,
teacher options, an existing cache's identity) fails before any work.

Under ``torchrun`` rank 0 creates the cache, the other ranks wait for it
(gloo barrier), each rank writes its own episodes, rank 0 shows one progress
bar over all ranks (counting done markers) and prints the summary.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wam4d.code_version import code_identity
from wam4d.config import ExtractConfig, StoreConfig
from wam4d.errors import Wam4dError
from wam4d.extract import TEACHERS
from wam4d.extract.clips import read_clip
from wam4d.extract.teacher import Clip, Teacher, clip_policy, plan_clips
from wam4d.outputs import check_apart, claim_output, has_content, remove_output
from wam4d.progress import bar, get_logger
from wam4d.provenance import write_json_atomic, write_resolved_config
from wam4d.store import dataset_id, episode_locks
from wam4d.store import layout as L
from wam4d.store.cache import FeatureCache
from wam4d.store.episodes import TOLERANCE_S, DatasetSource, episode_files
from wam4d.threads import fixed_threads

log = get_logger("wam4d.extract")

PROVENANCE_SCHEMA = 1
SUMMARY_FILE = L.EXTRACT_SUMMARY  # beside the cache: <output>.extract_summary.json


@dataclass
class Failure:
    episode: int
    stage: str  # decode | teacher | write
    reason: str


@dataclass
class Summary:
    """What one run did (aggregated over ranks on rank 0)."""

    done: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)
    failed: list[Failure] = field(default_factory=list)
    frames: int = 0
    seconds: float = 0.0  # the whole run
    work_seconds: float = 0.0  # from the first episode on (start-up excluded)
    timings: dict[str, float] = field(default_factory=lambda: {"decode": 0.0, "teacher": 0.0, "write": 0.0})
    world_size: int = 1

    def merge(self, other: Summary) -> None:
        self.done += other.done
        self.skipped += other.skipped
        self.failed += other.failed
        self.frames += other.frames
        self.seconds = max(self.seconds, other.seconds)
        self.work_seconds = max(self.work_seconds, other.work_seconds)
        for k, v in other.timings.items():
            self.timings[k] = self.timings.get(k, 0.0) + v


@dataclass
class Plan:
    """Everything decided before any work: dataset, teacher, views, clips, provenance."""

    source: DatasetSource
    teacher: Teacher
    views: dict[str, dict[str, int]]
    grids: dict[str, tuple[int, int]]
    clips: list[list[np.ndarray]]  # per episode
    provenance: dict[str, Any]
    identity: dict[str, Any] = field(default_factory=dict)  # the dataset's (store/dataset_id.py)

    @property
    def lengths(self) -> list[int]:
        return [sum(len(c) for c in clips) for clips in self.clips]

    def clip(self, ep: int, view: str, ids: np.ndarray) -> Clip:
        """The decoded clip of ``ids``, with the clip times its policy gives them."""
        return read_clip(self.source, ep, view, ids, geometry=self.teacher.needs_geometry,
                         policy=self.provenance["preprocessing"]["clip_policy"])


def build_teacher(name: str, args: dict[str, Any], *, has_geometry: bool) -> Teacher:
    """The registered teacher ``name`` with ``args``, adapted to the dataset."""
    return TEACHERS.get(name).from_args(args).resolve(has_geometry=has_geometry)


def make_plan(cfg: ExtractConfig) -> Plan:
    """Check the dataset, cameras, sidecar and teacher; lay out clips and provenance."""
    try:
        source = DatasetSource(cfg.dataset, cfg.video_backend)
    except FileNotFoundError as err:
        raise Wam4dError(f"extract.dataset: {err}") from None
    cameras = source.check_cameras(cfg.cameras)
    teacher = build_teacher(cfg.teacher, cfg.teacher_args, has_geometry=source.has_geometry)
    if teacher.needs_geometry and not source.has_geometry:
        raise Wam4dError(f"teacher {cfg.teacher} needs the geometry sidecar {source.sidecar_path}, which "
                         "does not exist; collect with collect.sidecar: true or choose another teacher")
    views = {key: teacher.feature_dims() for key in cameras}
    grids = {key: teacher.grid(*source.frame_shape(key)) for key in cameras}
    lengths = source.episode_lengths
    policy = clip_policy(cfg.clip_frames, cfg.frame_stride, cfg.clip_policy)
    clips = [plan_clips(policy, n) for n in lengths]
    ident = dataset_id.identity(cfg.dataset, Path(cfg.output) / dataset_id.CACHE_RECORD)
    provenance = {
        "schema": PROVENANCE_SCHEMA,
        **code_identity("extract"),  # the code's version once bumped (wam4d/code_version.py)
        "teacher": teacher.fingerprint(),
        "preprocessing": {
            "input_size": {key: list(source.frame_shape(key)) for key in cameras},
            "normalisation": "uint8 RGB as decoded; any further preprocessing is the teacher's",
            "clip_policy": policy,
            "decoder": {"video_backend": cfg.video_backend, "tolerance_s": TOLERANCE_S},
            "threads": cfg.threads,  # of the teacher's arithmetic (wam4d/threads.py)
        },
        "dataset": {
            "root": str(Path(cfg.dataset).resolve()),
            "repo_id": source.repo_id,
            "codebase_version": source.info.get("codebase_version"),
            "num_episodes": source.num_episodes,
            "episode_lengths": lengths,
            "camera_keys": cameras,
            "fps": source.info.get("fps"),
        },
    }
    teacher.check_plan(provenance)
    return Plan(source, teacher, views, grids, clips, provenance, ident)


def match_dataset(plan: Plan, out: Path) -> bool:
    """On resume: refuse a dataset that changed where the cache's finished episodes lie.

    Files that changed since the cache recorded its dataset (store/dataset_id.py)
    may only be ones that episodes without a done marker alone refer to (a
    repaired video or sidecar geometry of a failed episode); anything else --
    another dataset, a re-collection, metadata, a finished episode's geometry --
    is refused, naming both. Returns whether the cache may record the dataset's
    identity now: not for a cache from before identities were recorded, nor
    for one whose record did not cover the sidecar (neither can be checked in
    full; resumed with a warning).
    """
    try:
        old = FeatureCache.open(out)
    except Wam4dError:
        return True  # no cache yet (or not one: prepare() says so)
    had = dataset_id.read_record(out / dataset_id.CACHE_RECORD)
    if had is None:
        log.warning("%s was extracted before wam4d recorded dataset identities: it cannot be checked "
                    "against %s (only the episode lengths are); rebuild it with --overwrite to "
                    "have it checked", out, plan.identity["root"])
        return False
    vouch = True
    if unchecked := dataset_id.uncovered(had, plan.identity):
        log.warning("%s recorded its dataset before wam4d's identities covered %s: those files "
                    "cannot be checked against it (the rest is); rebuild it with --overwrite to "
                    "have them checked", out, ", ".join(unchecked))
        vouch = False  # its record stays the older one: nothing vouches for those files now
    changed = dataset_id.changed_files(had, plan.identity)
    if not changed:
        return vouch
    files = episode_files(plan.source.root, plan.source.info)
    for ep in files:  # an episode's own sidecar geometry is its input as much as its frames
        files[ep] |= dataset_id.sidecar_files(had, ep) | dataset_id.sidecar_files(plan.identity, ep)
    referenced = set().union(*files.values())
    hit = [e for e in old.done_episodes()
           if files.get(e, set()) & set(changed) or not set(changed) <= referenced]
    if hit:
        raise Wam4dError(
            f"{out}: --resume cannot mix datasets: the cache was extracted from "
            f"{dataset_id.describe(had)}, extract.dataset is now {dataset_id.describe(plan.identity)}; "
            f"{len(changed)} file(s) differ ({', '.join(changed[:3])}{', ...' if len(changed) > 3 else ''}) "
            f"where finished episodes {hit[:8]}{' ...' if len(hit) > 8 else ''} lie; point "
            "extract.dataset to the original dataset, extract.output to another cache, or rebuild "
            "with --overwrite")
    log.info("%d changed dataset file(s) (%s) belong only to episodes not finished yet; resuming",
             len(changed), ", ".join(changed[:3]))
    return vouch


def remove_cache(out: str | Path, dataset: str | Path) -> None:
    """Delete a cache wam4d extracted (refused otherwise, :func:`wam4d.outputs.remove_output`)
    with the records it keeps beside it, so that a new cache can be built at ``out``."""
    remove_output(out, "extract", inputs=[dataset])
    for name in (L.EXTRACT_CONFIG, SUMMARY_FILE):
        L.beside(out, name).unlink(missing_ok=True)


# -- distribution -----------------------------------------------------------
def _dist() -> Any:
    """torch.distributed when running under torchrun with WORLD_SIZE > 1, else None."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return None
    import torch.distributed as dist

    if not dist.is_initialized():
        if "MASTER_ADDR" not in os.environ:
            raise Wam4dError(f"WORLD_SIZE={world} but no MASTER_ADDR: launch multi-process extraction "
                             "with `torchrun --nproc_per_node N -m wam4d.cli extract ...`")
        dist.init_process_group("gloo")
    return dist


def _close_dist() -> None:
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()


def _rank0_first(dist: Any, rank: int, fn: Callable[[], Any]) -> None:
    """Run ``fn`` on rank 0 while the others wait; an error there is raised on every rank."""
    msg: list[Any] = [None]
    error: Exception | None = None
    if rank == 0:
        try:
            fn()
        except Exception as err:  # noqa: BLE001 - raised again below, on every rank
            msg, error = [str(err)], err
    if dist is not None:
        dist.broadcast_object_list(msg, src=0)
    if error is not None:
        raise error
    if msg[0] is not None:
        raise Wam4dError(f"rank 0 could not prepare the cache: {msg[0]}")


# -- one episode --------------------------------------------------------------
def extract_episode(plan: Plan, ep: int, timings: dict[str, float]) -> tuple[dict[str, dict[str, np.ndarray]], np.ndarray, np.ndarray]:
    """Features of every view of episode ``ep``, its frame ids and clip ids (raises on failure)."""
    teacher = plan.teacher
    per_view: dict[str, dict[str, list[np.ndarray]]] = {v: {f: [] for f in d} for v, d in plan.views.items()}
    for ids in plan.clips[ep]:
        for view, dims in plan.views.items():
            t0 = time.perf_counter()
            try:
                clip = plan.clip(ep, view, ids)
            except Exception as err:
                raise _Stage("decode", err) from err
            t1 = time.perf_counter()
            timings["decode"] += t1 - t0
            try:
                out = teacher.encode(clip)
            except Exception as err:
                raise _Stage("teacher", err) from err
            timings["teacher"] += time.perf_counter() - t1
            rows, cols = plan.grids[view]
            for name, dim in dims.items():
                arr = out.get(name)
                want = (len(ids), rows * cols, dim)
                if arr is None or arr.shape != want:
                    got = "missing" if arr is None else list(arr.shape)
                    raise _Stage("teacher", ValueError(f"teacher {teacher.name} gave {name} {got} for "
                                                       f"view {view}, expected {list(want)}"))
                if not np.isfinite(arr).all():
                    raise _Stage("teacher", ValueError(
                        f"teacher {teacher.name} gave {int((~np.isfinite(arr)).sum())} non-finite "
                        f"values in {name} for view {view}, frames {ids[0]}..{ids[-1]}"))
                per_view[view][name].append(np.asarray(arr, dtype=np.float32))
    feats = {v: {f: np.concatenate(parts) for f, parts in d.items()} for v, d in per_view.items()}
    frame_ids = np.concatenate(plan.clips[ep]).astype(np.int64)
    clip_ids = np.concatenate([np.full(len(c), i, np.int32) for i, c in enumerate(plan.clips[ep])])
    return feats, frame_ids, clip_ids


def _write_one(plan: Plan, cache: FeatureCache, ep: int, summary: Summary) -> None:
    """Extract and write one episode (its claim held); a failure is recorded in ``summary``."""
    try:
        feats, frame_ids, clip_ids = extract_episode(plan, ep, summary.timings)
        t0 = time.perf_counter()
        try:
            cache.write_episode(ep, feats, frame_ids, clip_ids)
        except Exception as err:
            raise _Stage("write", err) from err
        summary.timings["write"] += time.perf_counter() - t0
        summary.done.append(ep)
        summary.frames += len(frame_ids)
    except _Stage as err:
        summary.failed.append(Failure(ep, err.stage, str(err)))
        log.warning("episode %d failed (%s): %s", ep, err.stage, err)


class _Stage(Exception):
    def __init__(self, stage: str, err: Exception):
        super().__init__(f"{type(err).__name__}: {err}" if not isinstance(err, Wam4dError) else str(err))
        self.stage = stage


# -- the job ----------------------------------------------------------------
def _prepare_output(cfg: ExtractConfig, store: StoreConfig, plan: Plan, *, resume: bool,
                    overwrite: bool, world: int) -> None:
    """Create (or reopen) the cache at ``cfg.output`` and write its records; rank 0 only."""
    out = Path(cfg.output)
    if has_content(out) and not (resume or overwrite):
        raise Wam4dError(f"{out}: output already exists; pass --resume to finish it or "
                         "--overwrite to start again")
    if overwrite and (out / episode_locks.LOCK_NAME).is_file():  # never under a live writer
        with episode_locks.all_claimed(out):
            remove_output(out, "extract", inputs=[cfg.dataset])
    elif overwrite:
        remove_output(out, "extract", inputs=[cfg.dataset])
    fresh = not has_content(out)
    records = [L.beside(out, name) for name in (L.EXTRACT_CONFIG, SUMMARY_FILE)]
    strays = [str(r) for r in records if fresh and not overwrite and r.exists()]
    if strays:  # another cache's records (or a user's files): not this command's to replace
        raise Wam4dError(f"{out}: {', '.join(strays)} already exist(s) beside a new cache and "
                         "would be replaced; move them away, or pass --overwrite if they are "
                         "the records of an earlier cache at this path")
    FeatureCache.create(out, provenance=plan.provenance, views=plan.views, grids=plan.grids,
                        episode_lengths=plan.lengths, dtype=store.dtype, chunk_mib=store.chunk_mib,
                        fsync=store.fsync)
    if fresh:
        claim_output(out, "extract")
    if overwrite:  # the summary of the cache just removed (an output of ours, checked above)
        L.beside(out, SUMMARY_FILE).unlink(missing_ok=True)
    write_resolved_config(out, "extract", cfg, extra={"provenance": plan.provenance,
                                                     "world_size": world},
                          path=L.beside(out, L.EXTRACT_CONFIG))
    for name in (L.EXTRACT_CONFIG, SUMMARY_FILE):  # where caches written before kept them
        (out / name).unlink(missing_ok=True)


def _work_through(plan: Plan, cache: FeatureCache, out: Path, todo: set[int], summary: Summary,
                  progress: Any) -> None:
    """Extract this rank's missing episodes, each under its claim; one held elsewhere comes last."""
    queue = [(ep, False) for ep in sorted(todo)]
    while queue:
        ep, wait = queue.pop(0)
        with episode_locks.claimed(out, ep, wait=wait) as got:
            if not got:  # another process is writing it: come back to it (and wait) at the end
                queue.append((ep, True))
                continue
            if cache.is_done(ep):  # finished by another process meanwhile
                summary.skipped.append(ep)
            else:
                _write_one(plan, cache, ep, summary)
        progress.n = len(cache.done_episodes())
        progress.set_postfix(failed=len(summary.failed), refresh=False)
        progress.refresh()


def _gather(dist: Any, rank: int, world: int, cache: FeatureCache, progress: Any,
            summary: Summary) -> Summary:
    """Wait for every rank (rank 0's bar follows them) and merge their summaries, sorted."""
    if dist is not None:  # rank 0's bar follows the other ranks until all are through
        waiting = dist.barrier(async_op=True)
        while rank == 0 and not waiting.is_completed():
            progress.n = len(cache.done_episodes())
            progress.refresh()
            time.sleep(0.5)
        waiting.wait()
    progress.n = len(cache.done_episodes())
    progress.close()
    if dist is not None:
        parts: list[Any] = [None] * world
        dist.all_gather_object(parts, summary)
        summary = Summary(world_size=world)
        for part in parts:
            summary.merge(part)
    summary.done.sort()
    summary.skipped.sort()
    summary.failed.sort(key=lambda f: f.episode)
    return summary


def extract(cfg: ExtractConfig, *, store: StoreConfig | None = None, resume: bool = False,
            overwrite: bool = False) -> Summary:
    """Run (or resume) the extraction; returns the summary over all ranks."""
    store = store or StoreConfig()
    weights = cfg.teacher_args.get("weights")
    check_apart(cfg.output, "extract.output", {"extract.dataset": cfg.dataset, **(
        {"extract.teacher_args.weights": weights} if isinstance(weights, str) else {})})
    start = time.perf_counter()
    dist = _dist()
    rank = int(os.environ.get("RANK", "0"))
    world = int(os.environ.get("WORLD_SIZE", "1"))
    plan = make_plan(cfg)
    out = Path(cfg.output)
    record = match_dataset(plan, out) if resume else True
    _rank0_first(dist, rank, lambda: _prepare_output(cfg, store, plan, resume=resume,
                                                     overwrite=overwrite, world=world))
    if rank == 0 and record:  # what `wam4d train` checks its dataset against
        dataset_id.write_record(out / dataset_id.CACHE_RECORD, plan.identity)
    cache = FeatureCache.open(out, expect_provenance=plan.provenance, fsync=store.fsync)
    mine = [e for e in range(cache.num_episodes) if e % world == rank]
    todo = set(cache.missing_episodes(rank, world))
    summary = Summary(skipped=[e for e in mine if e not in todo], world_size=world)
    progress = bar(total=cache.num_episodes, desc=f"extract {plan.teacher.name}", unit="ep",
                   initial=len(cache.done_episodes()))
    work_start = time.perf_counter()
    with fixed_threads(cfg.threads):  # the cache's numbers must not depend on the process's threads
        _work_through(plan, cache, out, todo, summary, progress)
    summary.work_seconds = time.perf_counter() - work_start
    summary.seconds = time.perf_counter() - start
    summary = _gather(dist, rank, world, cache, progress, summary)
    if rank == 0:
        write_json_atomic(L.beside(out, SUMMARY_FILE), asdict(summary))
    return summary


def report(summary: Summary, out: str | Path) -> str:
    """Human-readable summary with the failure table."""
    t = summary.timings
    busy = sum(t.values()) or 1.0
    lines = [f"extract: {len(summary.done)} episodes written, {len(summary.skipped)} already done, "
             f"{len(summary.failed)} failed; {summary.frames} frames in {summary.work_seconds:.1f} s "
             f"({summary.frames / max(summary.work_seconds, 1e-9):.1f} frames/s, "
             f"{summary.world_size} rank(s)); {summary.seconds:.1f} s with start-up",
             "  time share: " + ", ".join(f"{k} {100 * v / busy:.0f}%" for k, v in t.items()),
             f"  cache: {Path(out).resolve()}"]
    if summary.failed:
        lines.append("failed episodes:")
        lines.append(f"  {'episode':>7}  {'stage':<8} reason")
        lines += [f"  {f.episode:>7}  {f.stage:<8} {f.reason}" for f in summary.failed]
        lines.append("fix the cause and re-run with --resume (finished episodes are kept)")
    return "\n".join(lines)


def list_teachers() -> str:
    lines = []
    for name in TEACHERS.names():
        try:
            doc = (TEACHERS.get(name).__doc__ or "").strip().splitlines()[0]
        except Exception as err:  # noqa: BLE001 - an unimportable teacher is listed with the reason
            doc = f"(unavailable: {type(err).__name__}: {err})"
        lines.append(f"{name:16s} {doc}")
    return "\n".join(lines)


def cli_extract(section: ExtractConfig, store: StoreConfig, args: argparse.Namespace) -> int:
    """Handler of ``wam4d extract``; ``store`` sets the cache layout."""
    if getattr(args, "list_teachers", False):
        print(list_teachers())
        return 0
    try:
        summary = extract(section, store=store, resume=bool(getattr(args, "resume", False)),
                          overwrite=bool(getattr(args, "overwrite", False)))
    finally:
        _close_dist()
    if int(os.environ.get("RANK", "0")) == 0:
        print(report(summary, section.output))
    return 1 if summary.failed else 0
