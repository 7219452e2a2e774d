"""LIBERO-Plus's own protocol: its classification file, every variant parsed, selections, fog."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from wam4d.envs import libero as lib
from wam4d.envs import libero_plus as lp
from wam4d.envs import libero_plus_protocol as proto
from wam4d.errors import Wam4dError

# The unchanged upstream file, kept beside the repository as reference data (its README there
# says why it is not vendored); the checkout's sibling ``shared/`` folder, else the workplace's.
_REL = Path("shared") / "data" / "libero_plus" / "task_classification.json"
SHARED = next((p for p in (Path(__file__).resolve().parents[2] / _REL, Path("/work") / _REL) if p.is_file()),
              Path(__file__).resolve().parents[2] / _REL)
# The counts of ../shared/data/libero_plus/README.md (libero_spatial, libero_object).
COUNTS = {"libero_spatial": 2402, "libero_object": 2521}
BY_DIMENSION = {"camera": (376, 396), "robot": (350, 398), "language": (390, 354), "light": (292, 297),
                "background": (258, 248), "noise": (351, 422), "layout": (385, 406)}


@pytest.fixture(scope="module")
def table():
    return proto.read_classification(SHARED)


def test_the_classification_file_is_read_with_upstreams_counts(table):
    assert set(table) == {"libero_spatial", "libero_object", "libero_goal", "libero_10"}
    for k, (suite, n) in enumerate(COUNTS.items()):
        assert len(table[suite]) == n
        dims = Counter(e.dimension for e in table[suite])
        assert dims == {d: c[k] for d, c in BY_DIMENSION.items()}
    assert Counter(e.level for e in table["libero_object"])[proto.UNRATED] == 3  # level 0 in the file
    assert Counter(e.level for e in table["libero_goal"])[proto.UNRATED] == 121  # null in the file


@pytest.mark.parametrize("suite", ["libero_spatial", "libero_object", "libero_goal", "libero_10"])
def test_every_classified_variant_parses_into_a_task_of_its_suite(table, suite):
    """Each of the suite's variants maps to one LIBERO task and parses as its classified
    dimension; light, background and added objects are the ones that need assets.zip."""
    tasks = lib.suite_tasks(suite)
    per_task = Counter()
    for e in table[suite]:
        task_id, v = proto.resolve(e, tasks)
        assert v.name == e.name and v.dimension == e.dimension and v.task == tasks[task_id][0]
        per_task[task_id] += 1
        if e.dimension in ("light", "background"):
            assert v.needs_assets and lp.env_name(v.task, [v]) == v.name
        elif e.dimension != "layout":
            assert not v.needs_assets
        if v.layout_part.startswith(("_level", "_moved_level")):
            assert not v.needs_assets and 1 <= v.layout[0] <= 5
            assert lp.env_name(v.task, [v]) == v.name  # the scene it names is built from its own file
    assert sorted(per_task) == list(range(len(tasks)))  # every task has variants


def test_libero_goal_layout_names_parse():
    name = lib.suite_tasks("libero_goal")[0][0]
    v = lp.parse("libero_goal", name, f"{name}_moved_level2_sample7")
    assert v.dimension == "layout" and v.layout == (2, 7) and v.layout_part == "_moved_level2_sample7"
    assert not v.needs_assets
    added = lp.parse("libero_goal", name, f"{name}_add_12")
    assert added.dimension == "layout" and added.needs_assets and added.layout == (0, 12)


def test_upstream_runs_every_variant_once_and_stratified_a_seeded_share(table):
    every, report = proto.select(table, ("libero_spatial",))
    assert len(every) == report["variants"] == 2402 == len({e.name for e in every})
    assert [e.id for e in every] == sorted(e.id for e in every)
    assert sum(c["listed"] for c in report["cells"]) == 2402
    assert all(c["run"] == c["listed"] for c in report["cells"])
    some, rep = proto.select(table, ("libero_spatial", "libero_object"), ("camera", "noise"),
                             protocol="stratified", per_cell=2, seed=0)
    assert {e.dimension for e in some} == {"camera", "noise"}
    assert all(c["run"] == min(2, c["listed"]) for c in rep["cells"])
    assert rep["variants"] == len(some) == sum(c["run"] for c in rep["cells"])
    assert rep["per_cell"] == 2 and rep["seed"] == 0
    again, _ = proto.select(table, ("libero_spatial", "libero_object"), ("camera", "noise"),
                            protocol="stratified", per_cell=2, seed=0)
    other, _ = proto.select(table, ("libero_spatial", "libero_object"), ("camera", "noise"),
                            protocol="stratified", per_cell=2, seed=1)
    assert again == some and other != some
    with pytest.raises(Wam4dError, match="needs per_cell >= 1"):
        proto.select(table, ("libero_spatial",), protocol="stratified")
    with pytest.raises(Wam4dError, match="no suite 'libero_90'.*libero_spatial"):
        proto.select(table, ("libero_90",))
    with pytest.raises(Wam4dError, match="unknown LIBERO-Plus dimension 'fog'"):
        proto.select(table, ("libero_spatial",), ("fog",))


def test_summary_per_dimension_level_and_total():
    e = [proto.Entry("libero_spatial", i, f"v{i}", d, lv)
         for i, (d, lv) in enumerate([("camera", 1), ("camera", 2), ("noise", 2), ("noise", 5)])]
    out = proto.summarise([(e[0], True), (e[1], False), (e[2], True), (e[3], True)])
    assert list(out["by_dimension"]) == ["camera", "noise"]
    assert out["by_dimension"]["camera"] == {"successes": 1, "runs": 2, "rate": 0.5}
    assert out["by_level"][2] == {"successes": 1, "runs": 2, "rate": 0.5}
    assert out["total"] == {"successes": 3, "runs": 4, "rate": 0.75}


def test_a_bad_classification_file_names_the_entry_and_field(tmp_path):
    with pytest.raises(Wam4dError, match="no LIBERO-Plus task_classification.json.*libero/libero/benchmark"):
        proto.read_classification(tmp_path / "missing.json")
    bad = tmp_path / "c.json"
    for rows, match in [([{"id": 1, "name": "x"}], r"libero_spatial\[0\]: no field 'category'"),
                        ([{"id": 1, "name": "x", "category": "Fog"}], "unknown category 'Fog'.*Camera"),
                        ([{"id": 1, "name": "x", "category": "Sensor Noise", "difficulty_level": 9}],
                         "difficulty_level 9 is not 0-5")]:
        bad.write_text(json.dumps({"libero_spatial": rows}))
        with pytest.raises(Wam4dError, match=match):
            proto.read_classification(bad)
    bad.write_text("[1, 2]")
    with pytest.raises(Wam4dError, match="expected an object of suite"):
        proto.read_classification(bad)


def test_fog_runs_libero_plus_own_corruption():
    """Fog (noise kinds 31-40) runs LIBERO-Plus's code, seeded, and leaves numpy as it was."""
    name = lib.suite_tasks("libero_spatial")[0][0]
    fog = lp.Variant("libero_spatial", name, name + "_noise_33", "noise", noise=33)
    assert fog.noise_kind == "fog" and fog.noise_severity == 3
    image = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    a, b = lp.corrupt(image, fog, 5), lp.corrupt(image, fog, 5)
    assert a.shape == image.shape and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, lp.corrupt(image, fog, 6))
    assert np.abs(a.astype(int) - image).mean() > 5  # the fog is there
    assert "float_" not in np.__dict__


def test_asset_bound_variants_need_libero_plus_assets():
    """Light, background and added-object scenes load assets.zip's files: without them the
    variant is refused naming the fix (the stock package here has none of them)."""
    name = lib.suite_tasks("libero_spatial")[0][0]
    light = f"{name}_light_3"
    assert lp.parse("libero_spatial", name, light).needs_assets
    if lp.assets_present():  # a machine where LIBERO-Plus's assets are linked in
        task = lp.LiberoPlusTask("libero_spatial", 0, light, image_size=32, cameras=("agentview",))
        assert task.variant == light
        task.close()
        return
    with pytest.raises(Wam4dError, match="assets.zip.*LIBERO_PLUS_ASSETS=.*setup_libero.sh"):
        lp.LiberoPlusTask("libero_spatial", 0, light, image_size=32, cameras=("agentview",))
