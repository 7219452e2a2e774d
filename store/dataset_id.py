"""Dataset identity: a content hash of a LeRobot dataset, so that a cache is only used
with the dataset it was extracted from.

The identity covers every file under ``meta/`` (except wam4d's own
``meta/wam4d_*`` records), ``data/``, ``videos/``, ``images/`` and the
simulator geometry sidecar ``geometry.zarr/`` (the oracle and geometric
teachers read its depth and poses): each file's path, size and sha256 (of JSON
files: of their content with sorted keys). Records of schema 1 did not cover
the sidecar; compared with one, only the files it covered are compared
(:func:`changed_files`, :func:`uncovered`).
``digest`` = the first 20 hex digits of sha256 over the sorted ``path, size,
sha256`` lines. LeRobot datasets carry no content fingerprint of their own.

Hashing reads the whole dataset (sha256 runs at about 1 GB/s per core). A
record of every file's hash with its size and modification time
(``meta/wam4d_identity.json``, written by ``wam4d collect``, or the copy an
extracted cache keeps) lets a later check re-hash only the files whose size or
modification time changed, as ``make`` and ``rsync`` do; a re-collection
rewrites every file, so it is always re-hashed.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from wam4d.errors import Wam4dError
from wam4d.progress import get_logger
from wam4d.store.geometry import SIDECAR_NAME, episode_key

IDENTITY_FILE = Path("meta") / "wam4d_identity.json"  # in the dataset (written by collect)
CACHE_RECORD = "dataset_identity.json"  # in a feature cache: the dataset it was extracted from
COVERED = ("meta", "data", "videos", "images", SIDECAR_NAME)
SCHEMA = 2
COVERED_BY_SCHEMA = {1: ("meta", "data", "videos", "images"), 2: COVERED}
log = get_logger("wam4d.store")


def _files(root: Path) -> list[Path]:
    out = []
    for top in COVERED:
        base = root / top
        if not base.is_dir():
            continue
        for dirpath, dirnames, filenames in os.walk(base):
            dirnames.sort()
            for name in filenames:
                if top == "meta" and Path(dirpath) == base and name.startswith("wam4d_"):
                    continue
                out.append(Path(dirpath) / name)
    return sorted(out)


def _sha256(path: Path) -> str:
    """sha256 of a file; of a JSON file's canonical form (lerobot writes ``meta/stats.json``
    with its keys in set order, so two identical collections differ in key order only)."""
    if path.suffix == ".json":
        try:
            doc = json.loads(path.read_bytes())
        except ValueError:
            pass
        else:
            text = json.dumps(doc, sort_keys=True, separators=(",", ":"))
            return hashlib.sha256(text.encode()).hexdigest()
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def _known(records: list[dict[str, Any] | None]) -> dict[str, dict[str, Any]]:
    """Per-file entries of earlier identity records (the first record wins)."""
    known: dict[str, dict[str, Any]] = {}
    for rec in records:
        if isinstance(rec, dict) and rec.get("schema") in COVERED_BY_SCHEMA:
            for rel, entry in (rec.get("files") or {}).items():
                known.setdefault(rel, entry)
    return known


def compute(root: str | Path, known: list[dict[str, Any] | None] = (), *,
            rehash: bool = False) -> dict[str, Any]:
    """The identity record of the dataset at ``root``: ``digest``, ``num_files``, ``bytes`` and
    ``files`` ({path: size, mtime_ns, sha256}); files unchanged in size and modification time
    since a ``known`` record are not read again, unless ``rehash`` (every byte is read: bit rot
    keeps both)."""
    root = Path(root)
    memo = {} if rehash else _known(list(known))
    files: dict[str, dict[str, Any]] = {}
    for path in _files(root):
        rel = path.relative_to(root).as_posix()
        st = path.stat()
        old = memo.get(rel) or {}
        if old.get("size") == st.st_size and old.get("mtime_ns") == st.st_mtime_ns and old.get("sha256"):
            digest = old["sha256"]
        else:
            digest = _sha256(path)
        files[rel] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": digest}
    lines = "".join(f"{rel}\t{e['size']}\t{e['sha256']}\n" for rel, e in sorted(files.items()))
    return {"schema": SCHEMA, "digest": hashlib.sha256(lines.encode()).hexdigest()[:20],
            "root": str(root.resolve()), "num_files": len(files),
            "bytes": sum(e["size"] for e in files.values()), "files": files}


def _covers(record: dict[str, Any]) -> tuple[str, ...]:
    return COVERED_BY_SCHEMA.get(record.get("schema"), COVERED)


def changed_files(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Files added, removed or with other content between two identity records (only among
    the folders both records cover: an older record did not cover the sidecar)."""
    tops = set(_covers(old)) & set(_covers(new))
    a, b = old.get("files") or {}, new.get("files") or {}
    key = ("size", "sha256")
    return sorted(f for f in set(a) | set(b) if f.split("/", 1)[0] in tops
                  and [(a.get(f) or {}).get(k) for k in key] != [(b.get(f) or {}).get(k) for k in key])


def uncovered(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Top-level folders holding files of ``new`` that ``old`` (an older schema) never covered."""
    tops = {f.split("/", 1)[0] for f in new.get("files") or {}}
    return sorted(tops - set(_covers(old)))


def sidecar_files(record: dict[str, Any], episode: int) -> set[str]:
    """The files of ``record`` that hold the sidecar geometry of ``episode`` alone."""
    prefix = f"{SIDECAR_NAME}/{episode_key(episode)}/"
    return {f for f in record.get("files") or {} if f.startswith(prefix)}


def summary(record: dict[str, Any]) -> dict[str, Any]:
    """What collect provenance keeps of an identity record (no per-file entries)."""
    return {k: record[k] for k in ("digest", "num_files", "bytes")}


def describe(ident: dict[str, Any]) -> str:
    """``<root> (identity <digest>, <n> files, <size>)`` for error messages."""
    return (f"{ident.get('root')} (identity {ident.get('digest')}, {ident.get('num_files')} files, "
            f"{int(ident.get('bytes') or 0) / 2**20:.1f} MiB)")


def read_record(path: str | Path) -> dict[str, Any] | None:
    """An identity record written by :func:`write_record` (None when absent or unreadable)."""
    try:
        rec = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def write_record(path: str | Path, record: dict[str, Any]) -> None:
    """Write an identity record atomically (temporary file of this process, then rename)."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.partial")
    tmp.write_text(json.dumps(record, indent=1, sort_keys=True))
    os.replace(tmp, path)


def identity(root: str | Path, *extra_records: str | Path, rehash: bool = False) -> dict[str, Any]:
    """The dataset's identity record, re-using the dataset's own record and ``extra_records``
    (e.g. the one a cache keeps) for files that did not change (``rehash``: none re-used)."""
    root = Path(root)
    records = [read_record(root / IDENTITY_FILE), *(read_record(p) for p in extra_records)]
    return compute(root, records, rehash=rehash)


def silently_changed(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Files whose content differs between two records while their size and modification time
    do not: damage (bit rot, a faulty copy) that the size and mtime shortcut cannot see."""
    a, b = old.get("files") or {}, new.get("files") or {}
    return sorted(f for f in set(a) & set(b) if a[f].get("size") == b[f].get("size")
                  and a[f].get("mtime_ns") == b[f].get("mtime_ns")
                  and a[f].get("sha256") != b[f].get("sha256"))


def verify(root: str | Path, *records: str | Path) -> dict[str, Any]:
    """Re-hash every file of the dataset and refuse one whose bytes changed while its size and
    modification time stayed those of its own record or of ``records``; returns the identity."""
    root = Path(root)
    now = compute(root, rehash=True)
    for path in (root / IDENTITY_FILE, *records):
        rec = read_record(path)
        if rec is not None and (bad := silently_changed(rec, now)):
            raise Wam4dError(
                f"{root}: {len(bad)} file(s) changed content without changing size or modification "
                f"time since {path} recorded them ({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''}): "
                "bit rot or a faulty copy; restore them from a good copy or collect the dataset again")
    return now


def record(root: str | Path) -> dict[str, Any]:
    """Compute the identity of a dataset just written and keep it in ``meta/wam4d_identity.json``."""
    rec = compute(root)
    write_record(Path(root) / IDENTITY_FILE, rec)
    return rec


def check_cache_source(cache: str | Path, root: str | Path, now: dict[str, Any] | None = None) -> None:
    """Refuse the feature cache at ``cache`` when it was extracted from another dataset than the
    one at ``root`` (or from this one before it changed); ``now``: the dataset's identity, when
    already computed."""
    cache = Path(cache)
    had = read_record(cache / CACHE_RECORD)
    if had is None:
        log.warning("train.cache: %s was extracted before wam4d recorded dataset identities; it "
                    "cannot be checked against %s beyond its episode lengths (rebuild it with "
                    "`wam4d extract --overwrite` to have it checked)", cache, root)
        return
    now = now or identity(root, cache / CACHE_RECORD)
    if unchecked := uncovered(had, now):
        log.warning("train.cache: %s recorded its dataset before wam4d's identities covered %s; "
                    "those files cannot be checked against it (rebuild the cache with `wam4d "
                    "extract --overwrite` to have them checked)", cache, ", ".join(unchecked))
    changed = changed_files(had, now)
    if changed:
        raise Wam4dError(
            f"train.cache: {cache} was extracted from another dataset: {describe(had)}; "
            f"train.dataset is {describe(now)} (re-collected or changed since: "
            f"{len(changed)} file(s) differ, e.g. {', '.join(changed[:3])}); extract a cache from "
            f"this dataset (`wam4d extract --extract.dataset={root} --extract.output=...`) or point "
            "train.dataset / train.cache to a matching pair")
