"""--overwrite deletes only what wam4d marked as that stage's output, never a command's input."""

import json
import shutil

import pytest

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
    trash.mkdir()  # what a kill during an earlier delete leaves
    (trash / "step_0000002.pt").write_bytes(b"x")
    remove_output(run, "train")
    assert not run.exists() and not trash.exists()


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
        assert "is or contains" in err and "an input of this `wam4d extract`" in err
    assert sorted(p.relative_to(dataset) for p in dataset.rglob("*")) == before
    marker = json.loads((dataset / MARKER).read_text())
    assert marker["stage"] == "collect"
