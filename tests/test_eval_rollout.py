"""The rollout loop: observations as in collection, the scripted expert as a policy,
worker processes, resume, seeds disjoint from demos, clear errors, pictures."""

import dataclasses
import json

import numpy as np
import pytest

from wam4d.cli.commands import main
from wam4d.config import ConfigError, EvalConfig, build
from wam4d.errors import Wam4dError
from wam4d.eval.analyses import rollouts, viz_perturbations
from wam4d.eval.perturb import DIMENSIONS, PerturbedTask
from wam4d.eval.policies import ExpertPolicy
from wam4d.eval.rollout import VIDEO_FPS, Settings, pick_videos, read_episodes, run_episode
from wam4d.eval.runner import prepare
from wam4d.figures import markdown_table, read_mp4
from wam4d.store.dataset_meta import read_collect_provenance

CAM = "observation.images.corner3"


def expert_cfg(tmp_path, dataset, **kw):
    base = dict(policy="expert", dataset=str(dataset), tasks=("reach-v3",), episodes_per_task=10,
                horizon=150, workers=2, output=str(tmp_path / "eval"), videos_per_condition=1,
                perturbations=())
    base.update(kw)
    return EvalConfig(**base)


def test_rollout_observations_match_the_collected_demo(tiny_dataset):
    """Replaying a demo seed, the loop sees the images and states the dataset recorded."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from wam4d.envs.metaworld import MetaWorldTask

    prov = read_collect_provenance(tiny_dataset)
    ep = prov["episodes"][0]
    task = MetaWorldTask(ep["task"], prov["image_size"], ("corner3",))
    try:
        settings = Settings("corner3", prov["image_size"], horizon=200, execute_steps=1, flow_steps=1)
        out = run_episode(PerturbedTask(task, []), ExpertPolicy(), ep["task"], ep["seed"], settings,
                          keep_frames=True)
    finally:
        task.close()
    assert out.record["success"] and out.record["length"] == ep["length"]
    ds = LeRobotDataset("wam4d/metaworld", root=tiny_dataset, video_backend="pyav")
    frames = np.stack(out.frames).astype(float)
    for i in (ep["length"] // 4, ep["length"] // 2, ep["length"] - 1):
        item = ds[i]
        stored = (item[CAM].permute(1, 2, 0).numpy() * 255).round()
        err = np.abs(frames - stored).mean(axis=(1, 2, 3))
        # the same frame up to the training codec's loss; frames 10+ steps away differ more
        far = np.abs(np.arange(len(err)) - i) >= 10
        assert abs(int(err.argmin()) - i) <= 1 and err[i] < 10.0, (i, err.argmin(), err[i])
        assert err[i] < err[far].min(), (i, err[i], err[far].min())
        np.testing.assert_allclose(item["observation.state"].numpy(), out.states[i], atol=1e-6)
    assert item["task"] == out.record["instruction"]


class ChunkedExpert(ExpertPolicy):
    """The scripted expert's action repeated into a chunk of 4 (so decisions are 4 steps apart)."""

    def act(self, *args, **kwargs):
        return np.repeat(np.asarray(super().act(*args, **kwargs))[:1], 4, axis=0)


def test_camera_is_rendered_only_at_decisions(tiny_dataset):
    """Without kept frames the camera renders once per decision, and the episode is the same."""
    from wam4d.envs.metaworld import MetaWorldTask

    prov = read_collect_provenance(tiny_dataset)
    ep = prov["episodes"][0]
    task = MetaWorldTask(ep["task"], prov["image_size"], ("corner3",))
    renders = []
    real_render = task.render
    task.render = lambda camera: renders.append(camera) or real_render(camera)
    try:
        settings = Settings("corner3", prov["image_size"], horizon=200, execute_steps=4, flow_steps=1)
        records = {}
        for keep in (False, True):
            renders.clear()
            out = run_episode(PerturbedTask(task, []), ChunkedExpert(), ep["task"], ep["seed"], settings,
                              keep_frames=keep)
            records[keep] = (out.record, len(renders))
    finally:
        task.close()
    (lean, lean_renders), (full, full_renders) = records[False], records[True]
    assert lean_renders == lean["decisions"] == -(-lean["length"] // 4)
    assert full_renders == full["length"] + 1  # every step, and the last frame
    for key in ("success", "length", "return", "decisions", "progress"):
        assert lean[key] == full[key], key


def test_expert_policy_succeeds_through_the_rollout_loop(tmp_path, tiny_dataset):
    cfg = expert_cfg(tmp_path, tiny_dataset)
    ctx = prepare(cfg)
    summary = rollouts(ctx, resume=False, overwrite=False)
    overall = summary["conditions"]["clean"]["overall"]
    assert overall["episodes"] == 10 and overall["success_rate"] >= 0.9
    lo, hi = overall["ci95"]
    assert lo < overall["success_rate"] <= hi
    out = tmp_path / "eval" / "rollouts" / "expert"
    eps = read_episodes(out / "clean")
    assert sorted(e["seed"] for e in eps) == list(range(100000, 100010))
    assert all(e["progress"] == 1.0 for e in eps if e["success"])
    video = [e for e in eps if e.get("video")]
    assert len(video) == 1
    frames = read_mp4(video[0]["video"])
    assert frames.shape == (video[0]["length"] + 1, 128, 128, 3)
    assert (out / "summary.md").read_text().count("reach-v3") == 1
    assert (out / "eval_config.yaml").exists()
    assert "| Model | Clean |\n" in (out.parent / "rollouts.md").read_text()
    # an existing result is neither overwritten nor silently reused
    with pytest.raises(Wam4dError, match="--resume"):
        rollouts(ctx, resume=False, overwrite=False)
    again = rollouts(ctx, resume=True, overwrite=False)
    assert len(read_episodes(out / "clean")) == 10 and again["conditions"] == summary["conditions"]
    changed = prepare(dataclasses.replace(cfg, horizon=120))
    with pytest.raises(Wam4dError, match="horizon changed"):
        rollouts(changed, resume=True, overwrite=False)


def test_videos_show_the_first_success_and_failure_of_every_task(tmp_path, tiny_dataset):
    """At horizon 45 the expert fails reach seeds 100000 and 100003 and solves 100001 and 100002
    (42 and 32 steps): episode 0 is filmed during the rollouts, the others are replayed."""
    import av

    cfg = expert_cfg(tmp_path, tiny_dataset, episodes_per_task=4, horizon=45, videos_per_condition=3,
                     workers=1)
    summary = rollouts(prepare(cfg), resume=False, overwrite=False)
    clips = summary["conditions"]["clean"]["videos"]
    assert [(c["episode"], c["success"]) for c in clips] == [(0, False), (1, True), (2, True)]
    assert [c["seed"] for c in clips] == [100000, 100001, 100002]
    assert [c.get("same_as_record") for c in clips] == [None, True, True]  # 1 and 2 were replayed
    out = tmp_path / "eval" / "rollouts" / "expert" / "clean"
    assert [r["episode"] for r in read_episodes(out)] == [0, 1, 2, 3]  # replays are not episodes
    for clip in clips:
        with av.open(clip["video"]) as container:
            stream = container.streams.video[0]
            assert stream.average_rate == VIDEO_FPS
            assert stream.frames == clip["length"] + 1  # every step, and the last frame
    # asking again finds every video made: nothing is replayed twice
    again = rollouts(prepare(cfg), resume=True, overwrite=False)
    assert again["conditions"]["clean"]["videos"] == clips
    assert len((out / "videos.jsonl").read_text().splitlines()) == 2


def test_pick_videos_alternates_outcomes_and_fills_from_the_other():
    eps = [{"task": t, "episode": k, "success": s} for t, outcomes in
           (("a", [True, True, False, True, False]), ("b", [True, True, True])) for k, s in enumerate(outcomes)]
    picked = pick_videos(eps[::-1], 3)
    assert [r["episode"] for r in picked["a"]] == [0, 2, 1]  # first success, first failure, second success
    assert [r["episode"] for r in picked["b"]] == [0, 1, 2]  # no failure: successes fill in
    assert [r["episode"] for r in pick_videos(eps, 1)["a"]] == [0]
    assert pick_videos(eps, 0) == {"a": [], "b": []}


def test_eval_seeds_must_differ_from_demo_seeds(tmp_path, tiny_dataset):
    demo = read_collect_provenance(tiny_dataset)["demo_seeds"]["reach-v3"]
    with pytest.raises(Wam4dError, match="used for demonstrations"):
        prepare(expert_cfg(tmp_path, tiny_dataset, seed=min(demo)))


def test_libero_eval_scenes_are_checked_against_the_demo_scenes():
    """LIBERO evaluates on 50 fixed scenes (seed mod 50): demos collected there clash by scene,
    demos in sampled placements (what collect records now) never do."""
    from wam4d.envs.libero import scene_ids
    from wam4d.eval.policies import PolicyInfo, check_seeds, repeated_scenes

    assert scene_ids([100000, 100049, 100050]) == {"init:0", "init:49"}
    assert scene_ids([3], "sampled") == {"sampled:3"} and not scene_ids(range(200)) & scene_ids(
        range(200), "sampled")
    with pytest.raises(Wam4dError, match="unknown LIBERO scene source 'fixed'.*init, sampled"):
        scene_ids([0], "fixed")
    task = "libero_spatial/0"

    def info(scenes: str) -> PolicyInfo:
        return PolicyInfo(tasks=(task,), camera="agentview", camera_key="observation.images.agentview",
                          image_size=64, dataset_root="/data/libero", codec="", identity={},
                          demo_seeds={task: [0, 1, 2]}, benchmark="libero", demo_scenes=scenes)

    eval_seeds = list(range(100000, 100005))  # scenes 0..4
    with pytest.raises(Wam4dError, match=r"libero_spatial/0 start in LIBERO scenes init:0, init:1, "
                                         r"init:2 .*/data/libero.*collect the demonstrations again"):
        check_seeds(info("init"), (task,), eval_seeds)
    check_seeds(info("init"), (task,), list(range(100003, 100050)))  # scenes 3..49: no clash
    check_seeds(info("sampled"), (task,), eval_seeds)  # sampled placements: never an eval scene
    # more than 50 episodes per task replay scenes: said, since the intervals assume independence
    assert repeated_scenes(info("sampled"), list(range(100000, 100050))) == ""
    assert "60 episodes per task start in only 50 LIBERO scenes" in repeated_scenes(
        info("sampled"), list(range(100000, 100060)))
    metaworld = dataclasses.replace(info("sampled"), benchmark="metaworld", demo_scenes="seeded")
    assert repeated_scenes(metaworld, list(range(100000, 100060))) == ""  # a seed is a scene there


def test_bad_requests_name_the_valid_choices(tmp_path, tiny_dataset, capsys):
    with pytest.raises(Wam4dError, match="available: .*reach-v3"):
        prepare(expert_cfg(tmp_path, tiny_dataset, tasks=("reech-v3",)))
    with pytest.raises(Wam4dError, match="trained on reach-v3, button-press-v3, not on push-v3"):
        prepare(expert_cfg(tmp_path, tiny_dataset, tasks=("push-v3",)))
    with pytest.raises(Wam4dError, match="camera 'observation.images.corner3', not 'corner'"):
        prepare(expert_cfg(tmp_path, tiny_dataset, camera="corner"))
    with pytest.raises(ConfigError, match="'fog' is not one of camera, robot"):
        build(EvalConfig, {"perturbations": ["fog"]}, "eval")
    with pytest.raises(ConfigError, match="above the maximum 5"):
        build(EvalConfig, {"level": 6}, "eval")
    assert main(["eval", "--eval.policy=expert", "--eval.tasks=[reech-v3]"]) == 2
    assert "unknown Meta-World task(s) reech-v3" in capsys.readouterr().err
    assert main(["eval", "--list-perturbations"]) == 0
    listing = capsys.readouterr().out
    assert all(f"\n{name}" in listing for name in DIMENSIONS)


def test_perturbation_pictures(tmp_path, tiny_dataset):
    ctx = prepare(expert_cfg(tmp_path, tiny_dataset))
    out = viz_perturbations(ctx, seeds=1)
    assert sorted(p.name for p in out.glob("*.png")) == sorted([f"{d}.png" for d in DIMENSIONS] + ["all.png"])
    meta = json.loads((out / "viz.json").read_text())
    assert len(set(meta["language"].values())) == 5  # five different rewordings
    assert (tmp_path / "eval" / "rollouts").exists() is False  # pictures only, no rollouts


def test_markdown_table_keeps_one_row_per_record():
    """A folded YAML description ends in a newline and may hold a pipe; neither may break the row."""
    table = markdown_table(["arm", "what it is"], [["`a`", "no alignment,\non the same batches\n"],
                                                   ["`b`", "x | y"]])
    lines = table.strip().split("\n")
    assert len(lines) == 4
    assert lines[2] == "| `a` | no alignment, on the same batches |"
    assert lines[3] == "| `b` | x \\| y |"


def test_suite_bars_have_a_clean_reference_and_the_legend_covers_nothing(tmp_path):
    """Each model's clean rate is a dashed line in its bars' colour; the legend sits beside the axes."""
    from wam4d.figures import _finish, bar_figure

    rows = {"4d-wam": {"clean": 0.8, "camera": 0.5, "noise": 0.7},
            "baseline": {"clean": 0.6, "camera": 0.2, "noise": 0.4}}
    fig, ax = bar_figure(rows, ["camera", "noise"], reference={m: r["clean"] for m, r in rows.items()})
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert sorted(lines) == ["4d-wam: clean (80 %)", "baseline: clean (60 %)"]
    assert list(lines["4d-wam: clean (80 %)"].get_ydata()) == [80.0, 80.0]
    bar_colour = ax.containers[0].patches[0].get_facecolor()
    assert lines["4d-wam: clean (80 %)"].get_color() == bar_colour
    _finish(fig, ax, tmp_path / "suite.png", "suite")  # places the legend, then saves
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    renderer = FigureCanvasAgg(fig).get_renderer()  # the closed figure, drawn again
    legend, axes = ax.get_legend().get_window_extent(renderer), ax.get_window_extent(renderer)
    assert legend.x0 >= axes.x1  # right of the plotting area: it covers no bar, line or curve
    saved = fig.get_tightbbox(renderer)  # what bbox_inches="tight" keeps, in inches
    assert saved.x1 * fig.dpi >= legend.x1 - 1  # the legend is in the picture


def test_a_model_table_averages_with_and_without_approximated_columns():
    from wam4d.figures import model_table

    rows = {"m": {"camera (native)": 0.5, "light (approx.)": 1.0, "noise (native)": 0.3}}
    md = model_table(rows, list(rows["m"]), approximated=["light (approx.)"])
    header, _, body = md.strip().splitlines()[:3]
    assert header.endswith("| Average | Average without approx. |")
    assert body.rstrip(" |").split("|")[-2:] == [" 60.0 ", " 40.0"]
    assert "without approx." not in model_table(rows, list(rows["m"]))
