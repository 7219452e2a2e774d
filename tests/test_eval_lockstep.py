"""Lockstep rollouts (eval.batch_envs): a worker steps K environments together and asks the
policy once for all of them; every episode's outcome is its own, whatever K and the workers."""

import dataclasses
import json

from wam4d.config import EvalConfig
from wam4d.eval.analyses import rollouts
from wam4d.eval.rollout import read_episodes
from wam4d.eval.runner import prepare

TIMINGS = ("seconds", "policy_seconds", "video")


def records(root, model: str) -> dict:
    """Every episode record of a rollouts run, keyed by (condition, task, episode), without
    its timings (and video path, which names the run's folder)."""
    out = {}
    for cond in sorted((root / "rollouts" / model).iterdir()):
        if cond.is_dir():
            for r in read_episodes(cond):
                out[r["condition"], r["task"], r["episode"]] = {k: v for k, v in r.items() if k not in TIMINGS}
    return out


def test_expert_outcomes_are_the_same_whatever_the_batch_and_the_workers(tmp_path, tiny_dataset):
    """The scripted expert reads state, so every record must be equal: at horizon 45 reach fails
    some seeds and button-press runs to the horizon, so slots free at different steps; robot and
    noise draw per episode (start pose, sensor noise per step)."""
    base = dict(policy="expert", dataset=str(tiny_dataset), tasks=("reach-v3", "button-press-v3"),
                episodes_per_task=3, horizon=45, perturbations=("robot", "noise"), level=3,
                videos_per_condition=2)
    runs = {}
    for k, workers in ((1, 1), (3, 1), (2, 2)):
        out = tmp_path / f"k{k}w{workers}"
        summary = rollouts(prepare(EvalConfig(**base, batch_envs=k, workers=workers, output=str(out))),
                           resume=False, overwrite=False)
        runs[k, workers] = (records(out, "expert"), summary)
    (one, first), *others = runs.values()
    assert len(one) == 3 * 2 * 3
    lengths = {r["length"] for r in one.values()}
    assert len(lengths) > 2 and {r["success"] for r in one.values()} == {True, False}
    for recs, summary in others:
        assert recs == one
        strip = [{c: {**v, "videos": [{**x, "video": ""} for x in v["videos"]]}
                  for c, v in s["conditions"].items()} for s in (first, summary)]
        assert strip[0] == strip[1]  # the same episodes filmed, replays matching their records


class CountingPolicy:
    """A trained policy that records the batch size of every call it answers."""

    def __init__(self, inner):
        self.inner, self.sizes = inner, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def act(self, image, *args, **kwargs):
        self.sizes.append(1)
        return self.inner.act(image, *args, **kwargs)

    def act_batch(self, images, *args, **kwargs):
        self.sizes.append(len(images))
        return self.inner.act_batch(images, *args, **kwargs)


def counted_run(tmp_path, cfg: EvalConfig, name: str) -> tuple[dict, list[int]]:
    """Records of a rollouts run whose (main-process) policy counts its batch sizes."""
    ctx = prepare(dataclasses.replace(cfg, output=str(tmp_path / name)))
    counting = CountingPolicy(ctx.policy)
    rollouts(dataclasses.replace(ctx, policy=counting), resume=False, overwrite=False)
    return records(tmp_path / name, ctx.model), counting.sizes


def assert_same_outcomes(one: dict, other: dict) -> None:
    """Equal success, length and decisions; returns equal up to the policy's float rounding."""
    assert one.keys() == other.keys()
    for key, rec in one.items():
        assert (rec["success"], rec["length"], rec["decisions"]) == (
            other[key]["success"], other[key]["length"], other[key]["decisions"]), key
        assert abs(rec["return"] - other[key]["return"]) <= 1e-3, key


def test_a_trained_policy_is_asked_once_per_lockstep_decision(tmp_path, tiny_checkpoint):
    """K = 4 slots over 2 tasks x 5 episodes: batched calls of up to 4 observations, and outcomes
    as one at a time (batching changes only the float rounding of the policy, ~1e-7 in actions)."""
    cfg = EvalConfig(checkpoint=str(tiny_checkpoint), episodes_per_task=5, horizon=24, workers=1,
                     videos_per_condition=0, perturbations=(), flow_steps=2)
    one, sizes1 = counted_run(tmp_path, cfg, "k1")
    four, sizes4 = counted_run(tmp_path, dataclasses.replace(cfg, batch_envs=4), "k4")
    assert set(sizes1) == {1} and max(sizes4) == 4
    decisions = sum(r["decisions"] for r in one.values())
    assert len(sizes1) == decisions == sum(sizes4) and len(sizes4) < decisions / 2
    assert len(one) == 10
    assert_same_outcomes(one, four)


def test_one_policy_in_the_main_process_serves_two_environment_workers(tmp_path, tiny_checkpoint):
    """policy_host=main: 2 worker processes of 2 environments each hold no policy; every decision
    is answered by this process's policy (batches of their observations), with the outcomes of
    a run in one process, videos and their replays included."""
    cfg = EvalConfig(checkpoint=str(tiny_checkpoint), episodes_per_task=4, horizon=24,
                     videos_per_condition=2, perturbations=("noise",), flow_steps=2)
    alone, _ = counted_run(tmp_path, dataclasses.replace(cfg, workers=1), "alone")
    served, sizes = counted_run(tmp_path, dataclasses.replace(
        cfg, workers=2, batch_envs=2, policy_host="main"), "served")
    assert len(served) == 2 * 2 * 4
    assert_same_outcomes(alone, served)
    replays = [r for p in (tmp_path / "served").rglob("videos.jsonl") for r in read_episodes_file(p)]
    decisions = sum(r["decisions"] for r in [*served.values(), *replays])
    assert replays and sum(sizes) == decisions  # every decision was answered in this process
    assert max(sizes) >= 2


def read_episodes_file(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]
