"""``wam4d compare`` end to end on a tiny experiment (2 arms x 2 training seeds, a few steps, a
few episodes): interrupted twice (between runs, then inside an evaluation), re-run, and only
the missing work is done; the report holds every table and its numbers match the kept data."""

import csv
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml
from fixtures_lerobot import TINY_LEROBOT_ARGS

import wam4d.compare.run as compare
import wam4d.eval.rollout as rollout
import wam4d.eval.worker as worker
from wam4d.cli.commands import main
from wam4d.compare.plan import load_experiment
from wam4d.errors import Wam4dError

ROOT = Path(__file__).resolve().parents[1]


def tiny_experiment(tmp_path, dataset):
    doc = {
        "name": "tiny", "description": "Two arms, two seeds, a few steps.",
        "work_dir": str(tmp_path / "work"), "results_dir": str(tmp_path / "results"),
        "dataset": str(dataset),
        "base": {
            "store": {"fsync": False},
            "extract": {"clip_frames": 16},
            "train": {"preset": "tiny", "image_size": 32, "patch": 8, "future_frames": 2,
                      "frame_stride": 2, "action_chunk": 4, "steps": 4, "batch_size": 4,
                      "num_workers": 0, "log_every": 2, "val_every": 2, "ckpt_every": 2,
                      "val_windows": 8, "ema": 0.9, "threads": 1, "val_fraction": 0.25},
            "eval": {"episodes_per_task": 2, "horizon": 8, "workers": 1, "videos_per_condition": 0,
                     "tasks": ["reach-v3"], "videopred_episodes": 1, "analysis_windows": 12,
                     "probe_steps": 10, "probe_hidden": 16, "flow_steps": 2}},
        "arms": [{"name": "baseline", "about": "no alignment", "overrides": {"train.mode": "baseline"}},
                 {"name": "rand", "about": "random teacher",
                  "overrides": {"extract": {"teacher": "random", "teacher_args": {"patch": 16, "dim": 16}}}}],
        "control": "baseline", "roles": {"method": "rand"}, "seeds": [0, 1],
        "conditions": {"perturbations": ["noise"], "level": 2},
        "analyses": ["probe", "similarity", "videopred"],
        "reference": {"teacher": "random", "teacher_args": {"patch": 16, "dim": 16}},
        "statistics": {"bootstrap": 300},
    }
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


class Counter:
    """Wraps a function: counts calls, raises once the call number reaches ``fail_at``."""

    def __init__(self, fn, fail_at=None, error=RuntimeError):
        self.fn, self.fail_at, self.error, self.calls = fn, fail_at, error, []

    def __call__(self, *args, **kw):
        self.calls.append(args)
        if self.fail_at is not None and len(self.calls) >= self.fail_at:
            raise self.error("injected failure")
        return self.fn(*args, **kw)


def test_compare_resumes_after_interruptions_and_reports_every_table(tmp_path, tiny_dataset,
                                                                   monkeypatch, capsys):
    path = tiny_experiment(tmp_path, tiny_dataset)
    exp = load_experiment(path)
    results, work = tmp_path / "results", tmp_path / "work"

    # 1) killed between runs: the third training (baseline, seed 1) fails at its start
    train = Counter(compare._train, fail_at=3)
    monkeypatch.setattr(compare, "_train", train)
    with pytest.raises(RuntimeError, match="injected"):
        compare.run_experiment(exp, command="wam4d compare tiny.yaml")
    state = json.loads((work / "compare_state.json").read_text())
    finished = set(state["steps"])
    assert {"train/baseline/s0", "videopred/rand/s0", "probe/rand/s0"} <= finished
    assert not any(k.endswith("/s1") for k in finished)
    report = (results / "report.md").read_text()
    assert "PARTIAL" in report and "2 of 4 runs" in report and "`suite/rand/s1`" in report
    ckpt = sorted((work / "train" / "rand" / "s0").glob("**/*.pt"))
    stamps = {p: p.stat().st_mtime_ns for p in ckpt}
    assert stamps

    # 2) killed inside an evaluation: the third episode of baseline seed 1's suite fails
    monkeypatch.setattr(compare, "_train", Counter(train.fn))
    episodes = Counter(worker.start_job, fail_at=3)
    monkeypatch.setattr(worker, "start_job", episodes)
    with pytest.raises(Wam4dError, match="injected"):
        compare.run_experiment(exp, command="wam4d compare tiny.yaml")
    kept = rollout.read_episodes(work / "eval" / "suite" / "baseline-s1" / "clean")
    assert len(kept) == 2  # the two finished episodes are on disk

    # 3) the re-run does only what is missing: 2 suite episodes, then the other runs
    train3 = Counter(train.fn)
    episodes3 = Counter(episodes.fn)
    monkeypatch.setattr(compare, "_train", train3)
    monkeypatch.setattr(worker, "start_job", episodes3)
    compare.run_experiment(exp, command="wam4d compare tiny.yaml")
    assert [c[0].output for c in train3.calls] == [str(work / "train" / "rand" / "s1")]
    # baseline-s1: 2 missing suite episodes + 2 videopred; rand-s1: 4 suite + 2 videopred
    assert len(episodes3.calls) == 2 + 2 + 4 + 2
    assert {p: p.stat().st_mtime_ns for p in ckpt} == stamps
    state = json.loads((work / "compare_state.json").read_text())
    assert len(state["steps"]) == 1 + 4 * 5

    # everything is finished: another run does nothing; --dry-run says so
    monkeypatch.setattr(compare, "_train", Counter(train.fn, fail_at=1))
    compare.run_experiment(exp, command="wam4d compare tiny.yaml")
    capsys.readouterr()
    assert main(["compare", str(path), "--dry-run"]) == 0
    assert "21 of 21 steps finished" in capsys.readouterr().out

    report = (results / "report.md").read_text()
    for heading in ("Status: complete", "### In distribution (clean)", "### Under perturbation (level 2)",
                    "#### Frame-to-frame position prediction", "#### Destination prediction",
                    "## Video prediction", "## Layer similarity to the teacher", "## The paper's claims",
                    "wam4d compare tiny.yaml", "**Caution:** the control `baseline` uses `train.mode: baseline`"):
        assert heading in report, heading
    for name in ("success", "differences", "similarity", "training"):
        assert (results / "plots" / f"{name}.png").stat().st_size > 1000
    # the report's counts are those of the kept per-episode data
    for arm in ("baseline", "rand"):
        rows = []
        for s in (0, 1):
            with open(results / "data" / "per_run" / f"{arm}-s{s}" / "suite.csv") as fh:
                rows += [r for r in csv.DictReader(fh) if r["condition"] == "clean"]
        k = sum(int(r["success"]) for r in rows)
        line = next(x for x in report.splitlines() if x.startswith(f"| `{arm}` |") and "/" in x)
        assert f"| {k}/{len(rows)} |" in line
    status = json.loads((results / "status.json").read_text())
    assert status["complete"] and status["finished_steps"] == 21
    host = json.loads((results / "data" / "per_run" / "rand-s1" / "train.json").read_text())["host"]
    assert host["cpu_model"] and host["cores"] == os.cpu_count()
    assert "Training hosts of the finished runs: " in report and ": 4 runs." in report
    training = report.split("\n## Training\n")[1].split("\n## ")[0]
    base_row = next(x for x in training.splitlines() if x.startswith("| `baseline` |"))
    rand_row = next(x for x in training.splitlines() if x.startswith("| `rand` |"))
    assert base_row.split("|")[2].strip() == "2" and "— (λ = 0)" in base_row
    ratio = rand_row.strip("|").split("|")[-1].strip()
    assert float(ratio.split()[0]) > 0, rand_row  # the aligned arm's share of the gradient
    env = json.loads((results / "environment.json").read_text())
    assert env["packages"]["torch"] and env["cpu_count"]
    assert yaml.safe_load((results / "resolved.yaml").read_text())["runs"]["rand-s1"]["train"]["seed"] == 1

    # the kept data is not git-ignored (it must be committable), and rebuilds the report alone
    kept = [str(Path("results/tiny") / p.relative_to(results)) for p in results.rglob("*") if p.is_file()]
    ignored = subprocess.run(["git", "check-ignore", "--no-index", *kept], cwd=ROOT,
                             capture_output=True, text=True)
    assert ignored.returncode == 1 and not ignored.stdout, ignored.stdout  # 1 = none ignored

    (results / "report.md").unlink()
    shutil.rmtree(work)
    assert main(["compare", str(path), "--report-only"]) == 0
    assert "Status: complete" in (results / "report.md").read_text()
    again = path.with_name("again.yaml")  # the report reproduces the file it was rebuilt from
    again.write_text(path.read_text())
    assert main(["compare", str(again), "--report-only"]) == 0
    assert f"```bash\nwam4d compare {again}\n```" in (results / "report.md").read_text()
    assert json.loads((results / "status.json").read_text())["command"] == f"wam4d compare {again}"

    # a later sitting without the work folder (a fresh clone) keeps the runs the results
    # folder holds and redoes only the one whose data is missing, with the cache it needs
    shutil.rmtree(results / "data" / "per_run" / "rand-s1")
    capsys.readouterr()
    assert main(["compare", str(path), "--dry-run"]) == 0
    plan = capsys.readouterr().out
    assert plan.count(", kept)") == 15 and "fresh   train/rand/s1" in plan
    train4, episodes4 = Counter(train.fn), Counter(episodes.fn)
    monkeypatch.setattr(compare, "_train", train4)
    monkeypatch.setattr(worker, "start_job", episodes4)
    compare.run_experiment(exp, command="wam4d compare tiny.yaml")
    assert [c[0].output for c in train4.calls] == [str(work / "train" / "rand" / "s1")]
    assert len(episodes4.calls) == 4 + 2  # rand-s1's suite and video prediction
    assert not (work / "train" / "baseline").exists()
    state = json.loads((work / "compare_state.json").read_text())
    assert len(state["steps"]) == 21 and sum(bool(r.get("kept")) for r in state["steps"].values()) == 15
    report = (results / "report.md").read_text()
    assert "Status: complete" in report
    assert (results / "data" / "per_run" / "rand-s1" / "suite.csv").exists()


def test_host_note_names_each_machine_and_warns_when_they_differ():
    from wam4d.compare.report import host_note

    zen5 = {"cpu_model": "AMD EPYC", "cores": 2, "cpu_family": "26", "cpu_bf16": True}
    older = {**zen5, "cpu_family": "25", "cpu_bf16": False}
    one = host_note({"a-s0": {"host": zen5}, "b-s0": {"host": zen5}})
    assert "AMD EPYC (family 26, bf16 instructions), 2 cores; no GPU: 2 runs." in one
    assert "Mixed hosts" not in one
    mixed = host_note({"a-s0": {"host": zen5}, "b-s0": {"host": older}, "c-s0": {}})
    assert "AMD EPYC (family 25), 2 cores; no GPU: 1 run;" in mixed
    assert "not recorded" in mixed and "**Mixed hosts.**" in mixed
    assert host_note({}) == ""


def test_control_caveat_flags_a_control_on_other_batches(tmp_path, tiny_dataset):
    """A `train.mode: baseline` control trains on other windows than cached arms; a cached
    control with zero alignment weights sees the same batches and is not flagged."""
    from wam4d.compare.plan import control_caveat

    path = tiny_experiment(tmp_path, tiny_dataset)

    def caveat():
        exp = load_experiment(path)
        plan = compare.build_plan(exp)
        return control_caveat(exp, {a.name: plan.sections[f"{a.name}-s0"]["train"] for a in exp.arms})

    assert "different batches" in caveat() and "`rand`" in caveat()
    doc = yaml.safe_load(path.read_text())
    doc["arms"][0]["overrides"] = {"train.align.lambda_motion": 0.0, "train.align.lambda_dest": 0.0}
    path.write_text(yaml.safe_dump(doc))
    assert caveat() == ""


def test_an_anchor_arm_trains_with_lerobot_on_its_own_seeds(tmp_path, tiny_dataset):
    """A LeRobot Diffusion Policy arm (train.trainer=lerobot) on one of the two seeds: trained by
    lerobot-train, evaluated in the same suite with eval.policy=lerobot, without the analyses
    (they read a wam4d checkpoint), kept and reported beside the control."""
    from wam4d.configtools import ConfigError

    path = tiny_experiment(tmp_path, tiny_dataset)
    doc = yaml.safe_load(path.read_text())
    doc["arms"][1] = {"name": "anchor", "about": "LeRobot's Diffusion Policy", "seeds": [1],
                      "overrides": {"train": {"trainer": "lerobot", "steps": 2,
                                              "lerobot_args": TINY_LEROBOT_ARGS}}}
    doc.update(roles={}, analyses=["videopred"])
    path.write_text(yaml.safe_dump(doc))
    exp = load_experiment(path)
    plan = compare.build_plan(exp)
    keys = [s.key for s in plan.steps]
    assert [k for k in keys if "anchor" in k] == ["train/anchor/s1", "suite/anchor/s1"]
    assert "videopred/baseline/s1" in keys and not any(k.startswith("extract") for k in keys)
    anchor_suite = plan.step("suite/anchor/s1").section
    assert anchor_suite.policy == "lerobot" and anchor_suite.checkpoint == plan.step("train/anchor/s1").output
    assert plan.step("suite/baseline/s1").section.policy == "checkpoint"
    assert plan.runs == [("baseline", 0), ("baseline", 1), ("anchor", 1)]

    compare.run_experiment(exp, command=f"wam4d compare {path}")
    kept = tmp_path / "results" / "data" / "per_run" / "anchor-s1"
    rows = list(csv.DictReader((kept / "suite.csv").open()))
    assert {r["condition"] for r in rows} == {"clean", "noise"} and len(rows) == 4
    train_rec = json.loads((kept / "train.json").read_text())
    assert train_rec["steps"] == 2 and [c["step"] for c in train_rec["curve"]][-1] == 2
    report = (tmp_path / "results" / "report.md").read_text()
    assert "**Status: complete**" in report and "| `anchor` |" in report
    assert "`anchor`: LeRobot's own policy trained by `lerobot-train`" in report
    assert "`anchor` trains [1] only" in report

    doc["arms"][1]["seeds"] = [2]
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=r"arm anchor: seeds \[2\] are not all among"):
        load_experiment(path)


def test_an_experiment_name_cannot_make_its_folders_escape(tmp_path, tiny_dataset):
    """An experiment named `..` set results_dir to the working directory (and --commit would
    `git add` all of it)."""
    from wam4d.configtools import ConfigError

    path = tiny_experiment(tmp_path, tiny_dataset)
    doc = yaml.safe_load(path.read_text())
    for bad in ("..", "."):
        doc["name"] = bad
        path.write_text(yaml.safe_dump(doc))
        with pytest.raises(ConfigError, match="name"):
            load_experiment(path)
    doc["name"] = "tiny.v2"
    path.write_text(yaml.safe_dump(doc))
    assert load_experiment(path).name == "tiny.v2"


def _claims_table(report):
    section = report[report.index("## The paper's claims"):report.index("## Budget and notes")]
    return [[c.strip() for c in x.strip("|").split("|")] for x in section.splitlines()
            if x.startswith("| ") and not x.startswith("| claim |")]


def _claims_row(report, comparison, claim):
    line = next(x for x in report.splitlines() if x.startswith(f"| {claim}") and f"| {comparison} |" in x)
    return [c.strip() for c in line.strip("|").split("|")]


@pytest.mark.parametrize("name, results, runs", [
    ("metaworld_cpu_v2", "metaworld_cpu_v2/study", "20 of 20"),
    ("metaworld_cpu", "metaworld_cpu", "12 of 12")])
def test_committed_reports_rebuild_from_their_kept_data(tmp_path, name, results, runs):
    """``--report-only`` rebuilds a committed report from its kept data alone, running nothing;
    one made by earlier code (metaworld_cpu: its steps fingerprint differently today) from its
    record, saying so. The rebuilt v2 study reads t over seeds (issue 33's acceptance row)."""
    out = tmp_path / "results"
    shutil.copytree(ROOT / "results" / results, out)
    before = {p: p.read_bytes() for p in (out / "data").rglob("*") if p.is_file()}
    assert main(["compare", str(ROOT / "experiments" / f"{name}.yaml"), "--out", str(out),
                 "--report-only"]) == 0
    assert {p: p.read_bytes() for p in (out / "data").rglob("*") if p.is_file()} == before
    report = (out / "report.md").read_text()
    assert f"**Status: complete** — {runs} runs" in report
    committed = (ROOT / "results" / results / "report.md").read_text()
    # the claims' numbers are the committed ones; the table now also says which benchmark each
    # result is (column 3) and labels the Meta-World analogues, whose verdicts say so
    rebuilt, kept = (_claims_table(r) for r in (report, committed))
    assert len(rebuilt) == len(kept) > 10
    for new, old in zip(rebuilt, kept, strict=True):
        if len(old) == 8:  # the committed report already has the "measured on" column
            assert new == old
            continue
        assert new[:2] + new[3:5] + new[6:] == old[:4] + old[5:], (new, old)
        if new[1].startswith("not tested"):
            assert new[2] == "Meta-World perturbations" and new[5] == old[4]
        else:
            assert new[2] in ("Meta-World (indirect)", "Meta-World perturbations (indirect)"), new
            assert new[5].startswith("Meta-World analogue, indirect: ") or new[5] == old[4] == \
                "not measured yet", new
    if name == "metaworld_cpu":
        assert f"wam4d compare experiments/{name}.yaml --report-only\n```" in report
        assert "fingerprint differently today" in report
        return
    row = _claims_row(report, "`geometric` − `shuffled`", "The gain needs the 4D teacher")
    lo, hi = (float(x) for x in row[4].split("[")[1].rstrip("]").split(","))
    assert hi - lo >= 22 and row[4].startswith("-13.4 [-26.6, -0.267]"), row
    assert row[6].startswith("-13.5 [-22.8, -5.05]")  # the crossed bootstrap: secondary only
    assert "paired t over seed means (4 df, p = 0.047 unadjusted)" in row[7]
    assert "Paired differences to the null `shuffled`" in report
