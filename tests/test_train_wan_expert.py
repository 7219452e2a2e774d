"""The ``wan`` backbone's shared-attention action expert (``action_head.kind:
shared_attention``): one expert layer per Wan block attending to that block's video keys
and values; Wan's own forward unchanged (tiny random configs, real diffusers classes)."""

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from fixtures_train import TINY_WAN_ARGS, tiny_wan_config

from wam4d.configtools import ConfigError
from wam4d.models import BACKBONES
from wam4d.models import checkpoint as ck
from wam4d.models.wan_expert import ExpertLayer, rotate
from wam4d.train import parallel
from wam4d.train.trainer import Trainer

DATA = dict(image_h=64, image_w=64, future_frames=4, action_dim=4, action_chunk=4, state_dim=8,
            text_dim=512)
SHARED = {**TINY_WAN_ARGS, "action_head": {"kind": "shared_attention", "width": 32}}


def tiny(args=SHARED, seed=0, trained=False):
    """The tiny model; ``trained``: the zero-initialised outputs and gates drawn (as after some
    updates), so that gradients pass through every layer."""
    torch.manual_seed(seed)
    model = BACKBONES.get("wan")("default", **DATA, **args)
    if trained:
        torch.nn.init.normal_(model.action.out.weight)
        for module in model.action.modules():
            if isinstance(module, ExpertLayer):
                torch.nn.init.normal_(module.modulation.weight, std=0.2)
    return model


def inputs(model, seed=1):
    g = torch.Generator().manual_seed(seed)
    n, p = model.n_frame, model.patch_dim
    return (torch.randn(2, n, p, generator=g), torch.randn(2, 1, n, p, generator=g),
            torch.randn(2, 4, 4, generator=g), torch.randn(2, 8, generator=g),
            torch.randn(2, 512, generator=g), torch.rand(2, generator=g))


def test_the_expert_reads_wans_own_keys_and_values_and_never_writes_into_the_video():
    model, light = tiny(trained=True), tiny(TINY_WAN_ARGS)
    assert len(model.action.layers) == len(model.transformer.blocks) == 2
    args = inputs(model)
    # the same Wan weights with either head: the video branch is diffusers' forward, unchanged
    light.transformer.load_state_dict(model.transformer.state_dict())
    light.text_in.load_state_dict(model.text_in.state_dict())
    light.state_in.load_state_dict(model.state_in.state_dict())
    video, action = model(*args)
    assert torch.equal(video, light(*args)[0])
    other = list(args)
    other[2] = torch.randn(2, 4, 4)  # other noisy actions: no video token attends to them
    video2, action2 = model(*other)
    assert torch.equal(video, video2) and not torch.allclose(action, action2)
    twin = copy.deepcopy(model)  # the EMA is a deep copy: its hooks fill its own tap
    assert all(torch.equal(x, y) for x, y in zip(twin(*args), (video, action), strict=True))
    # what the expert reads of block 0 (keys rotated here, values) gives Wan's own attention back
    attn, seen = model.transformer.blocks[0].attn1, {}
    hooks = [attn.register_forward_pre_hook(lambda m, i: seen.__setitem__("in", i)),
             attn.register_forward_hook(lambda m, i, o: seen.__setitem__("out", o))]
    x = torch.cat([args[0][:, None], args[1]], 1).permute(0, 3, 1, 2).reshape(2, 8, 2, 4, 4)
    with torch.no_grad():
        model.transformer(hidden_states=x, timestep=torch.full((2, 32), 500.0),
                          encoder_hidden_states=torch.randn(2, 2, 64), return_dict=False)
        for h in hooks:
            h.remove()
        keys, values = model._tap.pop()[0]
        hidden, _, _, (cos, sin) = seen["in"]
        q = rotate(attn.norm_q(attn.to_q(hidden)).unflatten(2, (attn.heads, -1)), cos, sin)
        o = F.scaled_dot_product_attention(*(t.transpose(1, 2) for t in (q, keys, values)))
        o = attn.to_out[0](o.transpose(1, 2).flatten(2))
    assert keys.shape == values.shape == (2, 32, attn.heads, 12)
    torch.testing.assert_close(o, seen["out"], rtol=1e-5, atol=1e-6)
    assert not model._tap.keys and not model._tap.values  # cleared for the next pass


def test_the_action_loss_reaches_every_blocks_attention_not_the_last_mlp():
    def grads(args):
        model = tiny(args, trained=True)
        _, action = model(*inputs(model))
        action.square().mean().backward()
        last = model.transformer.blocks[-1]
        def reached(p):
            return bool(p.grad is not None and p.grad.abs().sum() > 0)

        return ([reached(b.attn1.to_v.weight) and reached(b.attn1.to_k.weight)
                 for b in model.transformer.blocks], reached(last.ffn.net[0].proj.weight))

    shared, light = grads(SHARED), grads(TINY_WAN_ARGS)
    assert shared == ([True, True], False)  # keys / values of every block, not what follows them
    assert light == ([True, True], True)  # the light head reads the last block's output


def test_recomputed_blocks_give_the_same_gradients():
    def run(recompute):
        model = tiny(trained=True)
        if recompute:
            parallel.checkpoint_blocks(model)
        video, action = model(*inputs(model))
        (video.square().mean() + action.square().mean()).backward()
        return [p.grad for p in model.parameters() if p.requires_grad]

    assert all(torch.equal(a, b) for a, b in zip(run(False), run(True), strict=True))


def test_trains_resumes_and_acts(tmp_path, tiny_dataset, train_cache):
    from wam4d.models.policy import load_policy

    cfg = tiny_wan_config(tmp_path / "run", tiny_dataset, train_cache, backbone_args=SHARED, ema=0.9)
    Trainer(cfg).fit()
    split = dataclasses.replace(cfg, output=str(tmp_path / "split"))
    Trainer(split).fit(until=2)
    Trainer(split, resume=True).fit()
    a, b = ck.load_checkpoint(tmp_path / "run"), ck.load_checkpoint(tmp_path / "split")
    assert a["meta"]["model_config"]["action_head"]["kind"] == "shared_attention"
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert any(k.startswith("action.layers.1.") for k in a["model"])  # one layer per Wan block
    policy = load_policy(tmp_path / "run")
    image = np.zeros((*policy.dataset_hw, 3), np.uint8)
    chunk = policy.act(image, np.zeros(policy.state_dim, np.float32), policy.instructions[0],
                       flow_steps=2, seed=0)
    assert chunk.shape == (4, 4) and np.isfinite(chunk).all()
    assert all(math.isfinite(v) for v in a["meta"]["stats"]["action_mean"])


def test_expert_options_are_checked():
    build = BACKBONES.get("wan")
    with pytest.raises(ConfigError, match="action_head.depth / heads: the shared-attention expert"):
        build("default", **DATA, **{**TINY_WAN_ARGS, "action_head": {"kind": "shared_attention",
                                                                      "depth": 4}})
    with pytest.raises(ConfigError, match="action_head.kind 'moe' is not one of"):
        build("default", **DATA, **{**TINY_WAN_ARGS, "action_head": {"kind": "moe"}})
