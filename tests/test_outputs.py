"""--overwrite deletes only what wam4d marked as that stage's output, never a command's input."""

import json
import shutil

import pytest
from fixtures_collect import tiny_collect_config

from wam4d.cli.commands import main
from wam4d.errors import Wam4dError
from wam4d.outputs import (
    MARKER,
    TRASH_SUFFIX,
    claim_output,
    has_content,
    output_stage,
    remove_output,
)


def foreign_folder(path):
    """A folder wam4d did not make: someone's thesis."""
    path.mkdir(parents=True)
    (path / "thesis.tex").write_text("\\chapter{Results}\n")
    return path


def test_only_a_folder_marked_for_the_same_stage_is_deleted(tmp_path):
    run = tmp_path / "run"
    claim_output(run, "train")
    (run / "metrics.jsonl").write_text("{}\n")
    assert output_stage(run) == "train" and has_content(run)
    with pytest.raises(Wam4dError, match="it is the output of `wam4d train`, not of `wam4d extract`"):
        remove_output(run, "extract")
    remove_output(run, "train")
    assert not run.exists()
    remove_output(run, "train")  # nothing there: nothing to do
    empty = tmp_path / "empty"
    empty.mkdir()
    remove_output(empty, "eval")  # an empty folder holds nothing to lose
    assert not empty.exists()


def test_unmarked_folder_is_refused_with_what_to_do(tmp_path):
    thesis = foreign_folder(tmp_path / "thesis")
    with pytest.raises(Wam4dError) as err:
        remove_output(thesis, "train")
    msg = str(err.value)
    assert str(thesis) in msg and MARKER in msg and "written before wam4d marked its outputs" in msg
    assert "delete the folder yourself" in msg and "choose another output path" in msg
    assert (thesis / "thesis.tex").exists()
    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    with pytest.raises(Wam4dError, match="it is a file"):
        remove_output(a_file, "train")
    run = tmp_path / "run"
    claim_output(run, "train")
    (tmp_path / "alias").symlink_to(run)
    with pytest.raises(Wam4dError, match="it is a symbolic link"):
        remove_output(tmp_path / "alias", "train")
    assert run.is_dir()
    with pytest.raises(Wam4dError, match="it is the file system's root"):
        remove_output("/", "train")


def test_an_input_of_the_command_is_never_deleted_even_when_marked(tmp_path):
    out = tmp_path / "out"
    claim_output(out, "extract")
    (out / "dataset").mkdir()
    for inp in (out, out / "dataset", tmp_path / "link"):
        if inp.name == "link":
            inp.symlink_to(out / "dataset")  # resolved: still inside the output
        with pytest.raises(Wam4dError, match="is or contains .* an input of this `wam4d extract`"):
            remove_output(out, "extract", inputs=["", inp])
    assert (out / "dataset").is_dir()


def test_an_interrupted_delete_is_finished_next_time(tmp_path):
    run = tmp_path / "run"
    claim_output(run, "train")
    trash = tmp_path / ("run" + TRASH_SUFFIX)
    claim_output(trash, "train", final=run)  # what a kill during an earlier delete leaves: the
    (trash / "step_0000002.pt").write_bytes(b"x")  # output renamed aside, its marker inside
    remove_output(run, "train")
    assert not run.exists() and not trash.exists()


def test_an_unmarked_or_linked_trash_folder_is_refused_never_deleted(tmp_path, tiny_dataset, capsys):
    """Drill 2: a user's folder named like the scratch of an interrupted delete survives;
    drill 12: a symbolic link there is named, not a raw OSError."""
    out = tmp_path / "cache"
    trash = foreign_folder(tmp_path / ("cache" + TRASH_SUFFIX))
    code = main(["extract", "--overwrite", f"--extract.dataset={tiny_dataset}", f"--extract.output={out}",
                 "--extract.teacher=random", "--extract.clip_frames=8", "--store.fsync=false"])
    err = capsys.readouterr().err
    assert code == 2 and f"{trash}: refusing to delete it" in err and "move it away" in err
    assert (trash / "thesis.tex").read_text() == "\\chapter{Results}\n" and not out.exists()
    claim_output(trash, "extract", final=tmp_path / "elsewhere")  # wam4d's, but for another output
    with pytest.raises(Wam4dError, match="was written for .*elsewhere"):
        remove_output(out, "extract")
    (trash / MARKER).unlink()
    claim_output(out, "extract")
    with pytest.raises(Wam4dError, match=f"{trash}: refusing to delete it: .*has no {MARKER}"):
        remove_output(out, "extract")
    assert (out / MARKER).exists() and (trash / "thesis.tex").exists()
    shutil.move(trash, tmp_path / "kept")
    trash.symlink_to(tmp_path / "kept")
    with pytest.raises(Wam4dError, match=f"{trash}: refusing to delete it: it is a symbolic link"):
        remove_output(out, "extract")
    assert (tmp_path / "kept" / "thesis.tex").exists() and out.is_dir()


def test_an_unmarked_assembling_folder_is_refused_by_collect_and_assemble(tiny_dataset, tmp_path, capsys):
    """Drill 2: `<out>.assembling` is deleted only when collect marked it for that dataset."""
    from wam4d.collect.job import assemble

    out = tmp_path / "dataset"
    scratch = foreign_folder(tmp_path / "dataset.assembling")
    code = main(["collect", "--overwrite", f"--collect.output={out}", "--collect.tasks=[reach-v3]",
                 "--collect.episodes_per_task=1", "--collect.workers=1"])
    err = capsys.readouterr().err
    assert code == 2 and f"{scratch}: refusing to delete it" in err and not out.exists()
    assert (scratch / "thesis.tex").exists()
    parts = tiny_dataset.with_name("dataset.parts")
    markers = [json.loads((parts / f"slot_{k:06d}" / "done.json").read_text()) for k in (0, 1)]
    with pytest.raises(Wam4dError, match=f"{scratch}: refusing to delete it: .*has no {MARKER}"):
        assemble(tiny_collect_config(out), parts, out, markers, 0.0)  # as --resume does
    assert (scratch / "thesis.tex").exists() and not out.exists()
    shutil.rmtree(scratch)
    claim_output(scratch, "collect", final=out)  # an interrupted merge's leftover: collect's own
    (scratch / "dataset").mkdir()
    (scratch / "dataset" / "half.parquet").write_bytes(b"x")
    assemble(tiny_collect_config(out), parts, out, markers, 0.0)
    assert not scratch.exists() and (out / "meta" / "info.json").is_file()
    assert json.loads((out / MARKER).read_text()) == {"stage": "collect", "path": str(out.resolve())}
    remove_output(out, "collect")  # its marker vouches for it where it lies
    assert not out.exists()


def test_a_marker_copied_into_another_folder_vouches_for_nothing(tiny_cache, tiny_dataset, tmp_path, capsys):
    """Drill 6: a cache's marker copied into a user's folder does not make it deletable."""
    thesis = foreign_folder(tmp_path / "thesis")
    shutil.copy(tiny_cache / MARKER, thesis / MARKER)
    assert output_stage(thesis) == "extract"
    code = main(["extract", "--overwrite", f"--extract.dataset={tiny_dataset}", f"--extract.output={thesis}",
                 "--extract.teacher=random", "--extract.clip_frames=8", "--store.fsync=false"])
    err = capsys.readouterr().err
    assert code == 2 and f"{thesis}: refusing to delete it: its {MARKER} was written for" in err
    assert str(tiny_cache.resolve()) in err and "copied or moved here" in err
    assert (thesis / "thesis.tex").read_text() == "\\chapter{Results}\n"
    (tmp_path / "real").mkdir()
    (tmp_path / "alias").symlink_to(tmp_path / "real")  # the recorded path is the real one
    claim_output(tmp_path / "alias" / "run", "train")
    assert json.loads((tmp_path / "real" / "run" / MARKER).read_text())["path"] == str(
        (tmp_path / "real" / "run").resolve())
    remove_output(tmp_path / "alias" / "run", "train")
    assert not (tmp_path / "real" / "run").exists()
    legacy = tmp_path / "old_dataset"  # collect marked datasets in their scratch until 2026-12
    claim_output(legacy, "collect", final=tmp_path / "old_dataset.assembling")
    (legacy / "data.parquet").write_bytes(b"x")
    remove_output(legacy, "collect")
    assert not legacy.exists()


def test_another_output_nested_inside_is_refused_and_named(tmp_path):
    """Drill 6: deleting a marked folder would delete another stage's output inside it."""
    run = tmp_path / "run"
    claim_output(run, "train")
    (run / "metrics.jsonl").write_text("{}\n")
    claim_output(run / "sub" / "cache", "extract")
    (run / "sub" / "cache" / "zarr.json").write_text("{}")
    with pytest.raises(Wam4dError) as err:
        remove_output(run, "train")
    msg = str(err.value)
    assert f"it holds {run / 'sub' / 'cache'}, the output of `wam4d extract`" in msg
    assert "move that folder out first" in msg
    assert (run / "sub" / "cache" / "zarr.json").exists() and (run / "metrics.jsonl").exists()


def test_train_overwrite_refuses_a_foreign_folder(tiny_dataset, tmp_path, capsys):
    thesis = foreign_folder(tmp_path / "thesis")
    code = main(["train", "--overwrite", f"--train.output={thesis}", f"--train.dataset={tiny_dataset}",
                 "--train.mode=baseline"])
    assert code == 2
    assert "refusing to delete it: " in capsys.readouterr().err
    assert (thesis / "thesis.tex").read_text() == "\\chapter{Results}\n"


def test_collect_overwrite_refuses_a_foreign_folder(tmp_path, capsys):
    thesis = foreign_folder(tmp_path / "thesis")
    assert main(["collect", "--overwrite", f"--collect.output={thesis}", "--collect.tasks=[reach-v3]"]) == 2
    assert "has no wam4d_output.json naming it a `wam4d collect` output" in capsys.readouterr().err
    assert (thesis / "thesis.tex").exists()


def test_extract_overwrite_never_deletes_its_own_dataset(tiny_dataset, tmp_path, capsys):
    dataset = tmp_path / "data" / "dataset"
    shutil.copytree(tiny_dataset, dataset)
    (dataset / "notes.txt").write_text("keep me")
    before = sorted(p.relative_to(dataset) for p in dataset.rglob("*"))
    assert output_stage(dataset) == "collect"  # collect marked it
    for output in (dataset, dataset.parent):  # the dataset itself, and a folder holding it
        code = main(["extract", "--overwrite", f"--extract.dataset={dataset}",
                     f"--extract.output={output}", "--extract.teacher=random"])
        assert code == 2
        err = capsys.readouterr().err
        assert f"extract.output: {output} {'is' if output == dataset else 'contains'} extract.dataset" in err
        assert "a stage never writes into its own input" in err
    assert sorted(p.relative_to(dataset) for p in dataset.rglob("*")) == before
    marker = json.loads((dataset / MARKER).read_text())
    assert marker["stage"] == "collect"



def snapshot(root):
    return sorted((str(p.relative_to(root)), p.stat().st_size) for p in root.rglob("*"))


def refused_writing_nothing(argv, says, root, capsys):
    """``wam4d argv`` exits 2 with ``says`` and leaves everything under ``root`` as it was."""
    before = snapshot(root)
    assert main(argv) == 2, argv
    err = capsys.readouterr().err
    assert says in err and "a stage never writes into its own input" in err, err
    assert snapshot(root) == before, argv  # nothing written


def test_eval_never_writes_into_its_input(tiny_dataset, tmp_path, capsys):
    """Drill 9: an eval output inside the dataset it reads is refused before anything is written."""
    ds = tmp_path / "data" / "dataset"
    shutil.copytree(tiny_dataset, ds)
    refused_writing_nothing(["eval", "rollouts", "--eval.policy=expert", f"--eval.dataset={ds}",
                             f"--eval.output={ds}/eval", "--eval.episodes_per_task=1", "--eval.horizon=8",
                             "--eval.perturbations=[]", "--eval.workers=1", "--eval.videos_per_condition=0"],
                            f"eval.output: {ds}/eval lies inside eval.dataset ({ds})", tmp_path, capsys)


def test_extract_never_writes_into_its_dataset(tiny_dataset, tmp_path, capsys):
    """Drill 9: an extract cache inside the dataset it reads is refused before anything is written."""
    ds = tmp_path / "data" / "dataset"
    shutil.copytree(tiny_dataset, ds)
    refused_writing_nothing(["extract", "--resume", f"--extract.dataset={ds}", f"--extract.output={ds}/cache",
                             "--extract.teacher=random", "--extract.clip_frames=8", "--store.fsync=false"],
                            f"extract.output: {ds}/cache lies inside extract.dataset ({ds})", tmp_path, capsys)


TINY_TRAIN = ["--train.mode=baseline", "--train.preset=tiny", "--train.image_size=32", "--train.patch=8",
              "--train.future_frames=2", "--train.frame_stride=2", "--train.action_chunk=4",
              "--train.steps=2", "--train.batch_size=4", "--train.num_workers=0", "--train.val_windows=8",
              "--train.threads=1", "--train.val_fraction=0.25", "--train.ckpt_every=2",
              "--train.val_every=2", "--train.log_every=2"]


def test_train_never_writes_into_its_dataset(tiny_dataset, tmp_path, capsys):
    """Drill 9: `train --train.dataset=ds --train.output=ds --resume` wrote checkpoints/, tb/ and
    metrics.jsonl into the dataset."""
    ds = tmp_path / "data" / "dataset"
    shutil.copytree(tiny_dataset, ds)
    train = ["train", f"--train.dataset={ds}", *TINY_TRAIN]
    refused_writing_nothing([*train, f"--train.output={ds}", "--resume"],
                            f"train.output: {ds} is train.dataset ({ds})", tmp_path, capsys)
    refused_writing_nothing([*train, f"--train.output={ds}/run"],
                            f"train.output: {ds}/run lies inside train.dataset ({ds})", tmp_path, capsys)
    refused_writing_nothing([*train, f"--train.output={ds.parent}", "--overwrite"],
                            f"train.output: {ds.parent} contains train.dataset ({ds})", tmp_path, capsys)


def test_bench_never_writes_into_the_run_it_measures(tiny_checkpoint, tmp_path):
    """Drill 9: the cost benchmark's output inside the train run it reads is refused first."""
    from wam4d.bench.cost import bench_cost
    from wam4d.config import BenchConfig

    run = tmp_path / "run"
    shutil.copytree(tiny_checkpoint, run)
    before = snapshot(tmp_path)
    cfg = BenchConfig(train_run=str(run), output=str(run / "bench"), modes=("baseline",), warmup_steps=0,
                      block_steps=1, block_warmup=0, blocks=1, memory_steps=1)
    with pytest.raises(Wam4dError, match=f"bench.output: {run}/bench lies inside bench.train_run"):
        bench_cost(cfg)
    assert snapshot(tmp_path) == before
