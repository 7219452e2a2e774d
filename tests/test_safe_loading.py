"""Files from elsewhere are read without running code from them (no pickle beyond tensors)."""

import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from wam4d.errors import Wam4dError

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ("wam4d", "store", "envs", "collect", "extract", "train", "eval", "bench", "compare", "cli")


class Payload:
    """What a tampered file could hold: unpickling it runs ``os.mkdir(flag)``."""

    def __init__(self, flag: Path):
        self.flag = flag

    def __reduce__(self):
        return os.mkdir, (str(self.flag),)


def test_an_init_state_file_that_would_run_code_is_refused(tmp_path):
    """Drill 13: envs/libero_plus.py loaded LIBERO-Plus's .pruned_init files with weights_only=False."""
    from wam4d.envs.libero_plus import load_init_state

    flag = tmp_path / "code_ran"
    bad = tmp_path / "scene.pruned_init"
    torch.save(Payload(flag), bad)
    with pytest.raises(Wam4dError, match=r"scene\.pruned_init: not a LIBERO-Plus initial state that loads "
                                         r"without running code .*posix\.mkdir.*make libero"):
        load_init_state(bad)
    assert not flag.exists()
    torch.save({"state": torch.zeros(3)}, bad)
    with pytest.raises(Wam4dError, match="holds a dict, not a simulator state"):
        load_init_state(bad)
    state = np.linspace(0.0, 1.0, 92)
    torch.save(state.astype(np.int64), bad)
    with pytest.raises(Wam4dError, match="not a LIBERO-Plus initial state .*Int64DType"):
        load_init_state(bad)
    torch.save(state, bad)  # how LIBERO-Plus saved its scenes: a numpy float array
    loaded = load_init_state(bad)
    assert loaded.dtype == np.float64 and np.array_equal(loaded, state)


def test_no_module_unpickles_untrusted_files():
    unsafe = re.compile(r"weights_only\s*=\s*False|pickle\.loads?\(|allow_pickle\s*=\s*True")
    found = [f"{p.relative_to(ROOT)}:{i}" for d in PACKAGE for p in sorted((ROOT / d).rglob("*.py"))
             for i, line in enumerate(p.read_text().splitlines(), 1) if unsafe.search(line)]
    assert found == []
