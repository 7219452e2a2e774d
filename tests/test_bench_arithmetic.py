"""The arithmetic floor of cached/baseline, counted on real training steps, equals the
hand derivation of results/bench_cost/README.md (default preset: projectors 3.9 % of a step)."""

from wam4d.bench.arithmetic import floor, step_macs
from wam4d.bench.cost import _trainer


def test_the_counted_floor_of_the_default_preset_is_its_projectors_share(tmp_path, tiny_dataset, tiny_cache):
    """Per training token (202: 3 frames x 64 video tokens, 2 conditioning, 8 action), forward:
    a block of width 128 costs 12 w^2 + 2 x 202 w, P_h 2 w^2 on the 192 video tokens and P_z
    (56 -> 128 -> 128, frozen: forward only, a third of a trained layer's cost) 23.6 k per video
    token; together 3.9 % of the 4 blocks. The count adds the losses' products and the
    latent encoder, so it may differ by a few tenths of a point."""
    from fixtures_train import tiny_train_config

    cfg = tiny_train_config(tmp_path / "run", tiny_dataset, tiny_cache, preset="default", image_size=64,
                            patch=8, future_frames=2, frame_stride=4, action_chunk=8, batch_size=2)
    macs = {m: step_macs(_trainer(cfg, m, tmp_path)) for m in ("baseline", "cached")}
    w, tokens, video = 128, 202, 192
    model = 4 * (12 * w**2 + 2 * tokens * w)
    p_h = 2 * w**2 * video / tokens
    p_z = (56 * 128 + 128 * 128) * video / tokens / 3
    by_hand = (p_h + p_z) / model
    assert abs(by_hand - 0.039) < 0.001
    counted = floor(macs)
    assert counted is not None and abs(counted["floor"] - by_hand) < 0.004, (counted, by_hand)
    assert floor({"baseline": macs["baseline"]}) is None  # no cached mode measured: no floor
