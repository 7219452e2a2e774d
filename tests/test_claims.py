"""The paper's claims know their benchmark: a LIBERO-Plus claim is checked directly only against a
LIBERO-Plus result, a Meta-World one stands in only as a labelled, indirect analogue, and any other
pairing is refused (in the API and in the report's claims table)."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from wam4d import stats
from wam4d.compare.analysis import Analysis
from wam4d.compare.claims import (
    CLAIMS,
    CrossBenchmark,
    Match,
    aligns,
    claims_section,
    match,
    measure,
    result_benchmark,
    simulator,
    verdict,
)
from wam4d.compare.data import load_results
from wam4d.compare.kept import kept_plan
from wam4d.compare.plan import finished_keys, load_experiment
from wam4d.compare.run import build_plan
from wam4d.store.dataset_meta import COLLECT_PROVENANCE

ROOT = Path(__file__).resolve().parents[1]
CLAIM = {c.key: c for c in CLAIMS}
LIBERO_PLUS = [c for c in CLAIMS if c.benchmark == "LIBERO-Plus"]


def test_every_claim_names_the_benchmark_of_its_paper_number():
    assert {k for k, c in CLAIM.items() if c.benchmark == "LIBERO-Plus"} == {"shift_average", "camera",
                                                                             "videopred"}
    assert {k for k, c in CLAIM.items() if c.benchmark == "LIBERO"} == {"in_distribution", "probe_dest",
                                                                        "probe_f2f"}
    assert CLAIM["difference_similarity"].benchmark == "RoboTwin"
    assert CLAIM["not_regularisation"].benchmark == ""  # this experiment's own control, no paper number
    for c in CLAIMS:  # the text shown as "paper" names the same benchmark
        if c.benchmark:
            assert c.benchmark in c.paper, c
            assert c.benchmark == "LIBERO-Plus" or "LIBERO-Plus" not in c.paper, c


def test_claims_refuse_a_cross_benchmark_match():
    for c in LIBERO_PLUS:
        assert match(c, "LIBERO-Plus").direct and match(c, "LIBERO-Plus").label == ""
        analogue = match(c, "Meta-World perturbations")
        assert not analogue.direct and analogue.label == "Meta-World analogue, indirect"
        for other in ("LIBERO", "Meta-World", ""):  # clean results, or of an unknown benchmark
            with pytest.raises(CrossBenchmark, match="neither that benchmark nor a declared analogue"):
                match(c, other)
        with pytest.raises(CrossBenchmark, match="never a direct check"):
            Match(c, "Meta-World perturbations", direct=True)
    for key in ("in_distribution", "probe_dest"):  # a clean LIBERO claim is no perturbed result's
        with pytest.raises(CrossBenchmark):
            match(CLAIM[key], "LIBERO-Plus")
        with pytest.raises(CrossBenchmark):
            match(CLAIM[key], "Meta-World perturbations")
        assert match(CLAIM[key], "Meta-World").label == "Meta-World analogue, indirect"
    with pytest.raises(CrossBenchmark):  # a same-benchmark result is never called indirect either
        Match(CLAIM["camera"], "LIBERO-Plus", direct=False)
    assert match(CLAIM["not_regularisation"], "Meta-World perturbations").direct


def test_the_result_benchmark_follows_simulator_and_condition():
    video, shift, probe = CLAIM["videopred"], CLAIM["shift_average"], CLAIM["probe_f2f"]
    assert result_benchmark(video, "libero", ("camera",)) == "LIBERO-Plus"
    assert result_benchmark(video, "metaworld", ("camera",)) == "Meta-World perturbations"
    # without perturbations video prediction is measured clean: not LIBERO-Plus, so refused
    assert result_benchmark(video, "libero", ()) == "LIBERO"
    with pytest.raises(CrossBenchmark):
        match(video, result_benchmark(video, "libero", ()))
    assert result_benchmark(shift, "libero", ()) == "LIBERO-Plus"
    assert result_benchmark(probe, "libero", ("camera",)) == "LIBERO"  # probes read clean windows
    assert result_benchmark(probe, "", ()) == ""


def test_indirect_verdicts_say_so_and_direct_ones_do_not():
    claim = CLAIM["shift_average"]  # paper: +8.8 points on LIBERO-Plus
    up = stats.Difference(0.05, 0.01, 0.09, 0.01, 3, 200, "x")
    wide = stats.Difference(0.0, -0.2, 0.2, 0.8, 3, 200, "x")
    direct, indirect = match(claim, "LIBERO-Plus"), match(claim, "Meta-World perturbations")
    assert verdict(up, claim, direct) == "**supports** the direction (Δ +5 vs the paper's +8.8 points)"
    assert verdict(up, claim, indirect) == ("Meta-World analogue, indirect: **supports** the direction "
                                            "(Δ +5 here vs the paper's +8.8 points on LIBERO-Plus)")
    assert verdict(wide, claim, indirect).startswith("Meta-World analogue, indirect: cannot resolve")
    assert "(+8.8 points on LIBERO-Plus) is inside it too" in verdict(wide, claim, indirect)
    assert "analogue" not in verdict(wide, claim, direct)
    with pytest.raises(ValueError, match="the match is of claim"):
        verdict(up, CLAIM["camera"], direct)


def test_an_experiment_knows_its_simulator(tmp_path):
    plan = build_plan(load_experiment(ROOT / "experiments" / "metaworld_cpu_v2.yaml"))
    assert simulator(plan) == "metaworld"
    assert simulator(build_plan(load_experiment(ROOT / "experiments" / "libero_gpu.yaml"))) == "libero"
    # a given dataset: its collect provenance says (older Meta-World datasets: `source`)
    given = dataclasses.replace(plan, exp=dataclasses.replace(plan.exp, dataset=str(tmp_path)),
                                dataset=str(tmp_path))
    assert simulator(given) == ""  # no provenance: unknown, so every paper claim is refused
    (tmp_path / COLLECT_PROVENANCE).parent.mkdir(parents=True)
    for record, sim in (({"benchmark": "libero"}, "libero"), ({"source": "metaworld"}, "metaworld")):
        (tmp_path / COLLECT_PROVENANCE).write_text(json.dumps(record))
        assert simulator(given) == sim


def _section(exp):
    """The claims table of the committed v2 study, read back from its record for ``exp``."""
    plan = kept_plan(exp, stale=1)
    state = {"started": {}, **json.loads((exp.results_dir / "data" / "state.json").read_text())}
    a = Analysis(plan, load_results(plan, finished_keys(plan, state)))
    return a, claims_section(a, True)


def _rows(section, claim):
    return [[c.strip() for c in x.strip("|").split("|")] for x in section.splitlines()
            if x.startswith(f"| {claim.text} |")]


def test_the_report_labels_analogues_and_refuses_a_clean_result_for_a_libero_plus_claim():
    exp = load_experiment(ROOT / "experiments" / "metaworld_cpu_v2.yaml",
                          results_dir=ROOT / "results" / "metaworld_cpu_v2" / "study")
    _, section = _section(exp)
    video = _rows(section, CLAIM["videopred"])
    assert len(video) == 3 and all(r[2] == "Meta-World perturbations (indirect)" for r in video)
    assert all(r[5].startswith("Meta-World analogue, indirect: cannot resolve") for r in video)
    own = _rows(section, CLAIM["not_regularisation"])
    assert own and all(r[2] == "Meta-World perturbations" and "analogue" not in r[5] for r in own)
    assert _rows(section, CLAIM["difference_similarity"])[0][2] == "Meta-World (indirect)"

    # the same data evaluated clean only: video prediction is then a clean Meta-World result, which
    # would have been judged against the LIBERO-Plus number; it is refused instead (one row, no Δ)
    a, section = _section(dataclasses.replace(exp, perturbations=()))
    d, _ = measure(a, CLAIM["videopred"], "geometric")
    assert d is not None and np.isfinite(d.mean)  # there is a number to (mis)judge
    video = _rows(section, CLAIM["videopred"])
    assert len(video) == 1, video
    assert video[0][2] == "Meta-World (refused)" and video[0][3:5] == ["–", "–"]
    assert video[0][5].startswith("**not checked**: claim 'videopred' is about LIBERO-Plus; the result "
                                  "is Meta-World, neither that benchmark nor a declared analogue")
    assert "supports" not in video[0][5] and "contradicts" not in video[0][5]
    assert _rows(section, CLAIM["probe_dest"])[0][2] == "Meta-World (indirect)"


def test_an_arm_that_aligns_nothing_is_not_judged_against_the_claims():
    """The v3 recipe sets LeRobot's Diffusion Policy beside the unaligned WAM: a difference between
    them says nothing about alignment, so no claim row compares them (the v2 study's aligned and
    null arms keep theirs)."""
    v2 = load_experiment(ROOT / "experiments" / "metaworld_cpu_v2.yaml")
    assert [aligns(v2, x) for x in ("baseline", "geometric", "shuffled")] == [False, True, True]
    exp = load_experiment(ROOT / "experiments" / "metaworld_cpu_v3_recipe.yaml")
    assert not aligns(exp, "lerobot_dp") and not aligns(exp, "bf16_compiled")
    plan = build_plan(exp)
    state = json.loads((exp.results_dir / "data" / "state.json").read_text())
    a = Analysis(plan, load_results(plan, finished_keys(plan, state)))
    assert "lerobot_dp" in a.others and a.seeds(a.res.suite, "lerobot_dp")  # its runs are there
    section = claims_section(a, True)
    assert "`lerobot_dp` − `baseline`" not in section
    assert "are not compared with the claims: `lerobot_dp`, `bf16_compiled`." in section
    _, v2_section = _section(load_experiment(
        ROOT / "experiments" / "metaworld_cpu_v2.yaml",
        results_dir=ROOT / "results" / "metaworld_cpu_v2" / "study"))
    assert "`geometric` − `baseline`" in v2_section and "not compared with the claims" not in v2_section
