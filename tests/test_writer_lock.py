"""One writer per output folder: a training run, an evaluation, a run root and a compare work
folder each refuse a second process, naming the one that writes there."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from fixtures_train import tiny_train_config
from test_compare import tiny_experiment

from wam4d import writer_lock
from wam4d.cli.commands import main
from wam4d.config import EvalConfig
from wam4d.errors import Wam4dError
from wam4d.eval.analyses import rollouts
from wam4d.eval.runner import prepare
from wam4d.outputs import has_content
from wam4d.train.trainer import Trainer

ROOT = Path(__file__).resolve().parents[1]


class Holder:
    """Another process holding the writer lock of ``folder`` until stopped."""

    def __init__(self, folder: Path):
        code = (f"import time; from wam4d import writer_lock; writer_lock.hold({str(folder)!r}, 'test'); "
                "print('held', flush=True); time.sleep(120)")
        self.proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE,
                                     text=True)
        assert self.proc.stdout.readline().strip() == "held"

    def __enter__(self):
        return self.proc.pid

    def __exit__(self, *exc):
        self.proc.kill()
        self.proc.wait()


def test_a_second_writer_is_refused_naming_the_holder(tmp_path, tiny_dataset, capsys):
    named = rf"another wam4d process is writing there: process {{pid}} on {socket.gethostname()}"
    train_out = tmp_path / "train"
    with Holder(train_out) as pid:
        with pytest.raises(Wam4dError, match=named.format(pid=pid)):
            Trainer(tiny_train_config(train_out, tiny_dataset, steps=2))
    assert not (train_out / "checkpoints").exists() and not has_content(train_out)  # the lock file is no content

    ev = EvalConfig(policy="expert", dataset=str(tiny_dataset), tasks=("reach-v3",), episodes_per_task=1,
                    horizon=20, workers=1, output=str(tmp_path / "eval"), videos_per_condition=0,
                    perturbations=())
    with Holder(tmp_path / "eval" / "rollouts" / "expert") as pid:
        with pytest.raises(Wam4dError, match=named.format(pid=pid)):
            rollouts(prepare(ev), resume=False, overwrite=False)

    root = tmp_path / "run"
    with Holder(root) as pid:
        assert main(["run", f"--run.root={root}", "--run.profile=tiny"]) == 2
        assert named.format(pid=pid) in capsys.readouterr().err
    assert not (root / "run_state.json").exists()

    exp = tiny_experiment(tmp_path, tiny_dataset)
    with Holder(tmp_path / "work") as pid:
        assert main(["compare", str(exp)]) == 2
        assert named.format(pid=pid) in capsys.readouterr().err
    assert not (tmp_path / "work" / "compare_state.json").exists()


def test_the_lock_is_reentrant_in_a_process_and_follows_a_folder_made_anew(tmp_path):
    folder = tmp_path / "out"
    writer_lock.hold(folder, "x")
    writer_lock.hold(folder, "x")  # the same process: no conflict with itself
    assert writer_lock.holder(folder)["pid"] == os.getpid()
    (folder / writer_lock.LOCK_NAME).unlink()
    folder.rmdir()  # deleted (an --overwrite) and made again: the old lock guards nothing
    writer_lock.hold(folder, "x")
    code = (f"from wam4d import writer_lock; writer_lock.hold({str(folder)!r}, 'second')")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 1 and f"process {os.getpid()}" in res.stderr
    writer_lock.release(folder)
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT).returncode == 0
