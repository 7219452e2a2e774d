"""Alignment losses against hand-computed values; hooks, projectors and gradient flow."""

import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from wam4d.configtools import ConfigError
from wam4d.errors import Wam4dError
from wam4d.models import blocks as B
from wam4d.models.wam_dit import build_wam_dit
from wam4d.train import align as A


def t(x):
    return torch.tensor(x, dtype=torch.float64)


# --------------------------------------------------------------- L_motion

def test_motion_loss_paper_form_by_hand():
    # one token, two frames: h turns from +x to +y (difference at 135 deg);
    # z goes from (1,0) to (1,1): after normalisation the difference points at 112.5 deg.
    h = t([[[[1.0, 0.0]], [[0.0, 1.0]]]])
    z = t([[[[1.0, 0.0]], [[1.0, 1.0]]]])
    got = A.motion_loss(h, z, prenorm=True, eps=0.0)
    assert got.item() == pytest.approx(1 - math.cos(math.radians(22.5)), abs=1e-12)


def test_motion_loss_official_no_prenorm_by_hand():
    # without pre-normalisation z's difference is (0, 1): 45 deg away from h's
    h = t([[[[1.0, 0.0]], [[0.0, 1.0]]]])
    z = t([[[[1.0, 0.0]], [[1.0, 1.0]]]])
    got = A.motion_loss(h, z, prenorm=False, eps=0.0)
    assert got.item() == pytest.approx(1 - math.cos(math.radians(45.0)), abs=1e-12)


def test_motion_loss_means_over_batch_frames_tokens():
    # 3 frames, 2 tokens: token 0 moves like h (loss 0 per pair); token 1 moves
    # opposite to h in both pairs (loss 2 each) -> mean over (F-1)*N = 4 terms.
    h = t([[[[1, 0], [1, 0]], [[0, 1], [0, 1]], [[1, 0], [1, 0]]]])
    z = t([[[[1, 0], [0, 1]], [[0, 1], [1, 0]], [[1, 0], [0, 1]]]])
    got = A.motion_loss(h, z, prenorm=True, eps=0.0)
    assert got.item() == pytest.approx((0 + 0 + 2 + 2) / 4, abs=1e-12)
    two = A.motion_loss(torch.cat([h, h]), torch.cat([z, h]), prenorm=True, eps=0.0)
    assert two.item() == pytest.approx((1.0 + 0.0) / 2, abs=1e-12)


# ----------------------------------------------------------------- L_dest

def _dest_case():
    # source tokens of z are e_x, e_y; destination tokens of z are e_x, e_y:
    # q(.|0) = softmax([1, 0]/tau). The student's sources are swapped (e_y, e_x).
    z = t([[[[1, 0], [0, 1]], [[1, 0], [0, 1]]]])
    h = t([[[[0, 1], [1, 0]], [[5, 5], [5, 5]]]])  # frame 1 of h plays no role in L_dest
    return h, z


def test_destination_loss_paper_by_hand():
    h, z = _dest_case()
    opts = A.LossOptions(tau_sim=1.0)
    # q0 = (s, 1-s), p0 = (1-s, s) with s = e/(1+e): KL = (2s-1) * 1 = tanh(1/2); same for token 1
    expected = math.tanh(0.5)
    assert A.destination_loss(h, z, opts).item() == pytest.approx(expected, abs=1e-12)
    # a temperature of 0.5 doubles the logits: KL = tanh(1) * 2
    sharp = A.destination_loss(h, z, A.LossOptions(tau_sim=0.5)).item()
    assert sharp == pytest.approx(2 * math.tanh(1.0), abs=1e-12)


def test_destination_loss_zero_when_student_matches_teacher():
    _, z = _dest_case()
    assert A.destination_loss(z * 3.0, z, A.LossOptions()).item() == pytest.approx(0.0, abs=1e-12)


def test_destination_source_weighting_and_scale_by_hand():
    # three frames so teacher motion is defined; token 1 moves, token 0 stays
    z = t([[[[1, 0], [0, 1]], [[1, 0], [1, 1]], [[1, 0], [0, 1]]]])
    # student: token 0 correct (KL 0), token 1 swapped
    h = t([[[[1, 0], [1, 0]], [[0, 0], [0, 0]], [[0, 0], [0, 0]]]])
    opts = A.LossOptions(tau_sim=1.0)
    q1 = torch.softmax(t([0.0, 1.0]), 0)
    p1 = torch.softmax(t([1.0, 0.0]), 0)
    kl1 = float((q1 * (q1.log() - p1.log())).sum())
    assert A.destination_loss(h, z, opts).item() == pytest.approx(kl1 / 2, abs=1e-12)
    # top 50 % by motion keeps only token 1; the softmax over one token is 1; x 0.5
    off = A.LossOptions(tau_sim=1.0, prenorm=False, src_topk=0.5, dest_scale=0.5)
    assert A.destination_loss(h, z, off).item() == pytest.approx(0.5 * kl1, abs=1e-7)
    # keep both: weights softmax(motion / tau_src), motion = mean over the two frame pairs
    # of the un-normalised differences = (0, 1)
    both = A.LossOptions(tau_sim=1.0, prenorm=False, src_topk=1.0, tau_src=3.0)
    w1 = math.exp(1 / 3) / (1 + math.exp(1 / 3))
    assert A.destination_loss(h, z, both).item() == pytest.approx(w1 * kl1, abs=1e-7)
    # the paper form takes the same source weighting when asked for it
    from wam4d.config import AlignConfig

    paper_topk = A.resolve_options(AlignConfig(src_topk=0.5))
    assert (paper_topk.prenorm, paper_topk.src_topk) == (True, 0.5)


def _np_softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def _np_topk_prob(score: np.ndarray, k: int, tau: float, largest: bool, eps: float) -> np.ndarray:
    order = np.argsort(-score if largest else score, kind="stable")[:k]
    logits = np.full_like(score, -np.inf)
    logits[order] = score[order] / tau
    p = _np_softmax(logits)
    return p / (p.sum() + eps)


def test_official_fastwam_equals_the_released_destination_loss_by_hand():
    """The release: source weights = softmax(tau_src 3) over the top 20 % tokens by the MEAN
    frame-pair motion; prior = softmax(tau_dest 3) over the 20 % smallest-norm destination
    tokens, added to the target logits as log(prior + 1e-6); sum(w KL) / (sum w + eps) * 0.5."""
    rng = np.random.default_rng(3)
    b, f, n, d = 2, 3, 5, 4
    h = rng.normal(size=(b, f, n, d))
    z = rng.normal(size=(b, f, n, d))
    eps, tau = 1e-6, 0.1
    unit = lambda x: x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), eps)  # noqa: E731
    num = den = 0.0
    for i in range(b):
        motion = np.linalg.norm(z[i, 1:] - z[i, :-1], axis=-1).mean(axis=0)
        w = _np_topk_prob(motion, 1, 3.0, True, eps)  # ceil(0.2 * 5) = 1 token
        prior = _np_topk_prob(np.linalg.norm(z[i, -1], axis=-1), 1, 3.0, False, eps)
        log_p = np.log(_np_softmax(unit(h[i, 0]) @ unit(z[i, -1]).T / tau))
        q = _np_softmax(unit(z[i, 0]) @ unit(z[i, -1]).T / tau + np.log(prior + 1e-6)[None])
        kl = (np.where(q > 0, q * (np.log(np.where(q > 0, q, 1)) - log_p), 0)).sum(-1)
        num += (w * kl).sum()
        den += w.sum()
    expected = 0.5 * num / (den + eps)
    from wam4d.config import AlignConfig

    opts = A.resolve_options(AlignConfig(variant="official_fastwam"))
    got = A.destination_loss(torch.tensor(h), torch.tensor(z), opts).item()
    assert got == pytest.approx(expected, rel=1e-9)
    # the previous reading (a 50/50 mixture with a uniform prior) gives another number
    assert abs(A.destination_loss(torch.tensor(h), torch.tensor(z),
                                  dataclasses.replace(opts, dest_prior=0.0)).item() - expected) > 1e-3


def test_official_motion_loss_by_hand():
    # no pre-normalisation: 1 - cos of the raw differences; a zero difference has cos 0
    h = t([[[[1, 0], [0, 0]], [[2, 0], [0, 0]]]])
    z = t([[[[0, 0], [0, 0]], [[3, 4], [0, 0]]]])
    # token 0: dh = (1, 0), dz = (3, 4): cos 0.6; token 1: both zero: cos 0
    assert A.motion_loss(h, z, prenorm=False, eps=1e-6).item() == pytest.approx(1 - 0.3, abs=1e-6)


def test_motion_mask_excludes_exactly_the_static_tokens_of_a_synthetic_field():
    # a field of 6 tokens over 3 frames: tokens 0, 2 and 5 move (in one or both pairs)
    rng = np.random.default_rng(0)
    z = np.repeat(rng.normal(size=(1, 1, 6, 8)), 3, axis=1)
    z[0, 1, 0] += 0.5
    z[0, 2, 0] += 0.5  # token 0 moves in pair 0 only
    z[0, 2, 2] -= 0.3  # token 2 moves in pair 1 only
    z[0, 1:, 5] *= 1.1  # token 5 moves in pair 0 (scaled)
    moving = A.moving_entries(torch.tensor(z), 1e-3)
    expected = np.zeros((1, 2, 6), bool)
    expected[0, 0, 0] = expected[0, 1, 2] = expected[0, 0, 5] = True
    assert np.array_equal(moving.numpy(), expected)
    # the masked loss is the mean over exactly those entries
    h = torch.tensor(rng.normal(size=(1, 3, 6, 8)))
    zt = torch.tensor(z)
    dh, dz = F.normalize(h, dim=-1).diff(dim=1), F.normalize(zt, dim=-1).diff(dim=1)
    per = 1 - (dh * dz).sum(-1) / (dh.norm(dim=-1) * dz.norm(dim=-1) + 1e-8)
    got = A.motion_loss(h, zt, moving=moving).item()
    assert got == pytest.approx(per[moving].mean().item(), rel=1e-9)
    assert A.motion_loss(h, zt).item() == pytest.approx(per.mean().item(), rel=1e-9)
    # on for exact-static teachers by default, off otherwise, and explicit settings win
    from wam4d.config import AlignConfig

    assert A.resolve_options(AlignConfig(), exact_static=True).motion_mask
    assert not A.resolve_options(AlignConfig(), exact_static=False).motion_mask
    assert not A.resolve_options(AlignConfig(motion_mask=False), exact_static=True).motion_mask


def test_variants_resolve_and_overrides_win():
    from wam4d.config import AlignConfig

    paper = A.resolve_options(AlignConfig())
    assert (paper.prenorm, paper.src_topk, paper.dest_scale, paper.tau_sim) == (True, 0.0, 1.0, 0.1)
    fast = A.resolve_options(AlignConfig(variant="official_fastwam"))
    assert (fast.prenorm, fast.src_topk, fast.dest_prior, fast.dest_scale) == (False, 0.2, 0.2, 0.5)
    ling = A.resolve_options(AlignConfig(variant="official_lingbot", src_topk=0.5))
    assert (ling.src_topk, ling.dest_prior, ling.tau_src) == (0.5, 0.0, 3.0)


# ----------------------------------------------------------------- matching

def test_pool_grid_whole_factors_and_errors():
    x = torch.arange(16, dtype=torch.float32).reshape(1, 1, 16, 1)  # 4x4 grid, row-major
    pooled = A.pool_grid(x, (4, 4), (2, 2))
    assert pooled[0, 0, :, 0].tolist() == [2.5, 4.5, 10.5, 12.5]
    assert A.pool_grid(x, (4, 4), (4, 4)) is x
    with pytest.raises(Wam4dError, match="whole factors"):
        A.pool_grid(x, (4, 4), (3, 3))
    with pytest.raises(Wam4dError, match="do not fill"):
        A.pool_grid(x, (2, 4), (2, 2))


def test_latent_frame_groups_rule():
    assert A.latent_frame_groups(3, 1) == [[0], [1], [2]]
    assert A.latent_frame_groups(9, 4) == [[0], [1, 2, 3, 4], [5, 6, 7, 8]]
    with pytest.raises(Wam4dError, match="1 \\+ 4\\*m"):
        A.latent_frame_groups(6, 4)
    x = torch.arange(5, dtype=torch.float32).reshape(1, 5, 1, 1)
    assert A.group_frames(x, A.latent_frame_groups(5, 4)).flatten().tolist() == [0.0, 2.5]


# ------------------------------------------------------------ projectors/grad

def test_frozen_projector_is_seeded_and_independent_of_global_rng():
    torch.manual_seed(0)
    a = A.frozen_projector(8, 16, 4, seed=7)
    torch.manual_seed(123)
    b = A.frozen_projector(8, 16, 4, seed=7)
    c = A.frozen_projector(8, 16, 4, seed=8)
    assert A.module_hash(a) == A.module_hash(b) != A.module_hash(c)
    assert not any(p.requires_grad for p in a.parameters())


def test_no_gradient_reaches_teacher_tokens_or_p_z():
    aligner = A.Aligner(6, 5, proj_dim=4, student_hidden=8, teacher_hidden=8, projector_seed=1,
                        options=A.LossOptions())
    h = torch.randn(2, 3, 4, 6, requires_grad=True)
    z = torch.randn(2, 3, 4, 5, requires_grad=True)  # pretend a cache tensor did require grad
    before = A.module_hash(aligner.p_z)
    losses = aligner(h, z)
    (losses["motion"] + losses["dest"]).backward()
    assert z.grad is None
    assert all(p.grad is None for p in aligner.p_z.parameters())
    assert h.grad is not None and h.grad.abs().sum() > 0
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in aligner.p_h.parameters())
    opt = torch.optim.AdamW(aligner.parameters(), lr=0.1)
    opt.step()
    assert A.module_hash(aligner.p_z) == before


def _randomise(model):
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.2)


def test_alignment_gradient_reaches_blocks_up_to_layer_only_wam_dit():
    model = build_wam_dit("tiny", image_h=16, image_w=16, patch=8, depth=4, future_frames=2,
                          action_chunk=2, text_dim=16)
    _randomise(model)
    name = B.resolve_block(model, -1)
    assert name == "blocks.2"
    b, f, n = 2, model.cfg.video_frames, model.n_frame
    aligner = A.Aligner(model.cfg.width, 3, proj_dim=4, student_hidden=8, teacher_hidden=8,
                        projector_seed=0, options=A.LossOptions())
    with B.BlockCapture(model, name, select=model.video_tokens) as cap:
        model(torch.randn(b, n, model.patch_dim), torch.randn(b, 2, n, model.patch_dim),
              torch.randn(b, 2, 4), torch.randn(b, 8), torch.randn(b, 16), torch.rand(b))
        h = cap.pop()
    assert h.shape == (b, f, n, model.cfg.width)
    losses = aligner(h, torch.randn(b, f, n, 3))
    (losses["motion"] + losses["dest"]).backward()
    for i, block in enumerate(model.blocks):
        grads = [p.grad for p in block.parameters()]
        if i <= 2:
            assert any(g is not None and g.abs().sum() > 0 for g in grads), f"block {i} got no grad"
        else:
            assert all(g is None or g.abs().sum() == 0 for g in grads), f"block {i} got grad"


def test_invalid_block_fails_listing_valid_ones():
    model = build_wam_dit("tiny", image_h=16, image_w=16, depth=3, text_dim=16)
    with pytest.raises(ConfigError, match="blocks.0, blocks.1, blocks.2"):
        B.resolve_block(model, 3)
    with pytest.raises(ConfigError, match="blocks are: blocks.0"):
        B.resolve_block(model, -1, "blocks.9")
    assert B.resolve_block(model, 0) == "blocks.0"
    assert B.resolve_block(model, -1, "blocks.1") == "blocks.1"


def test_alignment_hook_on_tiny_diffusers_wan_transformer():
    from diffusers import WanTransformer3DModel

    torch.manual_seed(0)
    wan = WanTransformer3DModel(patch_size=(1, 2, 2), num_attention_heads=2, attention_head_dim=16,
                                in_channels=4, out_channels=4, text_dim=32, freq_dim=32,
                                ffn_dim=64, num_layers=3, rope_max_seq_len=32)
    _randomise(wan)
    frames, rows, cols = 3, 4, 4
    name = B.resolve_block(wan, 1)
    assert name == "blocks.1" and B.block_names(wan) == ["blocks.0", "blocks.1", "blocks.2"]

    def select(hidden):  # Wan blocks emit [B, F*(H/2)*(W/2), dim]
        return hidden.reshape(hidden.shape[0], frames, rows * cols, hidden.shape[-1])

    aligner = A.Aligner(32, 5, proj_dim=4, student_hidden=8, teacher_hidden=8, projector_seed=0,
                        options=A.LossOptions())
    x = torch.randn(2, 4, frames, 2 * rows, 2 * cols)
    with B.BlockCapture(wan, name, select=select) as cap:
        wan(hidden_states=x, timestep=torch.tensor([10, 500]),
            encoder_hidden_states=torch.randn(2, 7, 32), return_dict=False)
        h = cap.pop()
    assert h.shape == (2, frames, rows * cols, 32)
    losses = aligner(h, torch.randn(2, frames, rows * cols, 5))
    (losses["motion"] + losses["dest"]).backward()
    got = [any(p.grad is not None and p.grad.abs().sum() > 0 for p in b.parameters())
           for b in wan.blocks]
    assert got == [True, True, False]
    with pytest.raises(ConfigError, match="blocks.0, blocks.1, blocks.2"):
        B.resolve_block(wan, 5)


def test_exact_static_teachers_are_known_from_the_cache_record():
    from wam4d.train.build import exact_static_teacher

    assert exact_static_teacher({"name": "oracle"}) and exact_static_teacher({"name": "geometric"})
    assert not exact_static_teacher({"name": "random"}) and not exact_static_teacher({"name": "nope"})
    # a null made of another cache's features keeps its source's static tokens
    assert exact_static_teacher({"name": "shuffled", "source": {"teacher": {"name": "oracle"}}})
    assert not exact_static_teacher({"name": "shuffled", "source": {"teacher": {"name": "random"}}})


# ------------------------------------------------- closed-form backward passes

def test_loss_kernels_gradcheck_including_zero_rows():
    from wam4d.train.loss_kernels import cosine_to_fixed, unit_rows

    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 3, 5, dtype=torch.float64, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: unit_rows(v, 1e-12), (x,))
    # rows at or below eps (a kink finite differences cannot check): against autograd of F.normalize
    y = torch.randn(2, 3, 5, dtype=torch.float64, generator=g)
    y[0, 1], y[1, 2] = 0.0, 1e-14
    y.requires_grad_(True)
    w = torch.randn(2, 3, 5, dtype=torch.float64, generator=g)
    (mine,) = torch.autograd.grad((unit_rows(y, 1e-12) * w).sum(), y)
    (ref,) = torch.autograd.grad((F.normalize(y, dim=-1, eps=1e-12) * w).sum(), y)
    assert torch.equal(unit_rows(y, 1e-12), F.normalize(y, dim=-1, eps=1e-12))
    assert torch.allclose(mine, ref, rtol=1e-12, atol=0)
    a = torch.randn(2, 3, 5, dtype=torch.float64, generator=g, requires_grad=True)
    b = torch.randn(2, 3, 5, dtype=torch.float64, generator=g)
    b[1, 0] = 0.0  # a static teacher token: cosine 0 with no gradient
    assert torch.autograd.gradcheck(lambda v: cosine_to_fixed(v, b, 1e-8), (a,))
    # at a = 0 the closed form gives what autograd's norm rule gives (no second term)
    a0 = torch.zeros(1, 5, dtype=torch.float64, requires_grad=True)
    cosine_to_fixed(a0, b[0, :1], 1e-8).sum().backward()
    assert torch.allclose(a0.grad, b[0, :1] / 1e-8)  # b / (||a|| ||b|| + eps) at a = 0


@pytest.mark.parametrize("prenorm", [True, False])
@pytest.mark.parametrize("masked", [False, True])
def test_motion_loss_fixed_teacher_path_equals_autograd_path(prenorm, masked):
    # training calls motion_loss with a teacher that needs no gradient (the closed-form
    # path); a teacher that needs one takes plain autograd: values and student gradients agree
    g = torch.Generator().manual_seed(5)
    h = torch.randn(3, 4, 6, 8, generator=g, requires_grad=True)
    z = torch.randn(3, 4, 6, 8, generator=g)
    z[:, 2, :3] = z[:, 1, :3]  # static entries (zero teacher difference)
    moving = A.moving_entries(z, 1e-3) if masked else None
    fast = A.motion_loss(h, z, prenorm=prenorm, moving=moving)
    (g_fast,) = torch.autograd.grad(fast, h)
    slow = A.motion_loss(h, z.clone().requires_grad_(True), prenorm=prenorm, moving=moving)
    (g_slow,) = torch.autograd.grad(slow, h)
    assert fast.item() == pytest.approx(slow.item(), rel=1e-6)
    assert torch.allclose(g_fast, g_slow, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("variant", list(A.VARIANTS))
def test_destination_loss_without_teacher_graph_equals_with(variant):
    g = torch.Generator().manual_seed(6)
    from wam4d.config import AlignConfig

    opts = A.resolve_options(AlignConfig(variant=variant))
    h = torch.randn(2, 3, 7, 5, generator=g, requires_grad=True)
    z = torch.randn(2, 3, 7, 5, generator=g)
    fast = A.destination_loss(h, z, opts)
    (g_fast,) = torch.autograd.grad(fast, h)
    slow = A.destination_loss(h, z.clone().requires_grad_(True), opts)
    (g_slow,) = torch.autograd.grad(slow, h)
    assert fast.item() == pytest.approx(slow.item(), rel=1e-6)
    assert torch.allclose(g_fast, g_slow, rtol=1e-5, atol=1e-9)
