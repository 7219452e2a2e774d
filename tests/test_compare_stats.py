"""Statistics of ``wam4d compare`` on synthetic outcomes with a known difference, and the
experiment file: validation errors, shared caches, fingerprints that redo only what changed."""

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from wam4d import stats
from wam4d.compare.claims import CLAIMS, _detectable, match, verdict
from wam4d.compare.plan import load_experiment, step_status
from wam4d.compare.run import build_plan, load_state
from wam4d.configtools import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def synthetic(rng, p_control, p_arm, seeds=3, tasks=4, per_task=100, seed_sd=0.0):
    """Paired Bernoulli outcomes: a shared per-episode difficulty makes the pairing matter."""
    e = tasks * per_task
    difficulty = rng.normal(0, 1.0, size=e)
    strata = np.repeat(np.arange(tasks), per_task)

    def draw(p):
        shift = rng.normal(0, seed_sd, size=(seeds, 1))
        logit = math.log(p / (1 - p)) + difficulty[None] + shift
        return (rng.random((seeds, e)) < 1 / (1 + np.exp(-logit))).astype(float)

    return draw(p_arm), draw(p_control), strata


def true_difference(p_control, p_arm, rng, n=400_000):
    d = rng.normal(0, 1.0, size=n)

    def rate(p):
        return float(np.mean(1 / (1 + np.exp(-(math.log(p / (1 - p)) + d)))))

    return rate(p_arm) - rate(p_control)


def test_paired_bootstrap_interval_contains_the_known_difference():
    rng = np.random.default_rng(0)
    truth = true_difference(0.35, 0.6, rng)
    arm, control, strata = synthetic(rng, 0.35, 0.6)
    d = stats.paired_bootstrap(arm, control, strata, n_boot=2000, seed=1)
    assert d.lo < truth < d.hi, (d, truth)
    assert d.distinguishable and d.verdict() == "higher" and d.p < 0.01
    # no difference: the interval holds zero and the verdict says so
    arm, control, strata = synthetic(rng, 0.5, 0.5)
    d0 = stats.paired_bootstrap(arm, control, strata, n_boot=2000, seed=1)
    assert d0.lo < 0 < d0.hi and d0.verdict() == "not distinguishable from 0"


def test_paired_bootstrap_coverage_is_near_nominal():
    rng = np.random.default_rng(5)
    truth = true_difference(0.4, 0.5, rng)
    hits = 0
    reps = 120
    for i in range(reps):
        arm, control, strata = synthetic(rng, 0.4, 0.5, per_task=40)
        d = stats.paired_bootstrap(arm, control, strata, n_boot=400, seed=i)
        hits += d.lo <= truth <= d.hi
    assert 0.86 <= hits / reps <= 1.0, hits / reps


def test_seed_variance_widens_the_interval():
    """Resampling training seeds: a seed-level effect on the arm widens the interval."""
    rng = np.random.default_rng(2)
    a0, c0, s0 = synthetic(rng, 0.4, 0.5, seed_sd=0.0)
    a1, c1, s1 = synthetic(rng, 0.4, 0.5, seed_sd=1.0)
    w0 = stats.paired_bootstrap(a0, c0, s0, n_boot=1000).hi - stats.paired_bootstrap(a0, c0, s0, n_boot=1000).lo
    w1 = stats.paired_bootstrap(a1, c1, s1, n_boot=1000).hi - stats.paired_bootstrap(a1, c1, s1, n_boot=1000).lo
    assert w1 > 1.5 * w0, (w0, w1)


def synthetic_studies(rng, n, seeds, seed_sd, rates=(0.7, 0.4), per_task=50):
    """``n`` two-arm studies [n, arm, seed, episode] with a true difference of 0: two tasks of
    ``per_task`` episodes whose difficulty every arm and seed shares (the same scenes), and a
    per-arm, per-seed shift of the success probability with SD ``seed_sd`` points."""
    base = np.repeat(np.log(np.array(rates) / (1 - np.array(rates))), per_task)
    p = 1 / (1 + np.exp(-(base + rng.normal(0, 1.0, size=(n, 1, 1, base.size)))))
    p = np.clip(p + rng.normal(0, seed_sd / 100, size=(n, 2, seeds, 1)), 0, 1)
    return (rng.random((n, 2, seeds, base.size)) < p).astype(np.float64)


@pytest.mark.parametrize("seeds", [3, 5, 10])
@pytest.mark.parametrize("seed_sd", [0, 5, 15])
def test_the_primary_interval_covers_at_few_seeds(seeds, seed_sd):
    """Coverage of the 95 % paired t over seed means (S - 1 df), 4000 simulated studies per
    cell, 100 episodes per seed, true difference 0. Measured (this generator, these seeds):

    ============  ==================  ==================  ==================
    seed SD       S = 3               S = 5               S = 10
    ============  ==================  ==================  ==================
    0 points      t 95.0, boot 99.6   t 94.5, boot 99.7   t 94.8, boot 99.9
    5 points      t 94.5, boot 96.8   t 95.5, boot 98.1   t 94.7, boot 98.4
    15 points     t 94.9, boot 84.1   t 94.7, boot 88.8   t 95.4, boot 94.3
    ============  ==================  ==================  ==================

    "boot" is the crossed bootstrap this interval replaced (``paired_bootstrap``, 1000 draws,
    the first 1000 studies of each cell): too narrow where the seed term dominates (as in
    results/metaworld_cpu_v2) and too wide where it is absent (it counts the episode noise
    twice, through its rows and its columns).
    """
    rng = np.random.default_rng(1000 * seeds + seed_sd)
    y = synthetic_studies(rng, 4000, seeds, seed_sd)
    m = (y[:, 0] - y[:, 1]).mean(axis=-1)                    # [study, seed] mean differences
    half = stats.t_quantile(0.975, seeds - 1) * m.std(axis=1, ddof=1) / math.sqrt(seeds)
    lo, hi = m.mean(axis=1) - half, m.mean(axis=1) + half
    for i in range(5):  # the vectorised interval is the library's
        d = stats.seed_t(y[i, 0], y[i, 1])
        assert (d.lo, d.hi, d.df) == (pytest.approx(lo[i]), pytest.approx(hi[i]), seeds - 1)
    coverage = float(np.mean((lo <= 0) & (0 <= hi)))
    assert 0.93 <= coverage <= 0.97, coverage


def test_seed_t_ignores_missing_episodes_and_gives_no_interval_from_one_seed():
    arm = np.array([[1.0, 1.0, np.nan, 0.0], [1.0, 0.0, 1.0, 1.0], [0.0, 1.0, 1.0, 1.0]])
    control = np.array([[0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0], [0.0, 1.0, 0.0, 1.0]])
    d = stats.seed_t(arm, control)
    means = [1 / 3, 1 / 4, 1 / 4]
    assert d.mean == pytest.approx(np.mean(means)) and d.df == 2 and d.n_units == 4
    half = stats.t_quantile(0.975, 2) * np.std(means, ddof=1) / math.sqrt(3)
    assert (d.lo, d.hi) == (pytest.approx(d.mean - half), pytest.approx(d.mean + half))
    one = stats.seed_t(arm[:1], control[:1])
    assert math.isnan(one.lo) and not one.distinguishable and one.mean == pytest.approx(1 / 3)


def test_missing_episodes_are_ignored_and_shapes_checked():
    arm = np.array([[1.0, 1.0, np.nan, 0.0]])
    control = np.array([[0.0, 1.0, 1.0, 0.0]])
    d = stats.paired_bootstrap(arm, control, n_boot=300)
    assert d.mean == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match="seeds, episodes"):
        stats.paired_bootstrap(np.zeros((2, 3)), np.zeros((3, 2)))


def test_t_interval_and_holm():
    assert stats.t_quantile(0.975, 2) == pytest.approx(4.302652729749464, abs=1e-6)
    assert stats.t_cdf(1.0, 1) == pytest.approx(0.75, abs=1e-9)  # Cauchy: 1/2 + atan(1)/pi
    d = stats.paired_t(np.array([0.5, 0.6, 0.7]), np.array([0.4, 0.4, 0.4]))
    assert d.mean == pytest.approx(0.2)
    half = 4.302652729749464 * 0.1 / math.sqrt(3)
    assert (d.lo, d.hi) == pytest.approx((0.2 - half, 0.2 + half))
    assert not d.distinguishable  # three seeds: half-width 0.248 > 0.2
    tight = stats.paired_t(np.array([0.52, 0.5, 0.54]), np.array([0.4, 0.4, 0.4]))
    assert tight.distinguishable and tight.lo > 0 and tight.p < 0.05
    one = stats.paired_t(np.array([0.5]), np.array([0.4]))
    assert not one.distinguishable and math.isnan(one.lo)
    assert stats.holm([0.01, 0.04, 0.03, 0.5]) == [True, False, False, False]
    assert stats.holm([0.001, 0.01, float("nan")]) == [True, True, False]


def test_t_quantile_and_wilson_match_textbook_values():
    """Closed forms: t with 1 df is Cauchy, t with 2 df has F(t) = 1/2 + t / (2 sqrt(2 + t^2))."""
    a = 0.95  # 2 q - 1 for q = 0.975
    assert stats.t_quantile(0.975, 2) == pytest.approx(a * math.sqrt(2 / (1 - a * a)), abs=1e-9)
    assert stats.t_quantile(0.975, 2) == pytest.approx(4.302652729749464, abs=1e-9)
    assert stats.t_quantile(0.975, 1) == pytest.approx(math.tan(math.pi * 0.475), abs=1e-9)
    assert stats.t_quantile(0.025, 2) == pytest.approx(-4.302652729749464, abs=1e-9)
    assert stats.t_cdf(2.0, 2) == pytest.approx(0.5 + 2.0 / (2 * math.sqrt(6.0)), abs=1e-9)
    lo, hi = stats.rate_interval(83, 100)
    assert (lo, hi) == (pytest.approx(0.7445, abs=1e-4), pytest.approx(0.8911, abs=1e-4))
    lo, hi = stats.rate_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    assert stats.rate_interval(10, 10)[1] == 1.0 and stats.rate_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="outside"):
        stats.rate_interval(3, 2)
    with pytest.raises(ValueError, match="degrees of freedom"):
        stats.t_quantile(0.9, 0)


def test_detectable_differences():
    """80 % power at the 5 % level: the effect must lie z_0.975 + z_0.8 = 2.80 standard errors out
    with a normal estimate; with t at 4 df (5 seeds) ≈ 3.76 (noncentral t)."""
    # two arms near 50 % with 100 episodes each: SE of the difference sqrt(2 * 0.25 / 100) = 0.0707
    assert stats.minimal_detectable(0.5, 100) == pytest.approx(2.8016 * math.sqrt(0.005), abs=1e-3)
    assert stats.minimal_detectable(0.99, 100) == stats.minimal_detectable(0.95, 100)  # clipped
    # an interval of half-width 0.1 is 1.96 SE (normal): detectable 0.1 * 2.8016 / 1.96
    assert stats.detectable_from_interval(-0.1, 0.1) == pytest.approx(0.14294, abs=1e-4)
    assert stats.detectable_from_interval(0.3, 0.5) == pytest.approx(0.14294, abs=1e-4)  # width only
    assert math.isnan(stats.detectable_from_interval(float("nan"), 0.1))
    assert stats.detectable(1.0, 4) == pytest.approx(3.761, abs=1e-3)
    # at 4 df a half-width of t_0.975(4) SE: the same 3.76 SE
    assert stats.detectable_from_interval(-2.776445, 2.776445, 4) == pytest.approx(3.761, abs=1e-3)
    assert stats.t_power(stats.detectable(1.0, 4), 1.0, 4) == pytest.approx(0.8, abs=1e-6)
    assert stats.t_power(0.0, 1.0, 4) == pytest.approx(0.05, abs=1e-9)  # the test's size
    # far in the tail scipy's noncentral t gives nan; the quadrature that replaces it agrees
    assert stats._t_power_quad(2.776445, 4, 3.0) == pytest.approx(stats.t_power(3.0, 1.0, 4), abs=1e-7)
    se = math.sqrt(0.183 ** 2 / 100 / 3)  # v1's perturbed average at 3 seeds: nct.sf is nan here
    crit = stats.t_quantile(0.975, 2)
    assert stats.t_power(0.088, se, 2) == pytest.approx(stats._t_power_quad(crit, 2, 0.088 / se))
    assert 0.96 < stats.t_power(0.088, se, 2) < 0.97


def test_seeds_needed_uses_t_and_the_components_split_the_variance():
    """The v2 study's figures (issue 33): SD 14.7 of the seed-level difference needs 24 seeds to
    detect 8.8 points at 80 % power with t (22 with the normal approximation), 18.6 needs 38."""
    assert stats.seeds_needed(8.8, 14.7 ** 2) == 24
    assert stats.seeds_needed(8.8, 18.6 ** 2) == 38
    assert stats.seeds_needed(8.8, 0.0) == 2 and stats.seeds_needed(1e-6, 1.0, limit=50) == 51
    lo, hi = stats.sd_interval(10.0, 4)
    assert (lo, hi) == (pytest.approx(5.991, abs=1e-3), pytest.approx(28.735, abs=1e-3))
    # a known seed term and episode noise come back from their components
    rng = np.random.default_rng(3)
    arm = rng.normal(0, 2.0, (400, 1)) + rng.normal(0, 5.0, (400, 50))
    c = stats.variance_components(arm, np.zeros_like(arm))
    assert c.n_seeds == 400 and c.n_units == 50
    assert c.seed_sd == pytest.approx(2.0, rel=0.1) and c.episode_sd == pytest.approx(5.0, rel=0.02)
    assert c.seed_mean_var(50) == pytest.approx(c.seed_mean_sd ** 2, rel=1e-9)


def test_claim_verdicts_read_the_interval():
    claim = next(c for c in CLAIMS if c.key == "shift_average")  # paper: +8.8 points
    m = match(claim, "LIBERO-Plus")  # its own benchmark (tests/test_claims.py: the others)
    up = stats.Difference(0.05, 0.01, 0.09, 0.01, 3, 200, "x")
    down = stats.Difference(-0.05, -0.09, -0.01, 0.01, 3, 200, "x")
    small = stats.Difference(0.0, -0.03, 0.04, 0.8, 3, 200, "x")
    wide = stats.Difference(0.0, -0.2, 0.2, 0.8, 3, 200, "x")
    assert verdict(up, claim, m).startswith("**supports**")
    assert verdict(down, claim, m).startswith("**contradicts**")
    assert "excludes an effect as large as the paper's" in verdict(small, claim, m)
    assert "is inside it too" in verdict(wide, claim, m)
    assert verdict(None, claim, m) == "not measured yet"
    floor = stats.Difference(0.0, 0.0, 0.0, 1.0, 2, 10, "x")  # both arms 0/10 on every seed
    assert "no width" in verdict(floor, claim, m) and "excludes" not in verdict(floor, claim, m)
    assert _detectable(floor, claim) == "no interval to size the design from"  # not "≈ 0 points"
    assert _detectable(small, claim).endswith("≈ 5 points")  # half-width 3.5 points x 1.43


# -- the experiment file -------------------------------------------------------------

BASE = {"name": "t", "work_dir": "W", "results_dir": "R",
        "arms": [{"name": "baseline", "overrides": {"train.mode": "baseline"}},
                 {"name": "geo", "overrides": {"extract.teacher": "geometric"}},
                 {"name": "geo_official", "overrides": {"train": {"align": {"variant": "official_fastwam"}}}},
                 {"name": "oracle", "overrides": {"extract": {"teacher": "oracle"}}}],
        "control": "baseline", "seeds": [0, 1], "conditions": {"perturbations": ["camera"], "level": 2},
        "analyses": ["probe"], "reference": {"teacher": "oracle"}}


def write(tmp_path, doc, name="exp.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize("change, message", [
    ({"colour": 1}, "unknown key(s) colour"),
    ({"arms": [{"name": "a"}]}, "at least two arms"),
    ({"control": "nope"}, "control: 'nope' is not an arm"),
    ({"seeds": [0, 0]}, "distinct non-negative integers"),
    ({"conditions": {"perturbations": ["wind"]}}, "'wind' is not one of"),
    ({"base": {"train": {"seed": 3}}}, "train.seed is set by the experiment plan"),
    ({"base": {"train": {"output": "x"}}}, "train.output is set by the experiment plan"),
    ({"base": {"eval": {"suite": ["camera"]}}}, "eval.suite is set by the experiment plan"),
    ({"arms": [{"name": "a"}, {"name": "b", "overrides": {"collect.episodes_per_task": 3}}]},
     "arms[1] (b): collect.episodes_per_task is shared by every arm"),
    ({"arms": [{"name": "a"}, {"name": "b", "overrides": {"eval": {"seed": 7}}}]},
     "eval.seed is shared by every arm"),
    ({"arms": [{"name": "a"}, {"name": "b", "overrides": {"train.stepz": 3}}]}, "unknown key(s) stepz"),
    ({"arms": [{"name": "a"}, {"name": "b", "overrides": {"trian.steps": 3}}]}, "'trian' is not a section"),
    ({"arms": [{"name": "a"}, {"name": "b", "overrides": {"bench.blocks": 3}}]}, "section(s) bench cannot"),
    ({"arms": [{"name": "a"}, {"name": "b b"}]}, "use letters, digits and '_'"),
    ({"arms": [{"name": "a"}, {"name": "b", "own_null": "c"}]}, "arm b: own_null 'c' is not another arm (a)"),
    ({"arms": [{"name": "a"}, {"name": "b", "own_null": "b"}]}, "arm b: own_null 'b' is not another arm"),
    ({"arms": [{"name": "a", "own_null": "b"}, {"name": "b", "own_null": "a"}]}, "names a null of its own"),
    ({"arms": [{"name": "a"}, {"name": "b", None: "a"}]}, "unknown key(s) None; an arm has name, about"),
    ({"primary": {"contrasts": ["geo - nope"]}}, "'geo - nope' is not 'ARM - OTHER'"),
    ({"primary": {"contrasts": ["geo - geo"]}}, "'geo - geo' is not 'ARM - OTHER'"),
    ({"primary": {"contrasts": ["geo - baseline", "geo - baseline"]}}, "names a contrast twice"),
    ({"primary": {"condition": "light", "contrasts": ["geo - baseline"]}},
     "primary.condition: 'light' is not one of clean, camera, average"),
    ({"primary": {"contrasts": []}}, "primary.contrasts: a list of 'ARM - OTHER'"),
    ({"primary": {"contrast": ["geo - baseline"]}}, "primary: a mapping with condition and contrasts"),
])
def test_bad_experiment_files_name_the_field(tmp_path, change, message):
    doc = {**BASE, **change}
    if "control" not in change and doc["arms"] is not BASE["arms"]:
        doc["control"] = doc["arms"][0]["name"]
    path = write(tmp_path, doc)
    with pytest.raises(ConfigError) as err:
        load_experiment(path)
    assert message in str(err.value) and str(path) in str(err.value)


def test_plan_shares_caches_and_redoes_only_what_changed(tmp_path, tiny_dataset):
    doc = {**BASE, "dataset": str(tiny_dataset), "work_dir": str(tmp_path / "w")}
    exp = load_experiment(write(tmp_path, doc))
    plan = build_plan(exp)
    extracts = [s for s in plan.steps if s.kind == "extract"]
    # geo and geo_official share the geometric cache; the oracle cache is also the reference
    assert sorted(s.section.teacher for s in extracts) == ["geometric", "oracle"]
    trains = {(s.arm, s.seed): s for s in plan.steps if s.kind == "train"}
    assert trains[("baseline", 0)].section.cache == ""
    assert trains[("geo", 0)].section.cache == trains[("geo_official", 0)].section.cache
    assert trains[("geo", 1)].section.seed == 1
    assert len(plan.steps) == 2 + 4 * 2 * 3  # extracts + arms x seeds x (train, suite, probe)
    evals = [s.section for s in plan.steps if s.kind == "suite"]
    assert len({(e.seed, e.episodes_per_task, e.suite, e.level) for e in evals}) == 1

    # pretend every step finished, then change one arm and the episode count
    state = load_state(tmp_path / "w")
    for s in plan.steps:
        state["started"][s.key] = s.full
        state["steps"][s.key] = {"fingerprint": s.fingerprint, "grow": s.grow, "seconds": 1.0}
    assert all(step_status(s, state) == "done" for s in plan.steps)
    doc["arms"][1] = {"name": "geo", "overrides": {"extract.teacher": "geometric",
                                                   "train.align.lambda_dest": 0.05}}
    doc["base"] = {"eval": {"episodes_per_task": 30}}
    changed = build_plan(load_experiment(write(tmp_path, doc)))
    status = {s.key: step_status(s, state) for s in changed.steps}
    assert status["train/geo/s0"] == "fresh" and status["probe/geo/s1"] == "fresh"
    assert status["train/baseline/s0"] == status["train/oracle/s1"] == "done"
    assert status["probe/oracle/s0"] == "done"  # probes do not depend on the episode count
    # more evaluation episodes: a resume that adds episodes, not a fresh evaluation
    assert status["suite/baseline/s0"] == status["suite/oracle/s1"] == "resume"
    assert {k for k, v in status.items() if k.startswith("extract")} and all(
        v == "done" for k, v in status.items() if k.startswith("extract"))


@pytest.mark.parametrize("name", ["metaworld_cpu.yaml", "paper_gpu.yaml", "libero_gpu.yaml"])
def test_shipped_experiments_resolve(name, tmp_path):
    exp = load_experiment(ROOT / "experiments" / name)
    assert len(exp.seeds) >= 3 and exp.control in [a.name for a in exp.arms]
    assert {"method", "random_control"} <= set(exp.roles)
    assert len(exp.perturbations) == 7
    doc = yaml.safe_load((ROOT / "experiments" / name).read_text())
    assert doc["base"]["eval"]["episodes_per_task"] >= 50


def test_a_shuffled_arm_reads_its_sibling_teachers_cache(tmp_path, tiny_dataset):
    shuffled = {"name": "null", "overrides": {"extract": {"teacher": "shuffled", "clip_frames": 16, "teacher_args": {
        "source_teacher": "oracle", "mode": "episode", "seed": 0}}}}
    oracle = {"name": "oracle", "overrides": {"extract": {"teacher": "oracle", "clip_frames": 16}}}
    doc = {**BASE, "dataset": str(tiny_dataset), "work_dir": str(tmp_path / "w"),
           "arms": [BASE["arms"][0], shuffled, oracle], "reference": {"teacher": "oracle", "clip_frames": 16}}
    plan = build_plan(load_experiment(write(tmp_path, doc)))
    extracts = [s for s in plan.steps if s.kind == "extract"]
    assert [s.section.teacher for s in extracts] == ["oracle", "shuffled"]  # the source first, once
    source = extracts[0].output
    assert extracts[1].section.teacher_args == {"source": source, "mode": "episode", "seed": 0}
    trains = {s.arm: s.section.cache for s in plan.steps if s.kind == "train" and s.seed == 0}
    assert trains["oracle"] == source and trains["null"] == extracts[1].output
    for step in extracts:  # the steps run as the plan has them
        step.action(False, False)
    from wam4d.store.cache import FeatureCache

    null = FeatureCache.open(extracts[1].output)
    assert null.provenance["teacher"]["source"]["fingerprint"] == FeatureCache.open(source).fingerprint
    # a changed source setting changes the null's fingerprint too
    doc["arms"][2]["overrides"]["extract"]["teacher_args"] = {"max_depth": 50.0}
    shuffled["overrides"]["extract"]["teacher_args"]["source_teacher_args"] = {"max_depth": 50.0}
    again = build_plan(load_experiment(write(tmp_path, doc)))
    redone = [s for s in again.steps if s.kind == "extract"]
    assert redone[1].fingerprint != extracts[1].fingerprint and redone[1].output != extracts[1].output


def test_video_arms_are_compared_on_their_margin_over_copying():
    from wam4d.compare.data import Results, _typed, video_value

    row = _typed({"condition": "clean", "task": "t", "episode": "0", "seed": "1", "pairs": "4",
                  "psnr": "27.5", "copy_psnr": "28.0", "ssim": "0.9", "copy_ssim": "0.9"})
    assert row["psnr_margin"] == pytest.approx(-0.5)
    assert video_value(Results({}, {}, {}, videopred={"a-s0": [row]})) == "psnr_margin"
    old = _typed({"condition": "clean", "task": "t", "episode": "0", "seed": "1", "pairs": "4",
                  "psnr": "27.5", "copy_psnr": "", "ssim": "0.9", "copy_ssim": ""})
    assert video_value(Results({}, {}, {}, videopred={"a-s0": [row], "b-s0": [old]})) == "psnr"  # kept before copy


def test_an_arm_keeps_its_colour_in_every_plot(tmp_path):
    """Colours follow the experiment's arm order, not which arms happen to have data: the
    forest plot (which leaves out the control) and the bars agree with the training curves."""
    from matplotlib.colors import to_rgb
    from matplotlib.image import imread

    from wam4d.compare.plots import arm_colour
    from wam4d.figures import bar_plot

    arms = ["baseline", "geometric", "oracle", "shuffled"]
    assert len({to_rgb(arm_colour(a, arms)) for a in arms}) == 4
    # a bar chart with only the oracle drawn still paints it in the oracle's colour
    path = bar_plot({"oracle": {"clean": 1.0}}, ["clean"], tmp_path / "bars.png",
                    colours={"oracle": arm_colour("oracle", arms)})
    img = imread(path)[..., :3]
    want = np.array(to_rgb(arm_colour("oracle", arms)))
    assert (np.abs(img - want).max(axis=-1) < 0.02).sum() > 500


def _row(text, contrast, condition):
    line = next(x for x in text.splitlines() if x.startswith(f"| {contrast} | {condition} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_power_from_the_v2_study(capsys):
    """``--power-from`` on the committed v2 study: the seed-level SDs, and the seeds that t needs
    to detect the paper's +8.8 points (24 for the oracle, 38-39 for the method and the null)."""
    from wam4d.cli.commands import main

    study = ROOT / "results" / "metaworld_cpu_v2" / "study"
    assert main(["compare", str(ROOT / "experiments" / "metaworld_cpu_v2.yaml"), "--power-from",
                 str(study)]) == 0
    out = capsys.readouterr().out
    oracle = _row(out, "oracle − baseline", "average")
    assert oracle[2:5] == ["5", "+2.7", "14.7 [8.8, 42.3]"] and oracle[8] == "24"
    assert _row(out, "geometric − baseline", "average")[8] == "38"
    assert _row(out, "shuffled − baseline", "average")[8] == "39"
    # the seed term dominates: unlimited episodes barely help, and 5 seeds never get there
    assert int(oracle[10]) >= 20 and oracle[11].startswith("none")
    null = _row(out, "oracle − shuffled", "average")  # the tightest contrast
    assert null[4].startswith("6.0 [") and int(null[8]) <= 6
    assert "WARNING" not in out and "to detect 8.8 points" in out
    # an effect twice as large needs about a quarter of the seeds
    assert main(["compare", str(ROOT / "experiments" / "metaworld_cpu_v2.yaml"), "--power-from",
                 str(study), "--effect", "17.6"]) == 0
    assert 6 <= int(_row(capsys.readouterr().out, "oracle − baseline", "average")[8]) <= 8


def test_power_from_a_one_seed_pilot_warns(capsys):
    from wam4d.cli.commands import main

    pilot = ROOT / "results" / "metaworld_cpu_v2" / "pilot"
    assert main(["compare", str(ROOT / "experiments" / "metaworld_cpu_v2.yaml"), "--power-from",
                 str(pilot)]) == 0
    out = capsys.readouterr().out
    assert "WARNING: some variances come from fewer than 5 seeds" in out
    assert _row(out, "oracle − baseline", "average")[4:6] == ["– (one seed)", "unknown"]
    assert "without kept runs there (not sized): geometric" in out


def test_power_from_a_stand_in_pair(capsys):
    """``--stand-in A B`` sizes every contrast of the design from one pair of the source: the
    rows are that pair's own rows, and the header names the contrasts they stand in for."""
    from wam4d.cli.commands import main

    exp, study = ROOT / "experiments" / "metaworld_cpu_v2.yaml", ROOT / "results" / "metaworld_cpu_v2" / "study"
    assert main(["compare", str(exp), "--power-from", str(study)]) == 0
    plain = _row(capsys.readouterr().out, "oracle − shuffled", "average")
    assert main(["compare", str(exp), "--power-from", str(study), "--stand-in", "oracle", "shuffled"]) == 0
    out = capsys.readouterr().out
    assert _row(out, "oracle − shuffled", "average") == plain
    assert "sized from the stand-in pair oracle − shuffled" in out and "geometric − baseline" in out
    assert not any(x.startswith("| geometric − baseline |") for x in out.splitlines())
    assert main(["compare", str(exp), "--power-from", str(study), "--stand-in", "oracle", "nope"]) != 0
    assert "kept runs of baseline, geometric, oracle, shuffled only" in capsys.readouterr().err
    assert main(["compare", str(exp), "--dry-run", "--stand-in", "oracle", "shuffled"]) != 0
    assert "give --power-from RESULTS_DIR too" in capsys.readouterr().err


def test_own_nulls_and_the_primary_family(tmp_path, capsys):
    """An arm's own null and the primary family, on the committed v2 study's kept runs: the
    report gives the family first, Holm-adjusted over it alone, and each arm against its own
    null; the planner sizes the family and nothing else."""
    from wam4d.cli.commands import main

    doc = yaml.safe_load((ROOT / "experiments" / "metaworld_cpu_v2.yaml").read_text())
    for arm in doc["arms"]:
        if arm["name"] in ("geometric", "oracle"):
            arm["own_null"] = "shuffled"
    doc["primary"] = {"condition": "average", "contrasts": ["geometric - shuffled", "oracle - baseline"]}
    exp = load_experiment(write(tmp_path, doc, "v2.yaml"))
    assert exp.primary == (("geometric", "shuffled"), ("oracle", "baseline"))
    assert exp.arm("oracle").null == "shuffled" and not exp.arm("baseline").null
    out = tmp_path / "results"
    shutil.copytree(ROOT / "results" / "metaworld_cpu_v2" / "study", out)
    assert main(["compare", str(tmp_path / "v2.yaml"), "--out", str(out), "--report-only"]) == 0
    report = (out / "report.md").read_text()
    section = report.split("## Primary contrasts\n", 1)[1].split("\n## ", 1)[0]
    rows = [[c.strip() for c in x.strip("|").split("|")] for x in section.splitlines()
            if x.startswith("| `")]
    assert [r[0] for r in rows] == ["`geometric` − `shuffled`", "`oracle` − `baseline`"]
    geo = rows[0]  # the same t interval as the claims' row (test_compare.py), p = 0.047
    assert geo[1] == "5" and geo[2].startswith("-13.4 [-26.6, -0.3]") and geo[3] == "0.047"
    assert geo[4] == "no"  # 0.047 > 0.05 / 2: not distinguishable after Holm over the family
    assert "Holm's adjustment over this family only" in section
    assert report.index("## Primary contrasts") < report.index("## Success rates")
    assert "Paired differences of `oracle` to its own null `shuffled`" in report
    assert "| `shuffled` | random_control, null of `geometric`, null of `oracle` |" in report
    capsys.readouterr()
    assert main(["compare", str(tmp_path / "v2.yaml"), "--power-from", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    planned = [x.split("|")[1].strip() for x in lines if x.startswith("| ") and "−" in x]
    assert planned == ["geometric − shuffled"] * 3 + ["oracle − baseline"] * 3  # clean, average, camera
