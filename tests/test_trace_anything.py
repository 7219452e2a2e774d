"""The Trace Anything teacher: architecture, checkpoint loading, joint attention, encodings."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest
import torch

from wam4d.configtools import ConfigError
from wam4d.errors import Wam4dError
from wam4d.extract.teacher import Clip
from wam4d.extract.trace_anything import TraceAnythingTeacher, state_dict_keys
from wam4d.extract.trace_anything_layers import (
    EVAL_ATTENTION_FACTOR,
    PRESETS,
    apply_rope_2d,
    block_diagonal_mask,
    build_net,
    time_indices,
    time_table,
)

TINY = {"preset": "tiny", "init": "random", "seed": 3, "height": 32, "width": 48,
        "device": "cpu"}


def tiny_teacher(**over) -> TraceAnythingTeacher:
    return TraceAnythingTeacher.from_args({**TINY, **over})


def clip_of(frames: np.ndarray, episode: int = 0) -> Clip:
    return Clip(episode=episode, camera="observation.images.corner3",
                frame_ids=np.arange(len(frames), dtype=np.int64), frames=frames)


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, size=(4, 40, 56, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def tiny_state_file(tmp_path_factory) -> tuple:
    """A state dict saved from the tiny network (seed 3), in the released file's naming."""
    teacher = tiny_teacher()
    state = {k: v.clone() for k, v in teacher.net.state_dict().items()}
    path = tmp_path_factory.mktemp("ta") / "bare.pt"
    torch.save(state, path)
    return path, state


def test_full_preset_parameter_counts_and_key_names():
    net = build_net(PRESETS["full"], "meta")
    enc = sum(p.numel() for p in net.encoder.parameters())
    dec = sum(p.numel() for p in net.decoder.parameters())
    assert round(enc / 1e6, 2) == 303.10
    assert round(dec / 1e6, 2) == 303.36
    assert round((enc + dec) / 1e6, 2) == 606.46
    assert all(p.device.type == "meta" for p in net.parameters())

    block = ["norm1.weight", "norm1.bias", "attn.qkv.weight", "attn.qkv.bias", "attn.proj.weight",
             "attn.proj.bias", "norm2.weight", "norm2.bias", "mlp.fc1.weight", "mlp.fc1.bias",
             "mlp.fc2.weight", "mlp.fc2.bias"]
    expected = {"encoder.patch_embed.proj.weight", "encoder.patch_embed.proj.bias",
                "encoder.enc_norm.weight", "encoder.enc_norm.bias",
                "decoder.decoder_embed.weight", "decoder.decoder_embed.bias",
                "decoder.dec_norm.weight", "decoder.dec_norm.bias"}
    for i in range(24):
        expected |= {f"encoder.enc_blocks.{i}.{b}" for b in block}
        expected |= {f"decoder.dec_blocks.{i}.{b}" for b in block}
    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert set(shapes) == expected == set(state_dict_keys("full"))
    assert shapes["encoder.patch_embed.proj.weight"] == (1024, 3, 16, 16)
    assert shapes["encoder.enc_blocks.0.attn.qkv.bias"] == (3072,)
    assert shapes["decoder.dec_blocks.23.mlp.fc1.weight"] == (4096, 1024)
    assert shapes["decoder.decoder_embed.weight"] == (1024, 1024)
    assert net.encoder.enc_norm.eps == 1e-6 and net.decoder.dec_norm.eps == 1e-6
    assert net.encoder.enc_blocks[0].norm1.eps == 1e-5
    head_dim = 1024 // 16
    assert net.encoder.enc_blocks[0].attn.scale == pytest.approx(head_dim ** -0.5)
    assert net.decoder.dec_blocks[0].attn.scale == pytest.approx(
        head_dim ** -0.5 * math.sqrt(math.log(137) / math.log(20)))
    assert net.decoder.dec_blocks[0].attn.rope_base is None
    assert net.encoder.enc_blocks[0].attn.rope_base == 100.0


def test_tiny_encodes_a_clip_with_the_documented_shape(frames):
    teacher = tiny_teacher()
    assert teacher.grid(128, 128) == (2, 3)
    assert teacher.feature_dims() == {"dec": 64}
    out = teacher.encode(clip_of(frames))
    assert set(out) == {"dec"}
    assert out["dec"].shape == (4, 2 * 3, 64) and out["dec"].dtype == np.float32
    assert np.isfinite(out["dec"]).all()
    # dec_norm output: per-token mean 0, unit variance (weights are 1/0 at init)
    assert np.allclose(out["dec"].mean(-1), 0, atol=1e-4)
    assert np.allclose(out["dec"].std(-1), 1, atol=1e-2)
    # reproducible: same seed -> same features; another seed -> different ones
    np.testing.assert_array_equal(out["dec"], tiny_teacher().encode(clip_of(frames))["dec"])
    assert not np.allclose(out["dec"], tiny_teacher(seed=4).encode(clip_of(frames))["dec"])


def test_pixels_are_resized_and_scaled_to_minus_one_one():
    teacher = tiny_teacher()
    frames = np.zeros((2, 20, 30, 3), dtype=np.uint8)
    frames[1] = 255
    x = teacher.preprocess(frames)
    assert tuple(x.shape) == (2, 3, 32, 48) and x.dtype == torch.float32
    assert torch.all(x[0] == -1.0) and torch.all(x[1] == 1.0)
    mid = teacher.preprocess(np.full((1, 32, 48, 3), 51, dtype=np.uint8))
    assert torch.allclose(mid, torch.tensor(51 / 255 * 2 - 1))


def test_state_dict_round_trips_through_all_wrapper_forms(tmp_path, frames, tiny_state_file):
    bare_path, state = tiny_state_file
    reference = tiny_teacher().encode(clip_of(frames))["dec"]
    head = {"ds_head_track.dpt.head.0.weight": torch.zeros(3, 3),
            "ds_head_time.scratch.bias": torch.zeros(2)}
    wrapped = tmp_path / "wrapped.pt"
    torch.save({"state_dict": state, "epoch": 3}, wrapped)
    prefixed = tmp_path / "prefixed.pt"
    torch.save({"state_dict": {f"net.{k}": v for k, v in {**state, **head}.items()}}, prefixed)
    for path in (bare_path, wrapped, prefixed):
        teacher = tiny_teacher(init="weights", weights=str(path), seed=0)
        np.testing.assert_allclose(teacher.encode(clip_of(frames))["dec"], reference, atol=1e-6)
        fp = teacher.fingerprint()
        assert fp["weights"]["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
        assert not teacher.net.training
        assert not any(p.requires_grad for p in teacher.net.parameters())
    assert teacher.ignored_keys == sorted(head)
    assert tiny_teacher().fingerprint()["weights"] == {"init": "random", "seed": 3}


@pytest.mark.parametrize("damage", ["missing", "shape", "unexpected"])
def test_bad_state_dict_is_rejected_naming_the_key(tmp_path, tiny_state_file, damage):
    _, state = tiny_state_file
    state = dict(state)
    key = "decoder.dec_blocks.1.attn.proj.weight"
    if damage == "missing":
        del state[key]
    elif damage == "shape":
        state[key] = torch.zeros(64, 63)
    else:
        key = "decoder.extra_token"
        state[key] = torch.zeros(4)
    path = tmp_path / f"{damage}.pt"
    torch.save(state, path)
    teacher = tiny_teacher(init="weights", weights=str(path), seed=0)
    with pytest.raises(Wam4dError, match=key.replace(".", r"\.")) as err:
        teacher.encode(clip_of(np.zeros((2, 32, 48, 3), np.uint8)))
    assert str(path) in str(err.value)


class _NotATensor:
    pass


def test_non_tensor_checkpoints_are_refused(tmp_path, tiny_state_file):
    _, state = tiny_state_file
    for name, obj, message in (("obj.pt", {**state, "extra": _NotATensor()}, "weights_only"),
                               ("int.pt", {**state, "step": 3}, "'step' is a int"),
                               ("list.pt", [1, 2], "expected a state dict")):
        torch.save(obj, tmp_path / name)
        teacher = tiny_teacher(init="weights", weights=str(tmp_path / name), seed=0)
        with pytest.raises(Wam4dError, match=message):
            teacher.net  # noqa: B018 - building the network loads the file


def test_config_and_clip_errors(tmp_path):
    with pytest.raises(ConfigError, match="init: random"):
        TraceAnythingTeacher.from_args({"preset": "tiny"})
    with pytest.raises(ConfigError, match="multiple of 16"):
        tiny_teacher(height=30)
    with pytest.raises(ConfigError, match="landscape"):
        tiny_teacher(height=64, width=48)
    with pytest.raises(Wam4dError, match="does not exist"):
        tiny_teacher(init="weights", weights=str(tmp_path / "nope.pt"))
    with pytest.raises(ConfigError, match="unknown key"):
        tiny_teacher(frames=3)
    teacher = tiny_teacher(max_frames=3)
    with pytest.raises(Wam4dError, match=r"episode 7.*max_frames=3.*clip_frames"):
        teacher.encode(clip_of(np.zeros((4, 32, 48, 3), np.uint8), episode=7))
    with pytest.raises(Wam4dError, match="uint8"):
        teacher.encode(clip_of(np.zeros((2, 32, 48, 3), np.float32)))


def test_frames_attend_jointly_and_encoder_batching_is_invisible(frames):
    teacher = tiny_teacher()
    net = teacher.net
    x = teacher.preprocess(frames)
    changed = x.clone()
    changed[3] = -changed[3]
    with torch.no_grad():
        base = net(x, encoder_batch=4)
        other = net(changed, encoder_batch=4)
        # encoder batching only changes memory use, not features
        torch.testing.assert_close(net(x, encoder_batch=1), base, atol=1e-5, rtol=1e-5)
        # per-frame (block-diagonal) attention as a control: then frames 0-2 would not change
        mask = block_diagonal_mask(4, base.shape[1])
        torch.testing.assert_close(net(x, 4, mask)[:3], net(changed, 4, mask)[:3])
    assert not torch.allclose(net(x, 4, mask)[:3], base[:3], atol=1e-3)
    # joint attention: changing frame 3 changes the features of every other frame
    for i in range(3):
        assert (other[i] - base[i]).abs().max() > 1e-3, f"frame {i} ignored frame 3"


def test_rope_rotates_pairs_by_hand_computed_angles():
    head_dim, base = 16, 100.0
    half = head_dim // 2  # 8 channels for rows, 8 for columns; 4 frequencies each
    pos = torch.tensor([[0, 0], [2, 5], [7, 3]])
    for k in range(half // 2):
        for offset, axis in ((0, 0), (half, 1)):  # row half, then column half
            x = torch.zeros(1, 1, 3, head_dim)
            x[..., offset + k] = 1.0  # unit vector on channel k of this half
            y = apply_rope_2d(x, pos, base)[0, 0]
            for n in range(3):
                angle = pos[n, axis].item() * base ** (-2 * k / half)
                expect = torch.zeros(head_dim)
                expect[offset + k] = math.cos(angle)
                expect[offset + k + half // 2] = math.sin(angle)
                torch.testing.assert_close(y[n], expect, atol=1e-6, rtol=0)
    # norms are preserved and position 0 is the identity
    v = torch.randn(2, 3, 3, head_dim)
    r = apply_rope_2d(v, pos, base)
    torch.testing.assert_close(r.norm(dim=-1), v.norm(dim=-1))
    torch.testing.assert_close(r[:, :, 0], v[:, :, 0])


def test_time_table_and_frame_indices_by_hand():
    dim = 1024
    table = time_table(1000, dim)
    assert tuple(table.shape) == (1000, dim) and table.dtype == torch.float32
    for p in (0, 1, 249, 999):
        for j in (0, 1, 100, 511):
            w = 1.0 / 10000 ** (j / (dim / 2))
            assert table[p, j].item() == pytest.approx(math.sin(p * w), abs=1e-6)
            assert table[p, dim // 2 + j].item() == pytest.approx(math.cos(p * w), abs=1e-6)
    assert time_indices(5).tolist() == [0, 249, 499, 749, 999]  # floor(999 * i / 4)
    assert time_indices(3).tolist() == [0, 499, 999]
    assert time_indices(1).tolist() == [0]
    assert time_indices(40)[[0, 1, 2, 39]].tolist() == [0, 25, 51, 999]  # 999/39 = 25.6
    assert EVAL_ATTENTION_FACTOR == pytest.approx(1.281534, abs=1e-6)


def test_time_embedding_tells_identical_frames_apart(frames):
    """Two copies of one frame differ only by their clip time, and so do their features."""
    teacher = tiny_teacher()
    twin = teacher.encode(clip_of(frames[[0, 0]]))["dec"]
    assert not np.allclose(twin[0], twin[1], atol=1e-3)
    triple = teacher.encode(clip_of(frames[[0, 0, 0]]))["dec"]
    assert not np.allclose(triple[1], twin[1], atol=1e-3)  # t = 0.5 vs t = 1


def _hand_block(block, x, scale, rope_pos=None):
    """A transformer block written out with explicit softmax attention."""
    heads = block.attn.heads
    h = torch.nn.functional.layer_norm(x, x.shape[-1:], block.norm1.weight, block.norm1.bias, 1e-5)
    qkv = h @ block.attn.qkv.weight.T + block.attn.qkv.bias
    q, k, v = (t.unflatten(-1, (heads, -1)).transpose(0, 1) for t in qkv.chunk(3, dim=-1))
    if rope_pos is not None:
        q, k = (apply_rope_2d(t[None], rope_pos, 100.0)[0] for t in (q, k))
    weights = torch.softmax(q @ k.transpose(-1, -2) * scale, dim=-1)
    a = (weights @ v).transpose(0, 1).flatten(-2)
    x = x + a @ block.attn.proj.weight.T + block.attn.proj.bias
    h = torch.nn.functional.layer_norm(x, x.shape[-1:], block.norm2.weight, block.norm2.bias, 1e-5)
    h = torch.nn.functional.gelu(h @ block.mlp.fc1.weight.T + block.mlp.fc1.bias)
    return x + h @ block.mlp.fc2.weight.T + block.mlp.fc2.bias


def test_network_matches_a_hand_written_forward(frames):
    """Patch conv, RoPE encoder, time table, scaled joint decoder and norms, spelled out."""
    teacher = tiny_teacher()
    net, spec = teacher.net, teacher.spec
    images = teacher.preprocess(frames[:3])
    with torch.no_grad():
        got = net(images)
        p = spec.patch
        patches = images.unfold(2, p, p).unfold(3, p, p)  # [T, 3, 2, 3, p, p]
        patches = patches.permute(0, 2, 3, 1, 4, 5).reshape(3, 6, -1)
        x = patches @ net.encoder.patch_embed.proj.weight.reshape(spec.dim, -1).T
        x = x + net.encoder.patch_embed.proj.bias
        pos = torch.tensor([[r, c] for r in range(2) for c in range(3)])
        enc_scale = (spec.dim // spec.heads) ** -0.5
        x = torch.stack([_hand_block_stack(net.encoder.enc_blocks, f, enc_scale, pos) for f in x])
        x = torch.nn.functional.layer_norm(x, (spec.dim,), net.encoder.enc_norm.weight,
                                           net.encoder.enc_norm.bias, 1e-6)
        x = x @ net.decoder.decoder_embed.weight.T + net.decoder.decoder_embed.bias
        x = x + time_table(1000, spec.dim)[[0, 499, 999]][:, None, :]
        x = _hand_block_stack(net.decoder.dec_blocks, x.reshape(18, -1),
                              enc_scale * math.sqrt(math.log(137) / math.log(20)), None)
        want = torch.nn.functional.layer_norm(x, (spec.dim,), net.decoder.dec_norm.weight,
                                              net.decoder.dec_norm.bias, 1e-6).reshape(3, 6, -1)
    torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-4)


def _hand_block_stack(blocks, x, scale, pos):
    for block in blocks:
        x = _hand_block(block, x, scale, pos)
    return x


def test_bf16_autocast_path_is_close_to_fp32_and_fingerprinted(frames):
    """The CUDA precision (bf16 autocast), exercised on the CPU."""
    fp32, bf16 = tiny_teacher(), tiny_teacher(precision="bf16")
    a = fp32.encode(clip_of(frames))["dec"]
    b = bf16.encode(clip_of(frames))["dec"]
    assert b.dtype == np.float32 and not np.array_equal(a, b)
    assert np.abs(a - b).max() < 0.1 and np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.999
    assert (fp32.fingerprint()["precision"], bf16.fingerprint()["precision"]) == ("fp32", "bf16")
    assert fp32.fingerprint() != tiny_teacher(height=48).fingerprint()


def test_wam4d_extract_with_tiny_random_writes_a_valid_cache(tiny_dataset, tmp_path, capsys):
    from wam4d.cli.commands import main
    from wam4d.extract.clips import build_clip
    from wam4d.extract.teacher import split_clips
    from wam4d.store.cache import FeatureCache

    view = "observation.images.corner3"
    args = {**TINY, "seed": 5}
    out = tmp_path / "cache"
    argv = ["extract", f"--extract.dataset={tiny_dataset}", f"--extract.output={out}",
            "--extract.teacher=trace_anything", f"--extract.teacher_args={json.dumps(args)}",
            "--extract.clip_frames=24", "--store.dtype=float32"]
    assert main(argv) == 0
    cache = FeatureCache.open(out)
    assert cache.views == [view] and cache.features(view) == {"dec": 64}
    assert cache.grid(view) == (2, 3)
    assert cache.num_episodes == 4 and cache.missing_episodes() == []
    teacher_fp = cache.provenance["teacher"]
    assert teacher_fp["name"] == "trace_anything" and teacher_fp["weights"] == {"init": "random",
                                                                                "seed": 5}
    assert cache.provenance["preprocessing"]["clip_policy"]["clip_frames"] == 24
    ep = 1
    length = cache.episode_length(ep)
    clips = split_clips(length, 24)
    np.testing.assert_array_equal(cache.frame_ids(ep), np.arange(length))
    np.testing.assert_array_equal(cache.clip_ids(ep), np.concatenate(
        [np.full(len(c), i) for i, c in enumerate(clips)]))
    # the cached features are the teacher's output on the same decoded clip
    ids = clips[1]
    clip = build_clip(tiny_dataset, ep, view, ids, geometry=False)
    want = TraceAnythingTeacher.from_args(args).encode(clip)["dec"]
    np.testing.assert_allclose(cache.read(view, "dec", ep, ids), want, atol=1e-5)
    assert main([*argv, "--resume"]) == 0  # nothing left to do

    # a clip policy longer than max_frames is refused before any work, naming the episode and the fix
    bad = tmp_path / "bad"
    small = json.dumps({**args, "max_frames": 8})
    rc = main(["extract", f"--extract.dataset={tiny_dataset}", f"--extract.output={bad}",
               "--extract.teacher=trace_anything", f"--extract.teacher_args={small}",
               "--extract.clip_frames=24"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "episode 0" in err and "max_frames=8" in err and "extract.clip_frames" in err
    assert not (bad / "extract_summary.json").exists()
    assert not bad.with_name("bad.extract_summary.json").exists()
