"""The experiment file of ``wam4d compare`` and the plan of steps it expands to.

An experiment is a YAML file::

    name: metaworld_cpu
    description: what is compared and why
    work_dir: runs/compare/metaworld_cpu   # dataset, caches, checkpoints, rollouts (large)
    results_dir: results/metaworld_cpu     # report, plots, per-run data (small, kept)
    dataset: ""            # an existing LeRobotDataset root instead of collecting one
    base:                  # pipeline.yaml sections shared by every arm
      collect: {episodes_per_task: 40}
      train: {steps: 1500}
      eval: {episodes_per_task: 50}
    arms:                  # each arm: its own overrides (dotted or nested keys)
      - {name: baseline, about: no alignment (same batches),
         overrides: {train.align.lambda_motion: 0, train.align.lambda_dest: 0}}
      - {name: geometric, overrides: {extract.teacher: geometric}}
    control: baseline      # the arm every other arm is compared with (an arm may name its
                           # own null: ``own_null: ARM``; ``primary``: the contrasts fixed before
                           # any run, compare/primary.py)
    roles: {method: geometric, random_control: random}   # for the claims of the report
    seeds: [0, 1, 2]       # training seeds (train.seed), the same for every arm
    conditions: {perturbations: [camera, noise], level: 2}   # clean is always evaluated
    analyses: [probe, similarity, videopred]
    reference: {teacher: oracle}   # extract overrides of the cache probes/similarity read
    statistics: {bootstrap: 4000, seed: 0}
    notes: free text copied into the report (e.g. the budget arithmetic)

Arms share the dataset (they may not override ``collect``) and the evaluation
(seeds, episodes, tasks and conditions are not arm settings); they share a
feature cache wherever their ``extract`` and ``store`` sections agree.
Paths and seeds are set by the plan and may not be given.

Each step's *fingerprint* hashes the settings its result depends on (paths
and speed-only settings excluded) and the fingerprints of the steps it reads,
so a changed setting redoes exactly the steps it affects.
"""

from __future__ import annotations

import copy
import dataclasses
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wam4d.analysis import ANALYSES as EVAL_ANALYSES
from wam4d.code_version import code_identity
from wam4d.compare.primary import read_nulls, read_primary
from wam4d.config import PERTURBATION_NAMES, PipelineConfig
from wam4d.configtools import ConfigError, build, load_yaml, path_component, to_dict
from wam4d.fingerprint import digest, section_identity

# The eval analyses (names of ``wam4d.analysis.ANALYSES``) an experiment may run for every run,
# beside the perturbation suite it always runs.
ANALYSES = tuple(a for a in EVAL_ANALYSES.names() if a in ("probe", "similarity", "videopred"))
SECTIONS = ("collect", "store", "extract", "train", "eval")
TOP_KEYS = {"name", "description", "work_dir", "results_dir", "dataset", "base", "arms", "control",
            "roles", "seeds", "conditions", "analyses", "reference", "statistics", "notes",
            "primary"}
# Set by the plan: an experiment that sets them is refused.
PLANNED = {"collect.output", "extract.dataset", "extract.output", "train.dataset", "train.cache",
           "train.output", "train.seed", "eval.checkpoint", "eval.output", "eval.cache",
           "eval.dataset", "eval.name", "eval.suite", "eval.level", "eval.policy"}
# What the arms must share with each other (the comparison is paired on these).
SHARED_EVAL = {"eval.seed", "eval.episodes_per_task", "eval.tasks", "eval.camera", "eval.horizon",
               "eval.perturbation_seed", "eval.videopred_episodes", "eval.analysis_windows",
               "eval.val_fraction"}
# Counts a finished step may grow on resume (episode k never depends on the count).
GROW = {"suite": "episodes_per_task", "videopred": "videopred_episodes"}


@dataclass(frozen=True)
class Arm:
    name: str
    about: str
    overrides: dict[str, Any]
    seeds: tuple[int, ...] = ()  # the experiment's seeds this arm trains (() = all of them)
    null: str = ""  # the arm's own null (same losses, no correspondence), compare/primary.py


@dataclass(frozen=True)
class Experiment:
    """A parsed, validated experiment file."""

    path: Path
    name: str
    description: str
    work_dir: Path
    results_dir: Path
    dataset: str
    base: dict[str, Any]
    arms: tuple[Arm, ...]
    control: str
    roles: dict[str, str]
    seeds: tuple[int, ...]
    perturbations: tuple[str, ...]
    level: int
    analyses: tuple[str, ...]
    reference: dict[str, Any]
    bootstrap: int = 4000
    stats_seed: int = 0
    notes: str = ""
    raw: dict[str, Any] = field(default_factory=dict)
    primary: tuple[tuple[str, str], ...] = ()  # (arm, other) fixed before any run
    primary_condition: str = "average"

    def arm(self, name: str) -> Arm:
        return next(a for a in self.arms if a.name == name)

    def trains(self, arm: Arm, seed: int) -> bool:
        """Whether ``arm`` has a run for training seed ``seed``."""
        return not arm.seeds or seed in arm.seeds

    def first_run(self, arm: Arm) -> str:
        """The run key (``arm-s<seed>``) of the arm's first training seed."""
        return f"{arm.name}-s{next(s for s in self.seeds if self.trains(arm, s))}"


def _merge(raw: dict[str, Any], overrides: dict[str, Any], cls: type, where: str) -> None:
    """Apply ``overrides`` (dotted or nested keys) to ``raw`` following the dataclass ``cls``:
    nested sections merge, every other value (lists, dicts such as teacher_args) is replaced."""
    names = [f.name for f in dataclasses.fields(cls)]
    for key, value in overrides.items():
        if not isinstance(key, str) or not key:
            raise ConfigError(f"{where}: keys must be names, got {key!r}")
        head, _, rest = key.partition(".")
        sub = _section_type(cls, head) if head in names else None
        if rest:
            if sub is None:
                raise ConfigError(f"{where}: {head!r} is not a section (in {key!r}); "
                                  f"sections are {', '.join(n for n in names if _section_type(cls, n))}")
            _merge(raw.setdefault(head, {}), {rest: value}, sub, f"{where}.{head}")
        elif sub is not None and isinstance(value, dict):
            _merge(raw.setdefault(head, {}), value, sub, f"{where}.{head}")
        else:
            raw[head] = copy.deepcopy(value)


def _section_type(cls: type, name: str) -> type | None:
    for f in dataclasses.fields(cls):
        if f.name == name:
            default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
            return type(default) if dataclasses.is_dataclass(default) else None
    return None


def _dotted(raw: dict[str, Any], cls: type, prefix: str = "") -> set[str]:
    """Every field path set in ``raw`` (to the depth of the nested sections)."""
    out = set()
    for key, value in raw.items():
        sub = _section_type(cls, key)
        path = f"{prefix}{key}"
        if sub is not None and isinstance(value, dict):
            out |= _dotted(value, sub, path + ".")
        else:
            out.add(path)
    return out


def _mapping(value: Any, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a mapping, got {value!r}")
    return value


def _read_document(path: Path) -> dict[str, Any]:
    """The experiment file's top-level mapping, its keys checked."""
    if not path.exists():
        raise ConfigError(f"{path}: experiment file not found")
    doc = load_yaml(path.read_text(), str(path)) or {}
    where = str(path)
    if not isinstance(doc, dict):
        raise ConfigError(f"{where}: expected a mapping at the top level")
    unknown = sorted(set(doc) - TOP_KEYS)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; valid: {', '.join(sorted(TOP_KEYS))}")
    return doc


def _experiment_name(doc: dict[str, Any], path: Path, where: str) -> str:
    """The experiment's name (the file's stem by default); it names the results folder."""
    name = str(doc.get("name") or path.stem)
    path_component(name, f"{where}: name")  # names the results folder: `..` would be its parent
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise ConfigError(f"{where}: name {name!r} may only hold letters, digits, '_', '-', '.'")
    return name


def _base_settings(doc: dict[str, Any], where: str) -> dict[str, Any]:
    """The pipeline settings every arm starts from; only the stage sections may be set."""
    base: dict[str, Any] = {}
    _merge(base, _mapping(doc.get("base"), f"{where}: base"), PipelineConfig, f"{where}: base")
    bad = sorted(set(base) - set(SECTIONS))
    if bad:
        raise ConfigError(f"{where}: base: section(s) {', '.join(bad)} cannot be set here; "
                          f"use {', '.join(SECTIONS)}")
    return base


def _read_arm(a: Any, w: str) -> Arm:
    """One arm: a name and overrides of the stage sections that arms may differ in."""
    a = _mapping(a, w)
    extra = sorted(map(str, set(a) - {"name", "about", "overrides", "seeds", "own_null"}))
    if extra:  # (YAML reads a bare ``null:`` key as None)
        raise ConfigError(f"{w}: unknown key(s) {', '.join(extra)}; an arm has name, about, overrides, "
                          "seeds, own_null")
    arm_name = str(a.get("name", ""))
    if not re.fullmatch(r"[A-Za-z0-9_]+", arm_name):
        raise ConfigError(f"{w}: name {arm_name!r}: use letters, digits and '_'")
    over: dict[str, Any] = {}
    _merge(over, _mapping(a.get("overrides"), f"{w}.overrides"), PipelineConfig, f"{w}.overrides")
    wrong = sorted(set(over) - set(SECTIONS))
    if wrong:
        raise ConfigError(f"{w} ({arm_name}): section(s) {', '.join(wrong)} cannot be set for "
                          f"an arm; use {', '.join(SECTIONS)}")
    keys = _dotted(over, PipelineConfig)
    shared = sorted(k for k in keys if k.startswith("collect.") or k in SHARED_EVAL)
    if shared:
        raise ConfigError(f"{w} ({arm_name}): {shared[0]} is shared by every arm (same demos, same "
                          "evaluation); set it under base")
    seeds = a.get("seeds") or []
    if not isinstance(seeds, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in seeds):
        raise ConfigError(f"{w} ({arm_name}): seeds: a list of integers (some of the experiment's seeds), "
                          f"got {seeds!r}")
    return Arm(arm_name, str(a.get("about", "")), over, tuple(seeds), str(a.get("own_null") or ""))


def _read_arms(doc: dict[str, Any], where: str) -> list[Arm]:
    """At least two arms with distinct names."""
    arms_doc = doc.get("arms")
    if not isinstance(arms_doc, list) or len(arms_doc) < 2:
        raise ConfigError(f"{where}: arms: need a list of at least two arms (a control and one more)")
    arms = [_read_arm(a, f"{where}: arms[{i}]") for i, a in enumerate(arms_doc)]
    names = [a.name for a in arms]
    if len(set(names)) != len(names):
        raise ConfigError(f"{where}: arms: names must be unique, got {names}")
    return arms


def _refuse_planned(base: dict[str, Any], arms: list[Arm], where: str) -> None:
    """Neither base nor an arm may set a field the plan sets itself."""
    for label, keys in [("base", _dotted(base, PipelineConfig))] + [
            (f"arm {a.name}", _dotted(a.overrides, PipelineConfig)) for a in arms]:
        planned = sorted(keys & PLANNED)
        if planned:
            raise ConfigError(f"{where}: {label}: {planned[0]} is set by the experiment plan "
                              "(paths from work_dir, train.seed from seeds, eval.suite/level from "
                              "conditions); remove it")


def _control_and_roles(doc: dict[str, Any], names: list[str], where: str) -> tuple[str, dict[str, str]]:
    """The control arm (the first by default) and the arms named for the claims' roles."""
    control = str(doc.get("control") or names[0])
    if control not in names:
        raise ConfigError(f"{where}: control: {control!r} is not an arm ({', '.join(names)})")
    roles = {str(k): str(v) for k, v in _mapping(doc.get("roles"), f"{where}: roles").items()}
    for role, arm_name in roles.items():
        if role not in ("method", "random_control"):
            raise ConfigError(f"{where}: roles: unknown role {role!r}; use method, random_control")
        if arm_name not in names:
            raise ConfigError(f"{where}: roles.{role}: {arm_name!r} is not an arm")
    return control, roles


def _read_seeds(doc: dict[str, Any], where: str) -> tuple[int, ...]:
    seeds = doc.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds) \
            or len(set(seeds)) != len(seeds):
        raise ConfigError(f"{where}: seeds: need a list of distinct non-negative integers, got {seeds!r}")
    return tuple(int(s) for s in seeds)


def _read_conditions(doc: dict[str, Any], where: str) -> tuple[tuple[str, ...], int]:
    """The perturbations every policy is evaluated under, and their level."""
    cond = _mapping(doc.get("conditions"), f"{where}: conditions")
    extra = sorted(set(cond) - {"perturbations", "level"})
    if extra:
        raise ConfigError(f"{where}: conditions: unknown key(s) {', '.join(extra)}; use perturbations, level")
    perts = tuple(cond.get("perturbations", list(PERTURBATION_NAMES)) or ())
    wrong = [p for p in perts if p not in PERTURBATION_NAMES]
    if wrong:
        raise ConfigError(f"{where}: conditions.perturbations: {wrong[0]!r} is not one of "
                          f"{', '.join(PERTURBATION_NAMES)}")
    level = cond.get("level", 2)
    if not isinstance(level, int) or not 1 <= level <= 5:
        raise ConfigError(f"{where}: conditions.level: need an integer 1..5, got {level!r}")
    return perts, level


def _read_analyses(doc: dict[str, Any], where: str) -> tuple[str, ...]:
    analyses = tuple(doc.get("analyses", list(ANALYSES)) or ())
    wrong = [a for a in analyses if a not in ANALYSES]
    if wrong:
        raise ConfigError(f"{where}: analyses: {wrong[0]!r} is not one of {', '.join(ANALYSES)}")
    return analyses


def _read_statistics(doc: dict[str, Any], where: str) -> tuple[int, Any]:
    """The bootstrap's resample count and seed (as written)."""
    st = _mapping(doc.get("statistics"), f"{where}: statistics")
    extra = sorted(set(st) - {"bootstrap", "seed"})
    if extra:
        raise ConfigError(f"{where}: statistics: unknown key(s) {', '.join(extra)}; use bootstrap, seed")
    boot = st.get("bootstrap", 4000)
    if not isinstance(boot, int) or boot < 200:
        raise ConfigError(f"{where}: statistics.bootstrap: need an integer >= 200, got {boot!r}")
    return boot, st.get("seed", 0)


def load_experiment(path: str | Path, results_dir: str | Path | None = None) -> Experiment:
    """Read and check an experiment file; every error names the file and the field."""
    path = Path(path)
    doc = _read_document(path)
    where = str(path)
    name = _experiment_name(doc, path, where)
    base = _base_settings(doc, where)
    arms = _read_arms(doc, where)
    _refuse_planned(base, arms, where)
    control, roles = _control_and_roles(doc, [a.name for a in arms], where)
    seeds = _read_seeds(doc, where)
    for a in arms:
        if not set(a.seeds) <= set(seeds):
            raise ConfigError(f"{where}: arm {a.name}: seeds {list(a.seeds)} are not all among the "
                              f"experiment's seeds {list(seeds)}")
    perts, level = _read_conditions(doc, where)
    read_nulls(arms, where)
    primary_condition, primary = read_primary(doc.get("primary"), [a.name for a in arms], perts, where)
    analyses = _read_analyses(doc, where)
    reference: dict[str, Any] = {}
    _merge(reference, _mapping(doc.get("reference"), f"{where}: reference"),
           type(PipelineConfig().extract), f"{where}: reference")
    boot, stats_seed = _read_statistics(doc, where)
    work = Path(doc.get("work_dir") or f"runs/compare/{name}")
    results = Path(results_dir or doc.get("results_dir") or f"results/{name}")
    exp = Experiment(path=path, name=name, description=str(doc.get("description", "")).strip(),
                     work_dir=work, results_dir=results, dataset=str(doc.get("dataset") or ""),
                     base=base, arms=tuple(arms), control=control, roles=roles,
                     seeds=seeds, perturbations=perts, level=level,
                     analyses=analyses, reference=reference, bootstrap=boot,
                     stats_seed=int(stats_seed), notes=str(doc.get("notes", "")).strip(),
                     raw=doc, primary=primary, primary_condition=primary_condition)
    for a in exp.arms:  # every arm must build: fail now, not after hours of other runs
        arm_config(exp, a)
    return exp


def arm_config(exp: Experiment, arm: Arm) -> PipelineConfig:
    """The arm's pipeline configuration (base + its overrides), paths not yet set."""
    raw = copy.deepcopy(exp.base)
    _merge(raw, arm.overrides, PipelineConfig, f"{exp.path}: arm {arm.name}")
    cfg = build(PipelineConfig, raw, f"{exp.path}: arm {arm.name}")
    policy = "lerobot" if cfg.train.trainer == "lerobot" else "checkpoint"
    ev = dataclasses.replace(cfg.eval, suite=exp.perturbations, level=exp.level, policy=policy)
    return dataclasses.replace(cfg, eval=ev)


def reference_extract(exp: Experiment, cfg: PipelineConfig) -> Any:
    """The extract section of the cache that probes and similarity read (base + reference)."""
    raw = to_dict(cfg.extract)
    _merge(raw, exp.reference, type(cfg.extract), f"{exp.path}: reference")
    return build(type(cfg.extract), raw, f"{exp.path}: reference")


def shuffled_source(extract: Any) -> Any | None:
    """The source cache's extract section of a ``shuffled`` arm that names it by teacher.

    ``{teacher: shuffled, teacher_args: {source_teacher: oracle, source_teacher_args: {...},
    mode: episode, seed: 0}}`` reads the cache the arm's extract section would build with the
    source teacher (same clips, cameras and store), which the plan extracts first and may share
    with an arm of that teacher. None for every other extract section.
    """
    args = dict(extract.teacher_args or {})
    if extract.teacher != "shuffled" or "source_teacher" not in args:
        return None
    if args.get("source"):
        raise ConfigError(f"extract.teacher_args: give source (a cache path) or source_teacher (a sibling "
                          f"cache), not both (got {args})")
    return dataclasses.replace(extract, teacher=str(args["source_teacher"]),
                               teacher_args=dict(args.get("source_teacher_args") or {}))


def with_source(extract: Any, path: str) -> Any:
    """A ``shuffled`` extract section with its sibling source resolved to the cache at ``path``."""
    args = {k: v for k, v in extract.teacher_args.items() if k not in ("source_teacher", "source_teacher_args")}
    return dataclasses.replace(extract, teacher_args={**args, "source": path})


def control_caveat(exp: Experiment, train_sections: dict[str, dict[str, Any]]) -> str:
    """Why the control's batches differ from the other arms' ('' when they do not).

    ``train.mode: baseline`` trains on every window of the dataset, a cached or
    online arm only on the windows inside one teacher clip: the two see different
    batches, so their difference is not the alignment's alone.
    """
    # a LeRobot anchor (train.trainer: lerobot) reads no teacher clips: it counts as baseline here
    modes = {name: "baseline" if d.get("trainer") == "lerobot" else d.get("mode")
             for name, d in train_sections.items()}
    if modes.get(exp.control) != "baseline":
        return ""
    aligned = sorted(n for n, m in modes.items() if m != "baseline")
    if not aligned:
        return ""
    return (f"the control `{exp.control}` uses `train.mode: baseline`, which trains on every window "
            f"of the dataset, while {', '.join(f'`{n}`' for n in aligned)} train only on windows inside "
            "one teacher clip: the arms see different batches, so a difference is not the alignment's "
            "alone. For a paired control, keep the aligned arms' mode and set "
            "`train.align.lambda_motion: 0` and `train.align.lambda_dest: 0`.")


# -- fingerprints -------------------------------------------------------------------

def code_stage(kind: str) -> str:
    """The stage whose code makes a step of ``kind`` (:mod:`wam4d.code_version`)."""
    return kind if kind in ("collect", "extract", "train") else "eval"


def step_fingerprint(kind: str, sections: list[Any], upstream: list[str]) -> str:
    return digest({"kind": kind, "sections": [section_identity(k, s) for k, s in
                                              zip(_kinds(kind, sections), sections, strict=True)],
                   "upstream": upstream, **code_identity(code_stage(kind))})


def _kinds(kind: str, sections: list[Any]) -> list[str]:
    return ["extract", "store"] if kind == "extract" else [kind] * len(sections)


__all__ = ["ANALYSES", "Arm", "Experiment", "arm_config", "control_caveat", "digest", "load_experiment",
           "code_stage", "reference_extract", "section_identity", "shuffled_source", "step_fingerprint",
           "with_source"]


@dataclass
class Step:
    """One unit of work of the plan."""

    key: str                      # e.g. "train/geometric/s0"
    kind: str                     # collect | extract | train | suite | probe | similarity | videopred
    fingerprint: str              # identity of the result
    full: str                     # identity of the exact invocation (resume only when equal)
    action: Callable[[bool, bool], None]  # (resume, overwrite)
    section: Any = None
    grow: dict[str, int] = field(default_factory=dict)
    arm: str = ""
    seed: int | None = None
    output: str = ""


@dataclass
class Plan:
    exp: Experiment
    steps: list[Step]
    dataset: str
    caches: dict[str, str]        # cache path -> its step key
    reference_cache: str
    runs: list[tuple[str, int]]   # (arm, seed) in plan order
    sections: dict[str, dict[str, Any]]  # "arm/seed" -> resolved sections (for the record)
    stale: int = 0                # read back from a results folder: steps today's code would redo

    def step(self, key: str) -> Step:
        return next(s for s in self.steps if s.key == key)


def run_key(arm: str, seed: int) -> str:
    return f"{arm}-s{seed}"


def step_status(step: Step, state: dict[str, Any]) -> str:
    """'done', 'resume' (same invocation started before) or 'fresh'."""
    rec = state["steps"].get(step.key)
    if rec and rec.get("fingerprint") == step.fingerprint and rec.get("grow", {}) == step.grow:
        return "done"
    if state["started"].get(step.key) == step.full:
        return "resume"
    return "fresh"


def finished_keys(plan: Plan, state: dict[str, Any]) -> set[str]:
    return {s.key for s in plan.steps if step_status(s, state) == "done"}
