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

import pytest

from wam4d.cli.commands import main

STAGES = ["collect", "extract", "train", "eval", "bench", "report"]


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
    with contextlib.redirect_stdout(printed):
        assert run(root) == 0
    return root, kept, killed_state, printed.getvalue()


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
    root, kept, killed_state, printed = resumed_run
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
    for mode in cost["modes"].values():
        assert mode["memory"]["peak_rss_mb"] > 0 and mode["step_s"]["median"] > 0
        # the peak is of the training steps, not of start-up (which is the same for every mode)
        assert mode["memory"]["peak_rss_scope"] == "training steps"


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
    assert int(match.group(1)) >= 3 and int(match.group(2)) >= 1
    cost_table = re.search(r'<table id="cost">(.*?)</table>', dom, re.S).group(1)
    assert [m for m in ("baseline", "cached", "online") if f"<td>{m}</td>" in cost_table] == \
        ["baseline", "cached", "online"]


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
