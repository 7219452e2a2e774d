"""`wam4d run` end to end (tiny profile), resuming after a kill, stage skipping, --from, the cost
table, the HTML report."""

import contextlib
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from wam4d.cli.commands import main

STAGES = ["collect", "extract", "train", "eval", "bench", "report"]
ROOT = Path(__file__).resolve().parents[1]


def run(root, *extra):
    return main(["run", f"--run.root={root}", "--run.profile=tiny", *extra])


def kill_during_collect(root):
    """Start `wam4d run` and SIGKILL it, workers included, once collect has finished a demonstration.

    Returns the finished slots with the modification times of their files.
    """
    proc = subprocess.Popen([sys.executable, "-m", "wam4d.cli", "run", f"--run.root={root}",
                             "--run.profile=tiny"], start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ, "WAM4D_QUIET": "1"})
    parts = root / "dataset.parts"
    deadline = time.time() + 300
    while proc.poll() is None and time.time() < deadline and not list(parts.glob("slot_*/done.json")):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = sorted(p.parent for p in parts.glob("slot_*/done.json"))
    assert done, "collect finished no demonstration before the kill"
    return {d.name: {str(f): f.stat().st_mtime_ns for f in d.rglob("*")} for d in done}


@pytest.fixture(scope="module")
def resumed_run(tmp_path_factory):
    """The tiny pipeline killed during collect, then run again to the end."""
    root = tmp_path_factory.mktemp("run") / "default"
    kept = kill_during_collect(root)
    killed_state = state(root)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed), logged_warnings() as warnings:
        assert run(root) == 0
    return root, kept, killed_state, printed.getvalue(), warnings


@contextlib.contextmanager
def logged_warnings():
    """The messages of every warning the stages log while the block runs."""
    import logging

    messages: list[str] = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = lambda record: messages.append(record.getMessage())
    logger = logging.getLogger("wam4d")
    logger.addHandler(handler)
    try:
        yield messages
    finally:
        logger.removeHandler(handler)


@pytest.fixture(scope="module")
def tiny_run(resumed_run):
    return resumed_run[0]


def state(root):
    return json.loads((root / "run_state.json").read_text())["stages"]


def test_every_stage_ran_and_wrote_its_output(tiny_run):
    assert list(state(tiny_run)) == STAGES
    assert (tiny_run / "dataset" / "meta" / "wam4d_collect.json").exists()
    assert (tiny_run / "cache" / "zarr.json").exists()
    assert list((tiny_run / "train" / "checkpoints").glob("*"))
    assert (tiny_run / "eval" / "suite" / "suite.md").exists()
    assert (tiny_run / "bench" / "cost.md").exists()
    assert (tiny_run / "report.md").exists() and (tiny_run / "run_config.yaml").exists()


def test_an_interrupted_stage_resumes_keeping_what_it_had_written(resumed_run):
    root, kept, killed_state, printed, _ = resumed_run
    assert killed_state == {"collect": {"fingerprint": state(root)["collect"]["fingerprint"],
                                        "status": "started"}}
    assert re.search(r"\[run\] collect\s+resuming the interrupted run", printed), printed
    for slot, files in kept.items():  # the demonstrations finished before the kill were not redone
        assert {str(f): f.stat().st_mtime_ns for f in (root / "dataset.parts" / slot).rglob("*")} == files
    assert all(s["status"] == "done" for s in state(root).values())


def test_cost_table_has_three_modes_and_paired_ratios(tiny_run):
    cost = json.loads((tiny_run / "bench" / "cost.json").read_text())
    assert set(cost["modes"]) == {"baseline", "cached", "online"}
    assert set(cost["ratios"]) >= {"cached/baseline", "online/cached"}
    assert cost["modes"]["online"]["teacher_calls_per_step"] > 0
    assert cost["modes"]["cached"]["teacher_calls_per_step"] == 0
    assert cost["modes"]["cached"]["extra_trainable_mib"] > 0 == cost["modes"]["baseline"]["extra_trainable_mib"]
    arithmetic = cost["arithmetic"]  # one counted step per mode: the floor of cached/baseline
    assert arithmetic["cached_macs"] > arithmetic["baseline_macs"] > 0
    assert arithmetic["floor"] == pytest.approx(arithmetic["cached_macs"] / arithmetic["baseline_macs"] - 1)
    for mode in cost["modes"].values():
        assert mode["memory"]["peak_rss_mb"] > 0 and mode["step_s"]["median"] > 0
        # the peak is of the training steps, not of start-up (which is the same for every mode)
        assert mode["memory"]["peak_rss_scope"] == "training steps"


def test_a_cost_ratio_without_a_usable_interval_is_reported(resumed_run):
    """The tiny profile measures one block: no interval, so the goal cannot be judged. The goal
    is the tiny preset's own: 1.5 % on top of the share of multiply-adds the alignment adds."""
    root, *_, logged = resumed_run
    cost = json.loads((root / "bench" / "cost.json").read_text())
    floor = cost["arithmetic"]["floor"]
    assert cost["goal"]["verdict"] == "undecided" and cost["goal"]["floor"] == floor > 0.015
    assert cost["goal"]["limit"] == round(1.015 + floor, 4)
    assert len(cost["warnings"]) == 1 and "from a single block: no interval" in cost["warnings"][0]
    assert cost["warnings"][0] in logged
    md = (root / "bench" / "cost.md").read_text()
    assert f"**Warning:** {cost['warnings'][0]}" in md
    said = (f"Goal: cached/baseline <= {cost['goal']['limit']:g}, the 1.5 % goal on top of this "
            f"model's floor: the alignment adds {100 * floor:.1f} % to a step's multiply-adds")
    assert said in md and said in (root / "report.md").read_text()


def test_a_cost_interval_wider_than_the_goal_is_reported_and_a_narrow_one_is_not():
    """On the recorded base-preset measurement (5 blocks, 0.939-1.053) and on it made narrow;
    recorded before floors were counted, it is judged against 1.5 % alone and says so."""
    from wam4d.bench.cost import cost_warnings, judge

    recorded = json.loads((ROOT / "results" / "bench_cost" / "base_cpu" / "cost.json").read_text())
    wide = cost_warnings(recorded)
    assert len(wide) == 1 and "1.008 [0.939-1.053] over 5 blocks: the interval is wider than" in wide[0]
    assert "cannot tell whether the goal holds" in wide[0] and judge(recorded)["verdict"] == "undecided"
    assert judge(recorded)["limit"] == 1.015 and "no arithmetic floor recorded" in judge(recorded)["basis"]
    narrow = {**recorded, "ratios": {"cached/baseline": {"median": 1.004, "min": 0.998, "max": 1.012}}}
    assert cost_warnings(narrow) == [] and judge(narrow)["verdict"] == "holds"
    above = {**recorded, "ratios": {"cached/baseline": {"median": 1.124, "min": 1.072, "max": 1.176}}}
    assert judge(above)["verdict"] == "fails" and "only the verdict (fails" in cost_warnings(above)[0]


def test_each_preset_is_judged_against_its_own_floor():
    """The default preset's projectors are 3.9 % of its step's multiply-adds: a cached step 2-5 %
    dearer than baseline fails the 1.5 % goal of wider models but is within this preset's, and a
    cost beyond floor + 1.5 % still fails, naming the floor. base (0.3 %) keeps about 1.5 %."""
    from wam4d.bench.cost import goal_line, judge

    ratio = {"cached/baseline": {"median": 1.035, "min": 1.02, "max": 1.05}}
    default = {"ratios": ratio, "bench_config": {"blocks": 12}, "arithmetic": {"floor": 0.0387}}
    assert judge({**default, "arithmetic": None})["verdict"] == "fails"  # against 1.015
    j = judge(default)
    assert j["verdict"] == "holds" and j["limit"] == 1.0537
    assert goal_line(j).startswith("cached/baseline <= 1.0537, the 1.5 % goal on top of this model's "
                                   "floor: the alignment adds 3.9 % to a step's multiply-adds")
    loaded = {**default, "ratios": {"cached/baseline": {"median": 1.202, "min": 1.162, "max": 1.242}}}
    assert judge(loaded)["verdict"] == "fails"
    base = {**default, "arithmetic": {"floor": 0.0031}}
    assert judge(base)["limit"] == 1.0181 and judge(base)["verdict"] == "fails"


def test_train_warnings_of_the_tiny_run_are_logged_and_reported(resumed_run):
    root, *_, logged = resumed_run
    from wam4d.train.checks import run_warnings

    train = run_warnings(root / "train")
    assert any(w.startswith("train split: 1 of 2 episodes held out") for w in train), train
    assert set(train) <= set(logged)
    report = (root / "report.md").read_text()
    assert all(f"- {w}" in report for w in train)


def test_rollout_videos_play_at_20_fps_one_frame_per_step(tiny_run):
    import av

    summary = json.loads((tiny_run / "eval" / "suite" / "train" / "summary.json").read_text())
    clips = [c for cond in summary["conditions"].values() for c in cond["videos"]]
    assert len(clips) == len(summary["conditions"])  # one task, one episode: one video each
    with av.open(clips[0]["video"]) as container:
        stream = container.streams.video[0]
        assert stream.average_rate == 20 and stream.frames == clips[0]["length"] + 1
        assert float(stream.duration * stream.time_base) == pytest.approx(stream.frames / 20, abs=0.06)


def test_peak_rss_reset_measures_only_what_follows():
    import mmap

    from wam4d.bench.cost import _reset_peak_rss, _rss_mb

    def resident(mib):  # fresh anonymous pages, every one touched (malloc's reuse cannot hide them)
        block = mmap.mmap(-1, mib * 2**20)
        for offset in range(0, len(block), mmap.PAGESIZE):
            block[offset] = 1
        return block

    resident(300).close()
    assert _rss_mb("VmHWM") - _rss_mb("VmRSS") > 250
    assert _reset_peak_rss()
    assert _rss_mb("VmHWM") - _rss_mb("VmRSS") < 50
    resident(80).close()
    assert 60 < _rss_mb("VmHWM") - _rss_mb("VmRSS") < 200


def test_html_report_loads_in_chromium(tiny_run):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    assert chromium, "chromium is installed by scripts/setup.sh"
    res = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu",
                          "--virtual-time-budget=10000", "--dump-dom",
                          (tiny_run / "report.html").resolve().as_uri()],
                         capture_output=True, text=True, timeout=120)
    dom = res.stdout
    status = re.search(r'id="load-status">([^<]*)<', dom)
    assert status, dom[:500]
    match = re.fullmatch(r"ok: (\d+) images, (\d+) videos", status.group(1))
    assert match, status.group(1)
    summary = json.loads((tiny_run / "eval" / "suite" / "train" / "summary.json").read_text())
    clips = {name: cond["videos"] for name, cond in summary["conditions"].items()}
    assert int(match.group(1)) >= 3 and int(match.group(2)) == sum(map(len, clips.values())) == 8
    cost_table = re.search(r'<table id="cost">(.*?)</table>', dom, re.S).group(1)
    assert [m for m in ("baseline", "cached", "online") if f"<td>{m}</td>" in cost_table] == \
        ["baseline", "cached", "online"]
    # every video is captioned with its task, condition, seed and outcome
    captions = re.findall(r"<video [^>]*></video><figcaption>([^<]*)</figcaption>", dom)
    for name, (clip,) in clips.items():
        outcome = "success in" if clip["success"] else "failure after"
        assert f"reach-v3 · {name} · seed {clip['seed']} · {outcome} {clip['length']} steps" in \
            " | ".join(captions), (name, captions)
    # the warnings are listed at the top: the small split and the single cost block among them
    listed = re.search(r'<ul id="warnings">(.*?)</ul>', dom, re.S).group(1)
    assert "train split: 1 of 2 episodes held out" in listed and "from a single block" in listed
    assert "cores" in dom and "GiB RAM" in dom and "{'cpu'" not in dom  # hardware, readably


def test_rerun_skips_every_stage(tiny_run, capsys):
    before = state(tiny_run)
    assert run(tiny_run) == 0
    out = capsys.readouterr().out
    assert all(re.search(rf"\[run\] {s}\s+up to date", out) for s in STAGES), out
    assert state(tiny_run) == before


def test_from_train_redoes_train_and_later(tiny_run, capsys):
    ckpts = {p.name: p.stat().st_mtime_ns for p in (tiny_run / "train" / "checkpoints").glob("*")}
    dataset_mtime = (tiny_run / "dataset" / "meta" / "wam4d_collect.json").stat().st_mtime_ns
    assert run(tiny_run, "--from", "train") == 0
    out = capsys.readouterr().out
    for s in ("collect", "extract"):
        assert re.search(rf"\[run\] {s}\s+up to date", out)
    for s in ("train", "eval", "bench", "report"):
        assert re.search(rf"\[run\] {s}\s+done in", out), s
    new = {p.name: p.stat().st_mtime_ns for p in (tiny_run / "train" / "checkpoints").glob("*")}
    assert any(new.get(k) != v for k, v in ckpts.items())
    assert (tiny_run / "dataset" / "meta" / "wam4d_collect.json").stat().st_mtime_ns == dataset_mtime


def test_a_deleted_checkpoint_runs_train_and_later_again(tiny_run, capsys):
    """The recorded state alone said "up to date" after train/checkpoints was deleted; a stage is
    skipped only when its outputs are still the ones it finished with."""
    import shutil

    shutil.rmtree(tiny_run / "train" / "checkpoints")
    assert run(tiny_run) == 0
    out = capsys.readouterr().out
    assert re.search(r"\[run\] train\s+its outputs changed since it finished", out)
    for s in ("collect", "extract"):
        assert re.search(rf"\[run\] {s}\s+up to date", out), s
    for s in ("train", "eval", "bench", "report"):
        assert re.search(rf"\[run\] {s}\s+done in", out), s
    assert list((tiny_run / "train" / "checkpoints").glob("step_*.pt"))


def test_a_bumped_code_version_runs_its_stage_and_later_again(tiny_run, capsys, monkeypatch):
    """A fix to the evaluation's code (its version bumped) makes the recorded suite stale."""
    from wam4d import code_version

    monkeypatch.setitem(code_version.CODE_VERSIONS, "eval", 2)
    assert run(tiny_run) == 0
    out = capsys.readouterr().out
    for s in ("collect", "extract", "train"):
        assert re.search(rf"\[run\] {s}\s+up to date", out), s
    for s in ("eval", "bench", "report"):
        assert re.search(rf"\[run\] {s}\s+done in", out), s
    assert re.search(r"\[run\] eval\s+running \(its configuration, code version or an earlier", out)
    assert run(tiny_run) == 0  # and now it is the recorded state
    out = capsys.readouterr().out
    assert all(re.search(rf"\[run\] {s}\s+up to date", out) for s in STAGES), out


def test_from_extract_rebuilds_the_cache_and_its_records(tiny_run, capsys):
    """Redoing extract deleted the cache but left its records beside it, which the new cache
    then refused to replace: the run root stayed without a cache."""
    assert run(tiny_run, "--from", "extract") == 0
    out = capsys.readouterr().out
    assert re.search(r"\[run\] collect\s+up to date", out)
    for s in ("extract", "train", "eval", "bench", "report"):
        assert re.search(rf"\[run\] {s}\s+done in", out), s
    assert (tiny_run / "cache.extract_summary.json").exists()
