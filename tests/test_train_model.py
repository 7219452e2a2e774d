"""wam_dit shapes, attention modes, sampling, presets; the instruction embedding."""

import numpy as np
import pytest
import torch

from wam4d.configtools import ConfigError
from wam4d.models import BACKBONES
from wam4d.models import text as T
from wam4d.models.wam_dit import PRESETS, WamDiT, WamDiTConfig, build_wam_dit


def _inputs(model, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    cfg, n, p = model.cfg, model.n_frame, model.patch_dim
    return (torch.randn(b, n, p, generator=g), torch.randn(b, cfg.future_frames, n, p, generator=g),
            torch.randn(b, cfg.action_chunk, cfg.action_dim, generator=g),
            torch.randn(b, cfg.state_dim, generator=g), torch.randn(b, cfg.text_dim, generator=g),
            torch.rand(b, generator=g))


def _randomised(**kw):
    model = build_wam_dit("tiny", image_h=16, image_w=24, text_dim=16, action_chunk=3, **kw)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
    return model.eval()


def test_registry_builds_wam_dit_and_token_layout():
    model = BACKBONES.get("wam_dit")("tiny", image_h=16, image_w=24, future_frames=2, text_dim=16)
    assert isinstance(model, WamDiT)
    assert model.cfg.grid == (2, 3) and model.n_frame == 6
    assert model.num_tokens == 3 * 6 + 2 + 8
    assert model.block_names() == ["blocks.0", "blocks.1"]
    vid, act = model(*_inputs(model))
    assert vid.shape == (2, 2, 6, 8 * 8 * 3) and act.shape == (2, 8, 4)


def test_patchify_roundtrip_and_row_major_order():
    model = build_wam_dit("tiny", image_h=16, image_w=24, text_dim=16)
    frames = torch.randn(2, 3, 3, 16, 24)
    tokens = model.patchify(frames)
    assert torch.equal(model.unpatchify(tokens), frames)
    # token 1 of a frame is the patch at row 0, column 1
    assert torch.equal(tokens[0, 0, 1].reshape(8, 8, 3).permute(2, 0, 1), frames[0, 0, :, :8, 8:16])


def test_adaln_zero_init_outputs_zero_and_blocks_start_as_identity():
    model = build_wam_dit("tiny", image_h=16, image_w=16, text_dim=16, video_prediction="velocity")
    vid, act = model(*_inputs(model))
    assert vid.abs().max() == 0 and act.abs().max() == 0


def test_x_head_at_init_predicts_no_change_so_sampling_copies_the_current_frame():
    model = build_wam_dit("tiny", image_h=16, image_w=16, text_dim=16)  # residual target, x-head
    cond, video_t, actions, state, text, t = _inputs(model)
    vid, _ = model(cond, video_t, actions, state, text, t)
    # the zero-initialised head predicts x = 0, so the velocity is x_t / t
    assert torch.allclose(vid, video_t / t.clamp_min(0.05).view(-1, 1, 1, 1), atol=1e-5)
    future, _ = model.sample(cond, state, text, steps=4, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(future, cond[:, None].expand_as(future), atol=1e-5)


def test_residual_target_round_trips_and_frame_target_is_identity():
    cond, future = torch.randn(2, 4, 192), torch.randn(2, 3, 4, 192)
    res = build_wam_dit("tiny", image_h=16, image_w=16, text_dim=16)
    assert torch.allclose(res.future_target(cond, future), future - cond[:, None])
    assert torch.allclose(res.future_from_target(cond, res.future_target(cond, future)), future, atol=1e-6)
    whole = build_wam_dit("tiny", image_h=16, image_w=16, text_dim=16, video_target="frame")
    assert torch.equal(whole.future_target(cond, future), future)
    scaled = build_wam_dit("tiny", image_h=16, image_w=16, text_dim=16, target_scale=0.25)
    assert torch.allclose(scaled.future_target(cond, future), (future - cond[:, None]) / 0.25)
    assert torch.allclose(scaled.future_from_target(cond, scaled.future_target(cond, future)), future,
                          atol=1e-5)
    with pytest.raises(ConfigError, match="target_scale"):
        build_wam_dit("tiny", image_h=16, image_w=16, text_dim=16, target_scale=0.0)


def test_target_rms_is_the_rms_of_the_change_over_the_window_frames():
    from wam4d.train.build import target_rms
    from wam4d.train.data import WindowSpec

    class Arrays:  # only the frames are read
        frames = {0: np.zeros((20, 4, 4, 3), np.uint8)}

    Arrays.frames[0][8:] = 51  # from frame 8 on every pixel is 51 grey levels brighter
    spec = WindowSpec(future_frames=2, frame_stride=4, action_chunk=4)
    # window t=0: frame 4 unchanged, frame 8 changed by 51 / 127.5 = 0.4; window t=8: unchanged
    assert target_rms(Arrays, [(0, 0), (0, 8)], spec, "residual") == pytest.approx((0.4 ** 2 / 4) ** 0.5)
    assert target_rms(Arrays, [(0, 8)], spec, "residual") == 1.0  # nothing changes: left unscaled
    assert target_rms(Arrays, [(0, 8)], spec, "frame") == pytest.approx(0.6)  # |51/127.5 - 1|


def test_rope_angles_cover_frame_row_col_and_leave_the_other_tokens_unrotated():
    from wam4d.models.wam_dit import rope_angles

    ang = rope_angles(frames=2, rows=2, cols=3, n_extra=4, head_dim=16)  # 8 pairs: 2 time, 3 + 3
    assert ang.shape == (2 * 6 + 4, 8)
    assert torch.all(ang[12:] == 0)  # task, state, actions: no position
    tok = lambda f, r, c: f * 6 + r * 3 + c  # noqa: E731  (row-major per frame)
    assert torch.allclose(ang[tok(1, 0, 0), :2], torch.tensor([1.0, 0.1]))  # time axis, base 100
    assert torch.all(ang[tok(1, 0, 0), 2:] == 0)
    assert torch.allclose(ang[tok(0, 1, 2), 2:5], torch.tensor([1.0, 100 ** (-1 / 3), 100 ** (-2 / 3)]))
    assert torch.allclose(ang[tok(0, 1, 2), 5:], 2 * torch.tensor([1.0, 100 ** (-1 / 3), 100 ** (-2 / 3)]))
    rope = build_wam_dit("tiny", image_h=16, image_w=16, text_dim=16)
    assert not hasattr(rope, "pos_spatial") and "pos_frame" not in dict(rope.named_parameters())
    old = build_wam_dit("tiny", image_h=16, image_w=16, text_dim=16, pos_embed="sincos")
    assert "pos_frame" in dict(old.named_parameters())


def test_checkpoint_configs_from_before_the_new_fields_keep_their_behaviour():
    from wam4d.models.wam_dit import config_from_checkpoint

    cfg = config_from_checkpoint({"image_h": 16, "image_w": 16, "text_dim": 16})
    assert (cfg.pos_embed, cfg.video_target, cfg.video_prediction) == ("sincos", "frame", "velocity")
    assert cfg.target_scale == 1.0
    assert config_from_checkpoint({"pos_embed": "rope"}).pos_embed == "rope"


def test_causal_attention_hides_later_frames_and_actions_from_earlier_video():
    model = _randomised(attention="causal", future_frames=2)
    cond, video, actions, state, text, t = _inputs(model)
    base_vid, _ = model(cond, video, actions, state, text, t)
    video2 = video.clone()
    video2[:, 1] += 1.0  # change the last future frame
    vid2, act2 = model(cond, video2, actions + 1.0, state, text, t)  # and the actions
    assert torch.allclose(vid2[:, 0], base_vid[:, 0], atol=1e-6)  # frame 1 cannot see frame 2
    assert not torch.allclose(vid2[:, 1], base_vid[:, 1])
    joint = _randomised(attention="joint", future_frames=2)
    a, _ = joint(cond, video, actions, state, text, t)
    b, _ = joint(cond, video2, actions, state, text, t)
    assert not torch.allclose(a[:, 0], b[:, 0])  # joint: every token sees every token


def test_causal_actions_see_the_whole_video():
    model = _randomised(attention="causal", future_frames=2)
    cond, video, actions, state, text, t = _inputs(model)
    _, a = model(cond, video, actions, state, text, t)
    video2 = video.clone()
    video2[:, 1] += 1.0
    _, b = model(cond, video2, actions, state, text, t)
    assert not torch.allclose(a, b)


def test_sampling_is_seeded_and_uses_the_step_count():
    model = _randomised(future_frames=1)
    cond, _, _, state, text, _ = _inputs(model, b=1)
    v1, a1 = model.sample(cond, state, text, steps=3, generator=torch.Generator().manual_seed(5))
    v2, a2 = model.sample(cond, state, text, steps=3, generator=torch.Generator().manual_seed(5))
    v3, a3 = model.sample(cond, state, text, steps=1, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a1, a2) and torch.equal(v1, v2)
    assert a1.shape == (1, 3, 4) and v1.shape == (1, 1, model.n_frame, model.patch_dim)
    assert not torch.allclose(a1, a3)
    with pytest.raises(ValueError, match="flow steps"):
        model.sample(cond, state, text, steps=0)


def test_presets_and_bad_shapes_fail_clearly():
    assert {"tiny", "default", "base", "large"} <= set(PRESETS)
    assert sum(p.numel() for p in build_wam_dit("default").parameters()) > 1e6
    with pytest.raises(ConfigError, match="multiple of the patch size"):
        WamDiT(WamDiTConfig(image_h=60))
    with pytest.raises(ConfigError, match="unknown wam_dit preset 'huge'"):
        build_wam_dit("huge")
    with pytest.raises(ConfigError, match="unknown option"):
        build_wam_dit("tiny", widht=3)


# ------------------------------------------------------------------ text

PARAPHRASES = {
    "reach-v3": "reach for the goal",
    "button-press-v3": "press down on the button",
    "drawer-open-v3": "pull the drawer open",
    "push-v3": "push the puck toward the goal",
    "door-open-v3": "open up the door",
    "window-close-v3": "shut the window by pushing it",
    "faucet-open-v3": "turn the faucet handle counterclockwise",
    "lever-pull-v3": "pull up the lever",
    "basketball-v3": "dunk the ball in the basket",
    "coffee-push-v3": "push the mug beneath the coffee machine",
}


def test_paraphrase_lands_nearest_its_own_task():
    from wam4d.envs.metaworld import INSTRUCTIONS

    tasks = list(INSTRUCTIONS)
    table = T.embed_texts([INSTRUCTIONS[k] for k in tasks])
    for task, text in PARAPHRASES.items():
        assert T.embed_text(text) @ T.embed_text(INSTRUCTIONS[task]) < 0.999  # a real rewording
        nearest = tasks[int(np.argmax(table @ T.embed_text(text)))]
        assert nearest == task, f"{text!r} -> {nearest}"


def test_text_embedding_is_stable_normalised_and_not_a_lookup():
    a = T.embed_text("Press the button!")
    assert a.dtype == np.float32 and a.shape == (512,)
    assert np.linalg.norm(a) == pytest.approx(1.0, abs=1e-6)
    assert np.array_equal(a, T.embed_text("press   the button"))
    assert T.embed_text("an unseen instruction about a kettle").any()
    assert np.linalg.norm(T.embed_text("open the drawer") - T.embed_text("close the drawer")) > 0.1
    assert T.embed_text("", 16).tolist() == [0.0] * 16


def test_independent_action_time_is_its_own_draw_and_leaves_the_rest_of_the_noise():
    from wam4d.train.step import draw_noise

    model = _randomised(future_frames=1)
    paired = draw_noise(model, 64, 7, torch.device("cpu"), time_shift=3.0)
    apart = draw_noise(model, 64, 7, torch.device("cpu"), time_shift=3.0, independent=True)
    assert torch.equal(apart.t, paired.t) and torch.equal(apart.video, paired.video)
    assert torch.equal(apart.action, paired.action)
    assert apart.t_action.shape == (64,) and 0 <= apart.t_action.min() and apart.t_action.max() < 1
    # uniform on its own: neither the video's time nor the draw it was shifted from
    assert not torch.allclose(apart.t_action, paired.t_action)
    assert (apart.t_action > paired.t).float().mean() > 0.2  # often less noisy than the video
    again = draw_noise(model, 64, 7, torch.device("cpu"), time_shift=3.0, independent=True)
    assert torch.equal(again.t_action, apart.t_action)  # seeded


def test_time_shift_moves_only_the_video_time_and_sampling_runs_both_together():
    from wam4d.train.step import draw_noise, shift_time

    u = torch.tensor([0.0, 0.25, 0.5, 1.0])
    assert torch.equal(shift_time(u, 1.0), u)
    assert torch.allclose(shift_time(u, 3.0), torch.tensor([0.0, 0.5, 0.75, 1.0]))
    model = _randomised(future_frames=1)
    plain = draw_noise(model, 8, 7, torch.device("cpu"))
    shifted = draw_noise(model, 8, 7, torch.device("cpu"), time_shift=3.0)
    assert plain.t_action is None and torch.equal(shifted.t_action, plain.t)  # actions: uniform
    assert torch.allclose(shifted.t, shift_time(plain.t, 3.0)) and torch.equal(shifted.video, plain.video)
    cond, video, actions, state, text, t = _inputs(model)
    same = model(cond, video, actions, state, text, t)
    both = model(cond, video, actions, state, text, t, t.clone())
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(same, both, strict=True))
    apart = model(cond, video, actions, state, text, t, 1.0 - t)
    assert not torch.allclose(apart[1], same[1])  # the actions are modulated by their own time
