"""The spatial-softmax keypoint encoder reports where a map peaks, and its token moves with it."""

import torch

from wam4d.models.keypoints import KeypointEncoder, spatial_softmax


def test_spatial_softmax_finds_the_peak():
    maps = torch.zeros(1, 2, 9, 17)
    maps[0, 0, 0, 16] = 50.0  # top right
    maps[0, 1, 4, 8] = 50.0  # centre
    xy = spatial_softmax(maps)[0]
    assert torch.allclose(xy[0], torch.tensor([1.0, -1.0]), atol=1e-4)
    assert torch.allclose(xy[1], torch.tensor([0.0, 0.0]), atol=1e-4)
    flat = spatial_softmax(torch.zeros(1, 1, 5, 5))[0, 0]  # no peak: the centre of the image
    assert torch.allclose(flat, torch.zeros(2), atol=1e-6)


def test_token_follows_a_moving_object():
    torch.manual_seed(0)
    enc = KeypointEncoder(channels=3, width=16, keypoints=4)
    frames = -torch.ones(2, 3, 32, 32)
    frames[0, :, 10:14, 4:8] = 1.0
    frames[1, :, 10:14, 20:24] = 1.0  # the same object 16 px to the right
    coords = enc.coordinates(frames)
    assert coords.shape == (2, 4, 2) and coords.abs().max() <= 1.0
    assert (coords[1, :, 0] - coords[0, :, 0]).abs().max() > 1e-3
    assert enc(frames).shape == (2, 16)


def test_wam_dit_observation_token():
    from wam4d.models.wam_dit import build_wam_dit

    torch.manual_seed(0)
    plain = build_wam_dit("tiny", image_h=16, image_w=16, patch=8, action_chunk=4)
    model = build_wam_dit("tiny", image_h=16, image_w=16, patch=8, action_chunk=4, obs_token="keypoints")
    assert model.num_tokens == plain.num_tokens + 1 and model.n_cond == 3
    assert not any(k.startswith("obs_in") for k in plain.state_dict())
    b, n, p = 2, model.n_frame, model.patch_dim
    cond, video = torch.randn(b, n, p), torch.randn(b, *model.video_noise_shape)
    actions, state = torch.randn(b, 4, model.cfg.action_dim), torch.randn(b, model.cfg.state_dim)
    text, t = torch.randn(b, model.cfg.text_dim), torch.full((b,), 0.5)
    for m in (model, plain):  # adaLN-zero starts at the identity: open the gates to see the inputs
        for name, param in m.named_parameters():
            if "ada" in name or "action_out" in name:
                torch.nn.init.normal_(param, std=0.1)
    _, act = model(cond, video, actions, state, text, t)
    assert act.shape == (b, 4, model.cfg.action_dim)
    # the observation token reads the current frame: zero it and the actions change
    model.obs_in.proj.weight.data.zero_()
    model.obs_in.proj.bias.data.zero_()
    _, act0 = model(cond, video, actions, state, text, t)
    assert (act - act0).abs().max() > 1e-4
    causal = build_wam_dit("tiny", image_h=16, image_w=16, patch=8, action_chunk=4,
                           obs_token="keypoints", attention="causal")
    assert causal.attn_mask.shape == (causal.num_tokens, causal.num_tokens)


def test_wam_dit_observation_film():
    """``obs_cond: keypoints`` adds no token; the frame reaches the actions through the modulation."""
    from wam4d.models.wam_dit import build_wam_dit

    torch.manual_seed(0)
    plain = build_wam_dit("tiny", image_h=16, image_w=16, patch=8, action_chunk=4)
    model = build_wam_dit("tiny", image_h=16, image_w=16, patch=8, action_chunk=4, obs_cond="keypoints")
    assert model.num_tokens == plain.num_tokens and model.n_cond == 2
    assert any(k.startswith("obs_film") for k in model.state_dict())
    b, n, p = 2, model.n_frame, model.patch_dim
    cond, video = torch.randn(b, n, p), torch.randn(b, *model.video_noise_shape)
    actions, state = torch.randn(b, 4, model.cfg.action_dim), torch.randn(b, model.cfg.state_dim)
    text, t = torch.randn(b, model.cfg.text_dim), torch.full((b,), 0.5)
    for name, param in model.named_parameters():
        if "ada" in name or "action_out" in name:
            torch.nn.init.normal_(param, std=0.1)
    video_v, act = model(cond, video, actions, state, text, t)
    model.obs_film.proj.weight.data.zero_()
    model.obs_film.proj.bias.data.zero_()
    video_v0, act0 = model(cond, video, actions, state, text, t)
    assert (act - act0).abs().max() > 1e-4
    # the video tokens' own modulation does not see it (only through attention to the rest)
    assert video_v.shape == video_v0.shape
