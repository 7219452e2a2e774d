"""The batch job `wam4d extract`: caches, resume, torchrun ranks, failures, viz."""

import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from fixtures_extract import TINY_CLIP_FRAMES, tiny_extract_config
from threadpoolctl import threadpool_limits

from wam4d.cli.commands import main
from wam4d.errors import Wam4dError
from wam4d.extract.clips import build_clip, clip_of_frame
from wam4d.extract.geometric import GeometricTeacher
from wam4d.extract.job import SUMMARY_FILE, extract
from wam4d.extract.random_teacher import RandomTeacher
from wam4d.extract.teacher import split_clips
from wam4d.store import episode_locks
from wam4d.store.cache import FeatureCache
from wam4d.store.layout import record_path
from wam4d.store.verify import stray_partials, verify_cache
from wam4d.threads import thread_counts

VIEW = "observation.images.corner3"
ROOT = Path(__file__).resolve().parents[1]
RANDOM = ("--extract.teacher=random", '--extract.teacher_args={"patch": 16, "dim": 16}')  # train_cache


def _env() -> dict[str, str]:
    return {**os.environ, "WAM4D_QUIET": "1", "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}


def _args(dataset: Path, out: Path, *extra: str) -> list[str]:
    return ["extract", f"--extract.dataset={dataset}", f"--extract.output={out}",
            f"--extract.clip_frames={TINY_CLIP_FRAMES}", "--store.fsync=false", *extra]


def assert_same_cache(a: Path, b: Path) -> None:
    ca, cb = FeatureCache.open(a), FeatureCache.open(b)
    assert ca.fingerprint == cb.fingerprint
    assert ca.done_episodes() == cb.done_episodes() == list(range(ca.num_episodes))
    for ep in range(ca.num_episodes):
        ids = ca.frame_ids(ep)
        np.testing.assert_array_equal(ids, cb.frame_ids(ep))
        np.testing.assert_array_equal(ca.clip_ids(ep), cb.clip_ids(ep))
        for feature in ca.features(VIEW):
            np.testing.assert_array_equal(ca.read(VIEW, feature, ep, ids), cb.read(VIEW, feature, ep, ids))


def test_tiny_cache_verifies_and_holds_the_clip_policy(tiny_cache, tiny_dataset):
    cache = FeatureCache.open(tiny_cache)
    assert verify_cache(cache).passed
    assert cache.views == [VIEW] and cache.features(VIEW) == {"trajectory": 56}
    assert cache.grid(VIEW) == (8, 8) and cache.num_episodes == 4
    prov = cache.provenance
    assert prov["teacher"]["name"] == "geometric" and prov["teacher"]["depth_source"] == "sidecar"
    assert prov["preprocessing"]["clip_policy"] == {"kind": "balanced_disjoint",
                                                    "clip_frames": TINY_CLIP_FRAMES, "frame_stride": 1}
    lengths = prov["dataset"]["episode_lengths"]
    assert [cache.episode_length(e) for e in range(4)] == lengths and min(lengths) >= 30
    for ep, n in enumerate(lengths):
        clips = split_clips(n, TINY_CLIP_FRAMES)
        np.testing.assert_array_equal(cache.frame_ids(ep), np.arange(n))
        np.testing.assert_array_equal(cache.clip_ids(ep), np.concatenate(
            [np.full(len(c), i) for i, c in enumerate(clips)]))
    config = tiny_cache.with_name(tiny_cache.name + ".extract_config.yaml").read_text()
    assert "teacher: geometric" in config and "provenance:" in config
    summary = json.loads(tiny_cache.with_name(tiny_cache.name + "." + SUMMARY_FILE).read_text())
    assert summary["done"] == [0, 1, 2, 3] and summary["failed"] == []
    assert not (tiny_cache / SUMMARY_FILE).exists() and not (tiny_cache / "extract_config.yaml").exists()


def test_clip_of_a_frame_rebuilds_the_cached_features(tiny_cache, tiny_dataset):
    """What the trainer's online mode does: find a frame's clip, decode it, encode it."""
    cache = FeatureCache.open(tiny_cache)
    ep, frame = 2, 40
    index, ids = clip_of_frame(cache.provenance["preprocessing"]["clip_policy"], cache.episode_length(ep),
                               frame)
    assert index == cache.clip_ids(ep)[frame] and frame in ids
    teacher = GeometricTeacher.from_args(cache.provenance["teacher"]["args"])
    assert teacher.fingerprint() == cache.provenance["teacher"]
    online = teacher.encode(build_clip(tiny_dataset, ep, VIEW, ids))["trajectory"]
    cached = cache.read(VIEW, "trajectory", ep, ids)
    np.testing.assert_allclose(cached, online, rtol=2e-3, atol=2e-3)  # float16 storage
    with pytest.raises(KeyError, match="frame 99 is not in any clip"):
        clip_of_frame(cache.provenance["preprocessing"]["clip_policy"], 62, 99)


def test_oracle_cache_agrees_with_the_geometric_cache(tiny_oracle_cache, tiny_cache):
    oracle, geo = FeatureCache.open(tiny_oracle_cache), FeatureCache.open(tiny_cache)
    assert verify_cache(oracle).passed and oracle.provenance["teacher"]["name"] == "oracle"
    assert oracle.fingerprint != geo.fingerprint
    ids = oracle.frame_ids(3)
    a, b = oracle.read(VIEW, "trajectory", 3, ids), geo.read(VIEW, "trajectory", 3, ids)
    assert a.shape == b.shape == (len(ids), 64, 56)
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.95


def test_missing_camera_key_fails_before_any_work(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "cache"
    rc = main(_args(tiny_dataset, out, "--extract.cameras=[observation.images.wrist]"))
    assert rc == 2 and not out.exists()
    err = capsys.readouterr().err
    assert "observation.images.wrist not in the dataset" in err and VIEW in err


def test_existing_cache_resume_and_mismatch(tiny_cache, tiny_dataset, tmp_path, capsys):
    out = tmp_path / "cache"
    shutil.copytree(tiny_cache, out)
    # a cache written before the records moved beside it kept them inside: they still read
    (out / SUMMARY_FILE).write_text(json.dumps({"done": [0, 1, 2, 3], "frames": 7}))
    (out / "extract_config.yaml").write_text("stage: extract\n")
    assert record_path(out, SUMMARY_FILE) == out / SUMMARY_FILE
    assert json.loads(record_path(out, SUMMARY_FILE).read_text())["frames"] == 7
    assert main(_args(tiny_dataset, out)) == 2
    assert "already exists; pass --resume" in capsys.readouterr().err
    summary = extract(tiny_extract_config(tiny_dataset, out), resume=True)
    assert summary.done == [] and summary.skipped == [0, 1, 2, 3] and not summary.failed
    # ... and move out on the next resume
    assert not (out / SUMMARY_FILE).exists() and not (out / "extract_config.yaml").exists()
    assert record_path(out, SUMMARY_FILE) == tmp_path / f"cache.{SUMMARY_FILE}"
    assert json.loads(record_path(out, SUMMARY_FILE).read_text())["skipped"] == [0, 1, 2, 3]
    assert "teacher: geometric" in (tmp_path / "cache.extract_config.yaml").read_text()
    rc = main(_args(tiny_dataset, out, "--resume", '--extract.teacher_args={"freqs": [2.0]}'))
    assert rc == 2 and "teacher.args.freqs" in capsys.readouterr().err


def test_two_ranks_write_the_same_cache_as_one(tiny_oracle_cache, tiny_dataset, tmp_path):
    out = tmp_path / "cache"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "wam4d.cli", *_args(tiny_dataset, out, "--extract.teacher=oracle")]
    res = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "4 episodes written" in res.stdout and "2 rank(s)" in res.stdout
    summary = json.loads(record_path(out, SUMMARY_FILE).read_text())
    assert summary["world_size"] == 2 and summary["done"] == [0, 1, 2, 3]
    assert_same_cache(out, tiny_oracle_cache)


def test_killed_run_resumed_equals_uninterrupted(tiny_oracle_cache, tiny_dataset, tmp_path):
    out = tmp_path / "cache"
    args = _args(tiny_dataset, out, "--extract.teacher=oracle")
    proc = subprocess.Popen([sys.executable, "-m", "wam4d.cli", *args], cwd=ROOT,
                            env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    try:
        while not list(out.glob("done/episode_*/zarr.json")):
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.time() < deadline
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    killed = FeatureCache.open(out)
    assert 1 <= len(killed.done_episodes()) < 4  # interrupted mid-run
    summary = extract(tiny_extract_config(tiny_dataset, out, teacher="oracle"), resume=True)
    assert summary.skipped and not summary.failed
    assert sorted(summary.done + summary.skipped) == [0, 1, 2, 3]
    assert_same_cache(out, tiny_oracle_cache)


def test_two_concurrent_resumes_write_every_episode_once(train_cache, tiny_dataset, tmp_path):
    """Two `extract --resume` on one cache: each episode is claimed by one of them; the other
    takes other episodes and waits for a claimed one only when nothing else is left."""
    out = tmp_path / "cache"
    shutil.copytree(train_cache, out)
    for ep in range(4):
        FeatureCache.open(out).drop_marker(ep)
    assert episode_locks.acquire(out, 0)  # held here until both have done what they can without it
    cmd = [sys.executable, "-m", "wam4d.cli", *_args(tiny_dataset, out, *RANDOM, "--resume")]
    # one BLAS thread each, as `wam4d run` gives its extraction ranks: two processes with a
    # thread pool per core each oversubscribe the machine (OpenBLAS workers spin-wait)
    env = {**_env(), "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    try:
        deadline = time.time() + 240
        while FeatureCache.open(out).done_episodes() != [1, 2, 3]:
            assert all(p.poll() is None for p in procs), [p.stderr.read()[-2000:] for p in procs]
            assert time.time() < deadline
            time.sleep(0.1)
    finally:
        episode_locks.release(out, 0)
    results = [p.communicate(timeout=240) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [err[-2000:] for _, err in results]
    written = [int(re.search(r"extract: (\d+) episodes written", o).group(1)) for o, _ in results]
    assert sum(written) == 4, [o for o, _ in results]
    assert stray_partials(FeatureCache.open(out)) == [] and verify_cache(FeatureCache.open(out)).passed
    assert_same_cache(out, train_cache)


def test_cache_bits_do_not_depend_on_the_thread_count(train_cache, tiny_dataset, tmp_path):
    """The promise of store/README.md: on one machine a cache is the same bit for bit whatever
    OMP_NUM_THREADS the job had. The random teacher's float32 product is split over BLAS threads,
    which on some CPUs (AMD EPYC) rounds differently with their number; ``train_cache`` was
    built inside pytest with the default thread pools."""
    for n in ("1", "2"):
        out = tmp_path / f"omp{n}"
        res = subprocess.run([sys.executable, "-m", "wam4d.cli", *_args(tiny_dataset, out, *RANDOM)],
                             cwd=ROOT, env={**_env(), "OMP_NUM_THREADS": n}, capture_output=True,
                             text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        assert FeatureCache.open(out).provenance["preprocessing"]["threads"] == 1
        assert_same_cache(out, train_cache)


def test_the_teacher_computes_on_extract_threads_in_every_pool(tiny_dataset, tmp_path, monkeypatch,
                                                                capsys):
    """Inside the job every pool (torch, BLAS, OpenMP, OpenCV) runs extract.threads threads, even
    where the process has more; afterwards the process's own counts are back. A resume with
    another count is refused, naming the recorded one."""
    seen: list[dict] = []
    encode = RandomTeacher.encode

    def observed(self, clip):
        seen.append(thread_counts())
        return encode(self, clip)

    monkeypatch.setattr(RandomTeacher, "encode", observed)
    out = tmp_path / "cache"
    torch_threads = torch.get_num_threads()
    try:
        with threadpool_limits(limits=2):
            torch.set_num_threads(2)
            before = thread_counts()
            assert before["torch"] == 2 and max(n for *_, n in before["native"]) == 2
            assert main(_args(tiny_dataset, out, *RANDOM)) == 0
            assert thread_counts() == before
    finally:
        torch.set_num_threads(torch_threads)
    assert len(seen) >= 4
    assert all(c["torch"] == 1 and c["opencv"] == 1 and {n for *_, n in c["native"]} == {1} for c in seen)
    assert FeatureCache.open(out).provenance["preprocessing"]["threads"] == 1
    FeatureCache.open(out).drop_marker(3)
    capsys.readouterr()
    assert main(_args(tiny_dataset, out, *RANDOM, "--extract.threads=2", "--resume")) == 2
    err = capsys.readouterr().err
    assert "preprocessing.threads: cache has 1, expected 2" in err
    seen.clear()
    assert main(_args(tiny_dataset, tmp_path / "two", *RANDOM, "--extract.threads=2")) == 0
    assert {c["torch"] for c in seen} == {2}
    assert FeatureCache.open(tmp_path / "two").provenance["preprocessing"]["threads"] == 2


def test_overwrite_refuses_a_cache_another_process_is_writing(train_cache, tiny_dataset, tmp_path, capsys):
    """--overwrite deleted and rebuilt a cache while another process held an episode's claim;
    now it names the episode and the process, and deletes nothing until the writer is gone."""
    out = tmp_path / "cache"
    assert main(_args(tiny_dataset, out, *RANDOM)) == 0
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from wam4d.store import episode_locks; "
         f"assert episode_locks.acquire({str(out)!r}, 3); print('held', flush=True); time.sleep(120)"],
        cwd=ROOT, env=_env(), stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert episode_locks.holders(out) == {3: holder.pid}
        before = sorted(p.relative_to(out) for p in out.rglob("*"))
        assert main(_args(tiny_dataset, out, *RANDOM, "--overwrite")) == 2
        err = capsys.readouterr().err
        assert f"another process is writing this cache: episode 3 (process {holder.pid})" in err
        assert sorted(p.relative_to(out) for p in out.rglob("*")) == before  # nothing deleted
    finally:
        holder.kill()
        holder.wait()
    assert episode_locks.holders(out) == {}
    assert main(_args(tiny_dataset, out, *RANDOM, "--overwrite")) == 0
    assert_same_cache(out, train_cache)
    assert episode_locks.acquire(out, 3) and episode_locks.holders(out) == {}  # the new cache's lock file
    episode_locks.release(out, 3)


def test_resume_refuses_another_dataset_and_warns_on_a_cache_without_identity(
        train_cache, tiny_dataset, recollected_dataset, tmp_path, capsys, caplog):
    out = tmp_path / "cache"
    shutil.copytree(train_cache, out)
    recorded = json.loads((out / "dataset_identity.json").read_text())
    assert recorded["digest"] == json.loads((tiny_dataset / "meta/wam4d_identity.json").read_text())["digest"]
    assert main(_args(recollected_dataset, out, *RANDOM, "--resume")) == 2
    err = capsys.readouterr().err
    assert "--resume cannot mix datasets" in err and recorded["digest"] in err
    assert str(tiny_dataset.resolve()) in err and str(recollected_dataset.resolve()) in err
    assert FeatureCache.open(out).done_episodes() == [0, 1, 2, 3]  # nothing touched
    (out / "dataset_identity.json").unlink()  # as caches were before identities were recorded
    logging.getLogger("wam4d").addHandler(caplog.handler)
    try:
        assert main(_args(tiny_dataset, out, *RANDOM, "--resume")) == 0
    finally:
        logging.getLogger("wam4d").removeHandler(caplog.handler)
    assert "extracted before wam4d recorded dataset identities" in caplog.text
    assert "0 episodes written, 4 already done" in capsys.readouterr().out
    assert not (out / "dataset_identity.json").exists()  # still unknown: not vouched for now


def test_the_geometry_sidecar_is_part_of_the_dataset_identity(tiny_dataset, tmp_path, capsys, caplog):
    """A finished episode's depth changed under the cache: --resume and training refuse it
    (they used to re-extract the unfinished episode from the new geometry and keep the others
    from the old); a change to an unfinished episode's own geometry alone is a repair, as a
    repaired video is. A record from before the sidecar was covered is checked on the rest."""
    import zarr

    from wam4d.store import dataset_id

    data, out = tmp_path / "dataset", tmp_path / "cache"
    shutil.copytree(tiny_dataset, data)
    assert main(_args(data, out)) == 0  # the geometric teacher reads the sidecar's depth
    record = json.loads((out / dataset_id.CACHE_RECORD).read_text())
    assert record["schema"] == 2 and dataset_id.sidecar_files(record, 1)
    args = _args(data, out, "--resume")

    def change_depth(ep: int) -> None:
        depth = zarr.open_array(str(data / f"geometry.zarr/episode_{ep:06d}/corner3/depth"), mode="r+")
        depth[0] = depth[0] * 1.01

    FeatureCache.open(out).drop_marker(0)
    change_depth(1)  # finished episode 1's geometry
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "--resume cannot mix datasets" in err and "geometry.zarr/episode_000001/" in err
    assert "finished episodes [1]" in err and FeatureCache.open(out).done_episodes() == [1, 2, 3]
    with pytest.raises(Wam4dError, match="was extracted from another dataset.*geometry.zarr/episode_000001"):
        dataset_id.check_cache_source(out, str(data))

    shutil.rmtree(data)
    shutil.copytree(tiny_dataset, data)
    change_depth(0)  # the unfinished episode's own geometry: re-extracted from the new one
    assert main(args) == 0 and FeatureCache.open(out).done_episodes() == [0, 1, 2, 3]
    assert "1 episodes written, 3 already done" in capsys.readouterr().out
    dataset_id.check_cache_source(out, str(data))  # the cache now records it

    old = {**record, "schema": 1, "files": {f: e for f, e in record["files"].items()
                                            if not f.startswith("geometry.zarr/")}}
    (out / dataset_id.CACHE_RECORD).write_text(json.dumps(old))  # as caches recorded it before
    logging.getLogger("wam4d").addHandler(caplog.handler)
    try:
        dataset_id.check_cache_source(out, str(data))
        FeatureCache.open(out).drop_marker(3)
        assert main(args) == 0
    finally:
        logging.getLogger("wam4d").removeHandler(caplog.handler)
    assert caplog.text.count("before wam4d's identities covered geometry.zarr") == 2
    assert json.loads((out / dataset_id.CACHE_RECORD).read_text()) == old  # not vouched for now


@pytest.mark.parametrize("gone", ["videos", "data", "meta/episodes",
                                  f"videos/{VIEW}/chunk-000/file-000.mp4"])
def test_incomplete_dataset_is_refused_naming_what_is_missing(tiny_dataset, tmp_path, capsys, gone):
    data = tmp_path / "dataset"
    shutil.copytree(tiny_dataset, data, ignore=shutil.ignore_patterns("geometry.zarr"))
    target = data / gone
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    out = tmp_path / "cache"
    assert main(_args(data, out)) == 2 and not out.exists()
    err = capsys.readouterr().err
    assert f"{data}: not a complete LeRobot v3 dataset, missing: {gone}" in err
    assert "never downloads" in err and "huggingface" not in err.lower()


def _one_file_per_episode(tiny_dataset: Path, root: Path) -> Path:
    """The tiny dataset re-aggregated by lerobot with a video file per episode."""
    from lerobot.datasets.aggregate import aggregate_datasets

    parts = sorted(Path(f"{tiny_dataset}.parts").glob("slot_*/dataset"))
    assert len(parts) == 4
    aggregate_datasets([f"part{i}" for i in range(4)], "wam4d/split", roots=parts, aggr_root=root,
                       video_files_size_in_mb=1e-6, data_files_size_in_mb=1e-6)
    return root


def test_corrupt_video_fails_its_episode_only(tiny_dataset, tmp_path, capsys):
    data = _one_file_per_episode(tiny_dataset, tmp_path / "dataset")
    video = data / "videos" / VIEW / "chunk-000" / "file-002.mp4"
    good = video.read_bytes()
    video.write_bytes(good[:len(good) // 3])  # truncated
    out = tmp_path / "cache"
    rc = main(_args(data, out, "--extract.teacher=random"))
    text = capsys.readouterr().out
    assert rc == 1
    assert "failed episodes:" in text and "decode" in text and "file-002.mp4" in text
    summary = json.loads(record_path(out, SUMMARY_FILE).read_text())
    assert summary["done"] == [0, 1, 3] and [f["episode"] for f in summary["failed"]] == [2]
    cache = FeatureCache.open(out)
    assert cache.done_episodes() == [0, 1, 3] and not verify_cache(cache).passed
    other = data / "videos" / VIEW / "chunk-000" / "file-001.mp4"
    kept = other.read_bytes()
    other.write_bytes(kept[:-64] + bytes(64))  # a finished episode's video changed: refused
    assert main(_args(data, out, "--extract.teacher=random", "--resume")) == 2
    err = capsys.readouterr().err
    assert "--resume cannot mix datasets" in err and "file-001.mp4" in err and "episodes [1]" in err
    other.write_bytes(kept)
    video.write_bytes(good)  # restored: a resume finishes only the failed episode
    assert main(_args(data, out, "--extract.teacher=random", "--resume")) == 0
    assert "1 episodes written, 3 already done, 0 failed" in capsys.readouterr().out
    assert verify_cache(FeatureCache.open(out)).passed


def test_viz_draws_tracks_and_exports_ply(tiny_dataset, tmp_path, capsys):
    import matplotlib.image as mpimg
    import open3d as o3d

    out = tmp_path / "viz"
    assert main(["extract", "viz", "--episode", "1", "--out", str(out),
                 f"--extract.dataset={tiny_dataset}", f"--extract.clip_frames={TINY_CLIP_FRAMES}"]) == 0
    tag = VIEW
    png = mpimg.imread(out / f"tracks_{tag}.png")
    assert png.ndim == 3 and png.shape[1] > 2 * png.shape[0]
    lines = o3d.io.read_line_set(str(out / f"trajectories_{tag}.ply"))
    frames = len(split_clips(51, TINY_CLIP_FRAMES)[0])  # episode 1: 51 frames
    assert len(lines.points) % frames == 0 and len(lines.points) // frames > 900  # valid query points
    assert len(lines.lines) == (frames - 1) * len(lines.points) // frames
    cloud = o3d.io.read_point_cloud(str(out / f"scene_{tag}.ply"))
    assert len(cloud.points) > 0.9 * 128 * 128 and cloud.has_colors()
    assert str(out / f"tracks_{tag}.png") in capsys.readouterr().out
    assert main(["extract", "viz", "--episode", "0", "--out", str(out), f"--extract.dataset={tiny_dataset}",
                 "--extract.teacher=random"]) == 2


def test_list_teachers(capsys):
    assert main(["extract", "--list-teachers"]) == 0
    text = capsys.readouterr().out
    for name in ("geometric", "oracle", "random", "trace_anything"):
        assert name in text


def test_frame_stride_caches_every_kth_frame(tiny_dataset, tmp_path):
    out = tmp_path / "cache"
    summary = extract(tiny_extract_config(tiny_dataset, out, teacher="random", frame_stride=3, clip_frames=8,
                                          teacher_args={"dim": 4}))
    assert summary.done == [0, 1, 2, 3]
    cache = FeatureCache.open(out)
    policy = cache.provenance["preprocessing"]["clip_policy"]
    assert policy == {"kind": "balanced_disjoint", "clip_frames": 8, "frame_stride": 3}
    n = cache.provenance["dataset"]["episode_lengths"][1]
    np.testing.assert_array_equal(cache.frame_ids(1), np.arange(0, n, 3))
    index, ids = clip_of_frame(policy, n, 27)
    assert 27 in ids and np.all(np.diff(ids) == 3) and len(ids) <= 8
    assert np.all(cache.clip_ids(1)[np.isin(cache.frame_ids(1), ids)] == index)
    with pytest.raises(KeyError, match="frame 28 is not in any clip"):
        clip_of_frame(policy, n, 28)
    with pytest.raises(KeyError, match="28"):
        cache.read(VIEW, "random", 1, [28])


def test_records_beside_a_new_cache_are_never_replaced(tiny_dataset, tmp_path):
    out = tmp_path / "cache"
    stray = tmp_path / f"cache.{SUMMARY_FILE}"
    stray.write_text("someone else's file\n")
    with pytest.raises(Wam4dError, match="would be replaced"):
        extract(tiny_extract_config(tiny_dataset, out))
    assert stray.read_text() == "someone else's file\n" and not out.exists()
