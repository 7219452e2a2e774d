"""OpenMP threads wait passively, so a wam4d job shares its cores (results/bench_shared)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

PROBE = ("import os, multiprocessing as mp\n"
         "{first}"
         "import wam4d\n"
         "from wam4d.threads import wait_policy_warning\n"
         "def child(q):\n    q.put(os.environ.get('OMP_WAIT_POLICY'))\n"
         "if __name__ == '__main__':\n"
         "    ctx = mp.get_context('spawn'); q = ctx.Queue(); p = ctx.Process(target=child, args=(q,))\n"
         "    p.start(); spawned = q.get(); p.join()\n"
         "    print(os.environ.get('OMP_WAIT_POLICY'), wam4d.LATE_WAIT_POLICY, spawned, sep='|')\n"
         "    print(wait_policy_warning())\n")


def _probe(tmp_path, first: str = "", **env: str) -> tuple[list[str], str]:
    script = tmp_path / "probe.py"
    script.write_text(PROBE.format(first=first))
    base = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, str(script)], env={**base, **env}, capture_output=True,
                         text=True, check=True).stdout.splitlines()
    return out[0].split("|"), out[1]


def test_importing_wam4d_makes_openmp_wait_passively_in_every_process_it_starts(tmp_path):
    (policy, late, spawned), warning = _probe(tmp_path)
    assert (policy, late, spawned) == ("PASSIVE", "False", "PASSIVE")  # workers and ranks inherit it
    assert warning == "None"


def test_a_users_wait_policy_is_kept_and_named(tmp_path):
    (policy, late, spawned), warning = _probe(tmp_path, OMP_WAIT_POLICY="ACTIVE")
    assert (policy, late, spawned) == ("ACTIVE", "False", "ACTIVE")
    assert "OMP_WAIT_POLICY=ACTIVE" in warning and "bench_shared" in warning


def test_torch_loaded_before_wam4d_is_reported_as_too_late(tmp_path):
    (policy, late, _), warning = _probe(tmp_path, first="import torch\n")
    assert late == "True"  # the runtime read the environment before wam4d could set it
    assert "imported before wam4d" in warning and "OMP_WAIT_POLICY=PASSIVE" in warning


def test_each_benchmark_row_gets_its_own_wait_policy(monkeypatch):
    """benchmarks/bench_shared.py: a row's child must not inherit the PASSIVE policy that the
    benchmark's own process took on when it imported wam4d to build its inputs."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_shared

    monkeypatch.setenv("OMP_WAIT_POLICY", "PASSIVE")
    monkeypatch.setenv("GOMP_SPINCOUNT", "7")
    spin, passive = bench_shared.child_env("spin"), bench_shared.child_env("passive")
    assert "OMP_WAIT_POLICY" not in spin and "GOMP_SPINCOUNT" not in spin
    assert "OMP_WAIT_POLICY" not in passive  # the child's own `import wam4d` sets it
    assert bench_shared.child_env("spincount:1000")["GOMP_SPINCOUNT"] == "1000"
    with pytest.raises(SystemExit, match="unknown policy 'spinning'"):
        bench_shared.child_env("spinning")
