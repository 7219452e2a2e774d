"""Rollouts shared out over ranks: torchrun's ``RANK`` / ``WORLD_SIZE``, or ``eval.shard`` 'R/N'.

Assignment: every rank builds the run's whole job list (each condition x seed x task, in
plan order, recorded or not), the same whatever has run; job i belongs to rank
``i % world`` (LIBERO: whole (condition, task) groups round-robin, so that a rank builds
each scene once, where there are at least as many groups as ranks). A rank runs its jobs
that no record holds yet. An episode is a function of its seed, so outcomes do not depend
on the world size.

Files: rank r appends its records to ``<run>/shards/rank<r>/<condition>/episodes.jsonl``
under its own writer lock (``shards/rank<r>``) beside its fingerprint (``run.json``);
its videos go to their final paths in the run folder (one file per episode, written
through a rename). The run folder has one owner: an unsharded run, or rank 0 under
torchrun. The owner checks every shard's fingerprint against its own (a shard that ran
another config is an error), folds the shards' records into the run's files (atomic
rewrite, never a key twice) and deletes the shard folders: at its start (what an
interrupted run left, whatever its world size) and, under torchrun, once every rank has
written its ``done.json`` for this round (file-based waiting: no collective timeout
however long a share takes; torchrun stops the whole group when a rank fails).
"""

from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wam4d import writer_lock
from wam4d.errors import Wam4dError
from wam4d.provenance import write_json_atomic

SHARDS = "shards"
RECORD_FILES = ("episodes.jsonl", "videos.jsonl")
DONE = "done.json"
POLL_S = 0.5


class ShardDone(Exception):  # noqa: N818 - an outcome, not an error
    """This process ran its share; the run's owner (rank 0, or an unsharded run) merges it."""


@dataclass(frozen=True)
class Shard:
    """This process's share: rank ``rank`` of ``world``; ``launcher``: 'torchrun', 'explicit' or ''."""

    rank: int = 0
    world: int = 1
    launcher: str = ""

    @property
    def owner(self) -> bool:
        """Whether this process owns the run folder (merges, replays videos, summarises)."""
        return self.world == 1 or (self.launcher == "torchrun" and self.rank == 0)


def current(spec: str = "") -> Shard:
    """The share of this process: ``spec`` ('R/N', ``eval.shard``), else torchrun's environment."""
    if spec:
        try:
            rank, world = (int(x) for x in spec.split("/"))
        except ValueError:
            raise Wam4dError(f"eval.shard={spec!r}: expected RANK/WORLD, e.g. 0/4") from None
        if not 0 <= rank < world:
            raise Wam4dError(f"eval.shard={spec!r}: need 0 <= RANK < WORLD")
        return Shard(rank, world, "explicit" if world > 1 else "")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return Shard(int(os.environ.get("RANK", "0")), world, "torchrun" if world > 1 else "")


def local_workers(workers: int, shard: Shard) -> int:
    """``eval.workers`` of one rank: 0 = this node's cores shared among its torchrun ranks."""
    if workers or shard.launcher != "torchrun":
        return workers
    from wam4d.threads import usable_cores

    return max(1, usable_cores() // int(os.environ.get("LOCAL_WORLD_SIZE", "1")))


# -- the process group (torchrun) -------------------------------------------------
def group() -> Any:
    """torch.distributed with a gloo group (made once), under torchrun with WORLD_SIZE > 1."""
    import torch.distributed as dist

    if not dist.is_initialized():
        if "MASTER_ADDR" not in os.environ:
            raise Wam4dError("WORLD_SIZE > 1 but no MASTER_ADDR: launch sharded evaluation with "
                             "`torchrun --nproc_per_node N -m wam4d.cli eval ...`, or give each "
                             "process its share with --eval.shard=RANK/WORLD")
        dist.init_process_group("gloo")
        import atexit

        atexit.register(lambda: dist.is_initialized() and dist.destroy_process_group())
    return dist


def owner_first(shard: Shard, fn: Any) -> Any:
    """Rank 0 runs ``fn`` while the others wait; its result (or its error) reaches every rank."""
    dist = group()
    msg: list[Any] = [None, None]
    error: Exception | None = None
    if shard.rank == 0:
        try:
            msg[0] = fn()
        except Exception as err:  # noqa: BLE001 - raised again below, on every rank
            msg[1], error = str(err), err
    dist.broadcast_object_list(msg, src=0)
    if error is not None:
        raise error
    if msg[1] is not None:
        raise Wam4dError(f"rank 0 could not open the evaluation: {msg[1]}")
    return msg[0]


# -- assignment -------------------------------------------------------------------
def assign(keys: list[tuple[str, str, int]], world: int, benchmark: str = "metaworld") -> list[int]:
    """The rank of each job (condition, task, episode) of a run's whole plan, in plan order."""
    if benchmark == "libero":
        groups = list(dict.fromkeys(k[:2] for k in keys))
        if len(groups) >= world:
            where = {g: i % world for i, g in enumerate(groups)}
            return [where[k[:2]] for k in keys]
    return [i % world for i in range(len(keys))]


# -- shard folders and records ----------------------------------------------------
def shard_root(out: Path, rank: int) -> Path:
    return Path(out) / SHARDS / f"rank{rank}"


def shard_roots(out: Path) -> list[Path]:
    """Every shard folder of a run, by rank."""
    root = Path(out) / SHARDS
    found = [p for p in root.glob("rank*") if p.is_dir() and p.name[4:].isdigit()] if root.is_dir() else []
    return sorted(found, key=lambda p: int(p.name[4:]))


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The records of a JSON-lines file (torn lines are ignored; none if it is missing)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def recorded(out: Path, condition: str, name: str = "episodes.jsonl") -> list[dict[str, Any]]:
    """A condition's records in the run folder and in every shard folder, each key once."""
    seen, recs = set(), []
    for folder in [Path(out), *shard_roots(out)]:
        for rec in read_jsonl(folder / condition / name):
            key = (rec.get("task"), rec.get("episode"))
            if key not in seen:
                seen.add(key)
                recs.append(rec)
    return recs


def fingerprint_diff(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """What differs between two run fingerprints (``run.json``): keys in both, and conditions
    of the same name (a run may add conditions)."""
    diff = [k for k in new if k in old and old[k] != new[k] and k != "conditions"]
    old_conds = {c["name"]: c for c in old.get("conditions", [])}
    return diff + [f"condition {c['name']}" for c in new.get("conditions", [])
                   if c["name"] in old_conds and old_conds[c["name"]] != c]


def check_shards(out: Path, fp: dict[str, Any]) -> None:
    """Refuse shard folders whose fingerprint differs from ``fp`` (they ran another config)."""
    for root in shard_roots(out):
        path = root / "run.json"
        if not path.exists():
            continue
        theirs = json.loads(path.read_text())
        if diff := fingerprint_diff(theirs, fp):
            key = diff[0].split()[-1]
            raise Wam4dError(
                f"{root}: this shard ran with another config: {diff[0]} is "
                f"{_value(theirs, key)!r} there and {_value(fp, key)!r} here (differs: "
                f"{', '.join(diff)}); every shard of a run must share its config: rerun it with the "
                "same options, or delete that shard folder to drop its episodes")


def _value(fp: dict[str, Any], key: str) -> Any:
    if key in fp:
        return fp[key]
    return next((c for c in fp.get("conditions", []) if c["name"] == key), "?")


def idle(out: Path) -> None:
    """Raise when a shard of the run is being written (its writer lock is held elsewhere)."""
    for root in shard_roots(out):
        writer_lock.hold(root, "eval shard")
        writer_lock.release(root)


def merge(out: Path, conditions: list[str]) -> int:
    """The owner folds every shard's records into the run's files (each key once; a record
    already in the run's file wins) and deletes the shard folders; returns records added."""
    roots = shard_roots(out)
    if not roots:
        return 0
    for root in roots:  # no shard is being written while they are folded in
        writer_lock.hold(root, "eval shard")
    # conditions of the shards that this run does not name are kept too, as an unsharded run keeps them
    conditions = list(dict.fromkeys([*conditions, *(p.name for r in roots for p in r.iterdir() if p.is_dir())]))
    added = 0
    try:
        for cond in conditions:
            for name in RECORD_FILES:
                path = Path(out) / cond / name
                mine = read_jsonl(path)
                keys = {(r["task"], r["episode"]) for r in mine}
                new = [r for r in recorded(out, cond, name) if (r["task"], r["episode"]) not in keys]
                if new or (path.exists() and len(mine) != len(path.read_text().splitlines())):
                    new.sort(key=lambda r: (r["episode"], r["task"]))
                    _write_lines(path, mine + new)
                    added += len(new)
    finally:
        for root in roots:
            writer_lock.release(root)
    for root in roots:  # provenance: which shards the run's records came from
        try:
            doc = json.loads((root / DONE).read_text())
        except (OSError, ValueError):
            doc = {"rank": int(root.name[4:]), "finished": False}
        with open(Path(out) / "merged_shards.jsonl", "a") as fh:
            fh.write(json.dumps({**doc, "merged": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}) + "\n")
        _remove_shard(root, conditions)
    if (Path(out) / SHARDS).is_dir() and not any((Path(out) / SHARDS).iterdir()):
        (Path(out) / SHARDS).rmdir()
    return added


def _write_lines(path: Path, recs: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "w") as fh:
        fh.writelines(json.dumps(r) + "\n" for r in recs)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _remove_shard(root: Path, conditions: list[str]) -> None:
    """Delete what a shard wrote (its records, fingerprint, done mark, lock); anything else stays."""
    for cond in conditions:
        for name in RECORD_FILES:
            (root / cond / name).unlink(missing_ok=True)
        if (root / cond).is_dir() and not any((root / cond).iterdir()):
            (root / cond).rmdir()
    for name in ("run.json", DONE, writer_lock.LOCK_NAME):
        (root / name).unlink(missing_ok=True)
    if any(root.iterdir()):
        raise Wam4dError(f"{root}: left in place, it holds files no shard writes "
                         f"({', '.join(sorted(p.name for p in root.iterdir()))}); move them away")
    root.rmdir()


# -- a rank's share ---------------------------------------------------------------
def open_share(out: Path, shard: Shard, fp: dict[str, Any]) -> Path:
    """Lock and mark this rank's shard folder (its fingerprint, no done mark yet)."""
    root = shard_root(out, shard.rank)
    writer_lock.hold(root, f"eval shard {shard.rank}/{shard.world}")
    (root / DONE).unlink(missing_ok=True)
    write_json_atomic(root / "run.json", fp)
    return root


def close_share(out: Path, shard: Shard, round_id: str, episodes: int) -> None:
    """Release this rank's shard folder, then say it is finished for round ``round_id``."""
    root = shard_root(out, shard.rank)
    writer_lock.release(root)
    write_json_atomic(root / DONE, {"round": round_id, "rank": shard.rank, "world": shard.world,
                                    "launcher": shard.launcher, "episodes": episodes,
                                    "host": socket.gethostname(), "pid": os.getpid()})


def wait_for_ranks(out: Path, shard: Shard, round_id: str) -> None:
    """Rank 0 waits until every rank has marked its share of round ``round_id`` done."""
    while True:
        missing = []
        for r in range(shard.world):
            try:
                done = json.loads((shard_root(out, r) / DONE).read_text())
            except (OSError, ValueError):
                done = {}
            if done.get("round") != round_id:
                missing.append(r)
        if not missing:
            return
        time.sleep(POLL_S)
