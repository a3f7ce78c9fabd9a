"""A numeric oracle for the spatial encoder (VGGT aggregator + DINOv2 patch embedding).

The oracle below is a deliberately plain re-implementation, written from the VGGT paper
(Wang et al., CVPR 2025) and the released VGGT / DINOv2 layout, with the causal-over-frames
rule of the streaming VGGT that FutureNav runs. It reads nothing from our code but the
``state_dict`` tensors (by parameter name) and the config's sizes; every operation is spelled
out in float64 with explicit loops over frames, heads and channel pairs:

* input: pixels in [0, 1] normalised with the ImageNet mean/std (VGGT's ``_RESNET_MEAN/STD``);
* DINOv2 ViT with registers: 14x14 patch projection as unfold + matmul, ``[cls; patches]`` plus
  the learned position table (resampled plainly when the patch grid is not the stored square
  grid), register tokens inserted after cls, pre-norm blocks (LayerNorm eps 1e-6, layer scale,
  GELU MLP), final LayerNorm, patch tokens kept (``x_norm_patchtokens``);
* aggregator: per frame ``[camera; registers; patches]`` where the first frame of a sequence
  takes token set 0 and every later frame token set 1; special tokens at RoPE position (0, 0),
  patch (r, c) at (r + 1, c + 1); ``depth`` layers of (frame block, global block), each a
  pre-norm block with qk-LayerNorm, 2-D RoPE, layer scale and a GELU MLP; frame attention within
  one frame, global attention over the sequence with frame k seeing frames 0..k;
* features: the patch tokens of layer ``feature_layer`` (-2), ``[frame-block output;
  global-block output]`` of that layer.

Tests compare our module in float64 (``module.double()``) with the oracle at 1e-5.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from fnav_train.model.spatial.config import VGGTConfig
from fnav_train.model.spatial.encoder import VGGTSpatialEncoder

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# Measured gap ours-vs-oracle: ~3e-7 (56x56), ~7e-7 (42x70). It comes from the two float32 steps
# our module keeps in float64 mode (pixel normalisation, and the position-table resampling, which
# DINOv2 also does in float32); with both lifted to float64 the two agree to ~4e-15.
TOL = dict(atol=1e-5, rtol=1e-5)

# Tiny, but with a 2-block backbone so the DINOv2 stack is more than one block deep; depth 3 so
# the feature layer (-2 -> layer 1) is neither the first nor the last layer.
CONFIG = dataclasses.replace(VGGTConfig.tiny(), backbone_depth=2)
SQUARE = (CONFIG.img_size, CONFIG.img_size)  # 56x56: the stored 4x4 position grid, no resampling
WIDE = (42, 70)  # a 3x5 grid: position table shrunk along rows and stretched along columns


# --------------------------------------------------------------------------------------------
# The oracle: plain float64 functions over a dict of weights.
# --------------------------------------------------------------------------------------------


def layer_norm(x, weight, bias, eps):
    mean = x.mean(dim=-1, keepdim=True)
    variance = ((x - mean) ** 2).mean(dim=-1, keepdim=True)
    return (x - mean) / torch.sqrt(variance + eps) * weight + bias


def gelu(x):
    """Exact GELU, x * Phi(x)."""
    return 0.5 * x * (1.0 + torch.erf(x / math.sqrt(2.0)))


def linear(x, w, prefix):
    return x @ w[prefix + ".weight"].T + w[prefix + ".bias"]


def rope_2d(x, positions, base):
    """2-D rotary embedding of one head's queries or keys.

    x: [N, d]; positions: [N, 2] as (row, column). The first d/2 channels rotate with the row,
    the last d/2 with the column. Within an axis of width m = d/2, channel j is paired with
    channel j + m/2 and the pair is rotated by the angle ``position * base ** (-2 j / m)``.

    Convention: VGGT's RoPE is the CroCo/DUSt3R 2-D RoPE (row half first, "rotate-half" pairing
    j <-> j + m/2). RoFormer's original 1-D RoPE pairs adjacent channels (2j, 2j + 1) instead;
    the two differ by a fixed channel permutation, so only the convention the released VGGT-1B
    weights were trained with gives their features. We match that one (base 100, VGGT's
    default frequency); an adjacent-pair variant of our RoPE fails these tests.
    """
    out = x.clone()
    d = x.shape[-1]
    m = d // 2
    for axis in range(2):  # 0: row (first half of the channels), 1: column (second half)
        offset = axis * m
        position = positions[:, axis].to(torch.float64)
        for j in range(m // 2):
            angle = position * base ** (-2.0 * j / m)
            cos, sin = torch.cos(angle), torch.sin(angle)
            a, b = x[:, offset + j], x[:, offset + j + m // 2]
            out[:, offset + j] = a * cos - b * sin
            out[:, offset + j + m // 2] = b * cos + a * sin
    return out


def attention(
    queries_in, keys_in, w, prefix, num_heads, q_positions=None, k_positions=None, qk_norm=False, rope_base=None
):
    """Multi-head attention of the tokens ``queries_in`` [Nq, C] over ``keys_in`` [Nk, C].

    Written as one call per query set so that the caller states explicitly which tokens each
    query may see (a frame alone, or frames 0..k).
    """
    width = queries_in.shape[-1]
    head_dim = width // num_heads
    qkv_weight, qkv_bias = w[prefix + ".qkv.weight"], w[prefix + ".qkv.bias"]
    # Rows of the qkv projection: [queries; keys; values], each split head by head.
    q_all = queries_in @ qkv_weight[:width].T + qkv_bias[:width]
    k_all = keys_in @ qkv_weight[width : 2 * width].T + qkv_bias[width : 2 * width]
    v_all = keys_in @ qkv_weight[2 * width :].T + qkv_bias[2 * width :]
    heads = []
    for h in range(num_heads):
        cols = slice(h * head_dim, (h + 1) * head_dim)
        q, k, v = q_all[:, cols], k_all[:, cols], v_all[:, cols]
        if qk_norm:
            q = layer_norm(q, w[prefix + ".q_norm.weight"], w[prefix + ".q_norm.bias"], 1e-5)
            k = layer_norm(k, w[prefix + ".k_norm.weight"], w[prefix + ".k_norm.bias"], 1e-5)
        if rope_base is not None:
            q = rope_2d(q, q_positions, rope_base)
            k = rope_2d(k, k_positions, rope_base)
        scores = q @ k.T / math.sqrt(head_dim)
        scores = scores - scores.max(dim=-1, keepdim=True).values
        probabilities = torch.exp(scores)
        probabilities = probabilities / probabilities.sum(dim=-1, keepdim=True)
        heads.append(probabilities @ v)
    return linear(torch.cat(heads, dim=-1), w, prefix + ".proj")


def mlp(x, w, prefix):
    return linear(gelu(linear(x, w, prefix + ".fc1")), w, prefix + ".fc2")


def block(
    queries, context, w, prefix, num_heads, eps, q_positions=None, k_positions=None, qk_norm=False, rope_base=None
):
    """Pre-norm transformer block with layer scale on both residual branches.

    ``queries`` are the tokens this block updates; ``context`` the tokens they attend to
    (the queries themselves included), both as they enter the block.
    """
    n1w, n1b = w[prefix + ".norm1.weight"], w[prefix + ".norm1.bias"]
    attended = attention(
        layer_norm(queries, n1w, n1b, eps),
        layer_norm(context, n1w, n1b, eps),
        w,
        prefix + ".attn",
        num_heads,
        q_positions,
        k_positions,
        qk_norm,
        rope_base,
    )
    x = queries + w[prefix + ".ls1.gamma"] * attended
    x = x + w[prefix + ".ls2.gamma"] * mlp(
        layer_norm(x, w[prefix + ".norm2.weight"], w[prefix + ".norm2.bias"], eps), w, prefix + ".mlp"
    )
    return x


def cubic(t, a=-0.5):
    """Keys' cubic convolution kernel; a = -0.5 is the antialiased (PIL-style) bicubic filter."""
    t = abs(t)
    if t < 1:
        return (a + 2) * t**3 - (a + 3) * t**2 + 1
    if t < 2:
        return a * t**3 - 5 * a * t**2 + 8 * a * t - 4 * a
    return 0.0


def antialiased_bicubic_weights(in_size, out_size):
    """[out, in] resampling matrix of antialiased bicubic interpolation (half-pixel centres).

    Output sample i sits at input coordinate ``(i + 0.5) * in / out``; when shrinking, the
    kernel is stretched by the scale (the antialiasing); weights are renormalised to sum to 1
    over the input samples that exist (no padding at the borders).
    """
    scale = in_size / out_size
    stretch = max(scale, 1.0)
    support = 2.0 * stretch
    weights = torch.zeros(out_size, in_size, dtype=torch.float64)
    for i in range(out_size):
        centre = scale * (i + 0.5)
        first = max(int(centre - support + 0.5), 0)
        last = min(int(centre + support + 0.5), in_size)
        for j in range(first, last):
            weights[i, j] = cubic((j + 0.5 - centre) / stretch)
        weights[i] /= weights[i].sum()
    return weights


def position_table(pos_embed, rows, columns):
    """DINOv2's learned table [1 + M*M, C] for a rows x columns patch grid: [cls; patches]."""
    stored = pos_embed.shape[0] - 1
    side = math.isqrt(stored)
    if rows == side and columns == side:
        return pos_embed
    grid = pos_embed[1:].reshape(side, side, -1)
    along_rows = antialiased_bicubic_weights(side, rows)
    along_columns = antialiased_bicubic_weights(side, columns)
    resampled = torch.zeros(rows, columns, grid.shape[-1], dtype=torch.float64)
    for r in range(rows):
        for c in range(columns):
            for i in range(side):
                for j in range(side):
                    resampled[r, c] += along_rows[r, i] * along_columns[c, j] * grid[i, j]
    return torch.cat((pos_embed[:1], resampled.reshape(rows * columns, -1)), dim=0)


def patchify(image, patch):
    """[3, H, W] -> [rows * columns, 3 * patch * patch], patches in row-major order, each
    flattened as (channel, y, x) like a convolution kernel."""
    _, height, width = image.shape
    rows = []
    for r in range(height // patch):
        for c in range(width // patch):
            rows.append(image[:, r * patch : (r + 1) * patch, c * patch : (c + 1) * patch].reshape(-1))
    return torch.stack(rows)


def dinov2_patch_tokens(image, w, config):
    """One normalised frame [3, H, W] -> DINOv2 normalised patch tokens [rows * columns, C]."""
    p = config.patch_size
    rows, columns = image.shape[1] // p, image.shape[2] // p
    conv_weight = w["patch_embed.patch_embed.proj.weight"].reshape(config.embed_dim, -1)
    tokens = patchify(image, p) @ conv_weight.T + w["patch_embed.patch_embed.proj.bias"]
    tokens = torch.cat((w["patch_embed.cls_token"][0], tokens), dim=0)
    tokens = tokens + position_table(w["patch_embed.pos_embed"][0], rows, columns)
    tokens = torch.cat((tokens[:1], w["patch_embed.register_tokens"][0], tokens[1:]), dim=0)
    for index in range(config.backbone_depth):
        tokens = block(tokens, tokens, w, f"patch_embed.blocks.{index}", config.backbone_num_heads, 1e-6)
    tokens = layer_norm(tokens, w["patch_embed.norm.weight"], w["patch_embed.norm.bias"], 1e-6)
    return tokens[1 + config.num_register_tokens :]


def oracle_features(frames, weights, config):
    """One sequence [S, 3, H, W] in [0, 1] -> features [S, patches, 2 * C], frame k seeing
    frames 0..k in global attention."""
    w = {name: tensor.detach().to(torch.float64) for name, tensor in weights.items()}
    frames = frames.to(torch.float64)
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float64).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float64).view(3, 1, 1)
    p = config.patch_size
    rows, columns = frames.shape[-2] // p, frames.shape[-1] // p
    num_special = 1 + config.num_register_tokens

    positions = [(0, 0)] * num_special + [(r + 1, c + 1) for r in range(rows) for c in range(columns)]
    positions = torch.tensor(positions, dtype=torch.float64)

    tokens = []  # per frame: [T, C]
    for k in range(frames.shape[0]):
        patches = dinov2_patch_tokens((frames[k] - mean) / std, w, config)
        which = 0 if k == 0 else 1
        camera = w["camera_token"][0, which]  # [1, C]
        registers = w["register_token"][0, which]  # [R, C]
        tokens.append(torch.cat((camera, registers, patches), dim=0))

    heads = config.num_heads
    base = config.rope_frequency
    feature_layer = config.depth + config.feature_layer if config.feature_layer < 0 else config.feature_layer
    for layer in range(feature_layer + 1):
        # Frame attention: each frame on its own.
        prefix = f"frame_blocks.{layer}"
        tokens = [block(t, t, w, prefix, heads, 1e-5, positions, positions, True, base) for t in tokens]
        frame_out = tokens
        # Global attention: frame k attends to all tokens of frames 0..k (causal over frames).
        prefix = f"global_blocks.{layer}"
        updated = []
        for k in range(len(tokens)):
            context = torch.cat(tokens[: k + 1], dim=0)
            context_positions = positions.repeat(k + 1, 1)
            updated.append(block(tokens[k], context, w, prefix, heads, 1e-5, positions, context_positions, True, base))
        tokens = updated
        global_out = tokens
    features = [torch.cat((f, g), dim=-1)[num_special:] for f, g in zip(frame_out, global_out)]
    return torch.stack(features)


# --------------------------------------------------------------------------------------------
# Tests
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """The tensors are tiny: one thread is faster than two and keeps the file well under 20 s."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _randomised_encoder(seed: int, quiet: bool = False) -> VGGTSpatialEncoder:
    """Our encoder in float64 with every parameter random enough to matter: layer scales,
    camera/register/cls tokens and the position table ~N(0, 1) (not their ~1e-6 / 0.01 inits),
    LayerNorm weights 1 + 0.3 N(0, 1), biases 0.1 N(0, 1).

    ``quiet``: every LayerNorm then sees inputs of variance ~1e-4, so that its epsilon (1e-6 in
    DINOv2, 1e-5 in the aggregator and its qk-norm) changes the output by percents: the residual
    stream (patch projection, position table, tokens, layer scales, the backbone's final norm)
    and the qkv projections are scaled by 1e-2.
    """
    torch.manual_seed(seed)
    model = VGGTSpatialEncoder(CONFIG)
    quiet_parts = ("patch_embed.patch_embed.proj.", "patch_embed.norm.", ".attn.qkv.")
    with torch.no_grad():
        for name, parameter in model.named_parameters():
            residual = name.endswith("gamma") or "token" in name or name.endswith("pos_embed")
            if residual:
                parameter.normal_()
            elif "norm" in name and name.endswith("weight"):
                parameter.copy_(1.0 + 0.3 * torch.randn_like(parameter))
            elif name.endswith("bias"):
                parameter.copy_(0.1 * torch.randn_like(parameter))
            if quiet and (residual or any(part in name for part in quiet_parts)):
                parameter.mul_(1e-2)
    return model.double()


@pytest.fixture(scope="module")
def encoder():
    return _randomised_encoder(seed=0)


@pytest.fixture(scope="module")
def quiet_encoder():
    return _randomised_encoder(seed=1, quiet=True)


@pytest.fixture(scope="module")
def weights(encoder):
    return {name: tensor.clone() for name, tensor in encoder.aggregator.state_dict().items()}


def _frames(batch, frames, size, seed):
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(batch, frames, 3, *size, generator=generator, dtype=torch.float64)


@pytest.mark.parametrize("size", [SQUARE, WIDE], ids=["56x56", "42x70"])
def test_batch_path_matches_the_oracle(encoder, weights, size):
    frames = _frames(2, 3, size, seed=1)
    ours = encoder.encode(frames)
    rows, columns = size[0] // CONFIG.patch_size, size[1] // CONFIG.patch_size
    assert ours.shape == (2, 3, rows * columns, CONFIG.feature_dim)
    for b in range(frames.shape[0]):
        expected = oracle_features(frames[b], weights, CONFIG)
        torch.testing.assert_close(ours[b], expected, **TOL)


def test_frame_k_ignores_later_frames(encoder, weights):
    frames = _frames(1, 3, SQUARE, seed=2)
    changed = frames.clone()
    changed[:, 2] = torch.rand(changed[:, 2].shape, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    oracle_a = oracle_features(frames[0], weights, CONFIG)
    oracle_b = oracle_features(changed[0], weights, CONFIG)
    torch.testing.assert_close(oracle_a[:2], oracle_b[:2], atol=0, rtol=0)
    assert (oracle_a[2] - oracle_b[2]).abs().max() > 1e-2

    ours_a, ours_b = encoder.encode(frames)[0], encoder.encode(changed)[0]
    torch.testing.assert_close(ours_a[:2], ours_b[:2], atol=1e-12, rtol=1e-12)
    assert (ours_a[2] - ours_b[2]).abs().max() > 1e-2
    # Changing frame 0 does reach frame 2 (global attention is not frame-local).
    earlier = frames.clone()
    earlier[:, 0] = changed[:, 2]
    assert (encoder.encode(earlier)[0, 2] - ours_a[2]).abs().max() > 1e-2


@pytest.mark.parametrize("size", [SQUARE, WIDE], ids=["56x56", "42x70"])
def test_streaming_path_matches_the_oracle_and_the_batch_path(encoder, weights, size):
    frames = _frames(2, 3, size, seed=4)
    expected = torch.stack([oracle_features(frames[b], weights, CONFIG) for b in range(frames.shape[0])])
    batch = encoder.encode(frames)
    state = None
    for k in range(frames.shape[1]):
        streamed, state = encoder.encode_stream(frames[:, k], state)
        torch.testing.assert_close(streamed, expected[:, k], **TOL)
        torch.testing.assert_close(streamed, batch[:, k], **TOL)


def test_pooled_features_are_each_frame_alone_mean_pooled(encoder, weights):
    frames = _frames(1, 3, SQUARE, seed=5)[0]
    pooled = encoder.pooled_features(frames)
    assert pooled.shape == (3, CONFIG.feature_dim)
    expected = torch.stack([oracle_features(frames[k : k + 1], weights, CONFIG)[0].mean(dim=0) for k in range(3)])
    torch.testing.assert_close(pooled, expected, **TOL)
    # "Alone" matters: in a sequence, frame 1 uses the later-frame tokens and sees frame 0.
    in_sequence = oracle_features(frames, weights, CONFIG)[1].mean(dim=0)
    assert (in_sequence - expected[1]).abs().max() > 1e-2


def test_layer_norm_epsilons_match_the_oracle(quiet_encoder):
    weights = {name: tensor.clone() for name, tensor in quiet_encoder.aggregator.state_dict().items()}
    frames = _frames(1, 2, SQUARE, seed=6)
    ours = quiet_encoder.encode(frames)[0]
    expected = oracle_features(frames[0], weights, CONFIG)
    # Features are ~1e-2 here: compare relative to their scale.
    scale = expected.abs().max()
    torch.testing.assert_close(ours / scale, expected / scale, **TOL)
