"""VGGT aggregator: alternating frame / global attention over a frame sequence.

Two ways to run it that give the same features:

* ``forward(images)``: all ``S`` frames at once; global attention is *causal over frames*
  (frame ``k`` sees frames ``0..k``), as in the streaming VGGT that FutureNav uses.
* ``stream(frame, state)``: one frame at a time with a key/value cache per global block.

Names of parameters follow the released aggregator (``patch_embed``, ``camera_token``,
``register_token``, ``frame_blocks``, ``global_blocks``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from fnav_train.model.spatial.config import VGGTConfig
from fnav_train.model.spatial.dinov2 import DinoV2Backbone
from fnav_train.model.spatial.layers import Block, RotaryEmbedding2D

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class StreamState:
    """Per-sequence cache of the global blocks' keys/values, one entry per block.

    With ``keep = (start, recent)`` the cache holds at most ``start + recent`` frames: after a
    frame is added, the first ``start`` and the last ``recent`` are kept (the released agent's
    ``StartRecentKVCache(start_size=8, recent_size=48)`` over the frame axis). ``frames`` lists
    the stream positions of the cached frames, in order.
    """

    past_kv: list[tuple[torch.Tensor, torch.Tensor] | None] = field(default_factory=list)
    frames_seen: int = 0
    keep: tuple[int, int] | None = None
    frames: list[int] = field(default_factory=list)

    def snapshot(self) -> StreamState:
        """A copy to go back to: it shares the cached tensors, which a stream step replaces in
        the lists and never writes into."""
        return StreamState(list(self.past_kv), self.frames_seen, self.keep, list(self.frames))


class VGGTAggregator(nn.Module):
    def __init__(self, config: VGGTConfig):
        super().__init__()
        self.config = config
        dim = config.embed_dim
        self.patch_embed = DinoV2Backbone(config)
        self.rope = RotaryEmbedding2D(config.rope_frequency)

        def make_block() -> Block:
            return Block(
                dim, config.num_heads, config.mlp_ratio, config.layer_scale_init, qk_norm=True, rope=self.rope
            )

        self.frame_blocks = nn.ModuleList(make_block() for _ in range(config.depth))
        self.global_blocks = nn.ModuleList(make_block() for _ in range(config.depth))
        # Index 0 is used by the first frame of a sequence, index 1 by every later frame.
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, config.num_register_tokens, dim) * 1e-6)
        self.register_buffer("_mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def depth(self) -> int:
        return self.config.depth

    def _feature_layer_index(self) -> int:
        index = self.config.feature_layer % self.config.depth
        return index

    def _embed_frames(self, images: torch.Tensor, first_frame_flags: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """images: [N, 3, H, W] in [0, 1]; first_frame_flags: [N] bool.

        Returns tokens [N, T, C] (camera, registers, patches) and RoPE positions [N, T, 2].
        """
        if images.shape[1] != 3:
            raise ValueError(f"spatial encoder expects RGB frames [.., 3, H, W], got {tuple(images.shape)}")
        patch = self.config.patch_size
        if images.shape[-2] % patch or images.shape[-1] % patch:
            raise ValueError(
                f"frame size {tuple(images.shape[-2:])} is not a multiple of the patch size {patch}; "
                "the loader's images_vggt (fnav_data.pixels.process_images) are"
            )
        # Normalised in float32 whatever the frames' dtype (the loader may send bfloat16), then in
        # the encoder's own dtype.
        frames = images.float()
        dtype = self.patch_embed.patch_embed.proj.weight.dtype
        normalised = ((frames - self._mean.float()) / self._std.float()).to(dtype)
        patches = self.patch_embed(normalised)
        which = (~first_frame_flags).long()  # 0 for first frames, 1 otherwise
        camera = self.camera_token[0, which].to(patches.dtype)  # [N, 1, C]
        registers = self.register_token[0, which].to(patches.dtype)  # [N, R, C]
        tokens = torch.cat((camera, registers, patches), dim=1)

        rows, columns = images.shape[-2] // patch, images.shape[-1] // patch
        grid = torch.cartesian_prod(
            torch.arange(rows, device=images.device), torch.arange(columns, device=images.device)
        )
        # Special tokens sit at position 0, patches at 1-based positions (released layout).
        special = torch.zeros(self.config.patch_start_idx, 2, dtype=grid.dtype, device=grid.device)
        positions = torch.cat((special, grid + 1), dim=0).expand(images.shape[0], -1, -1)
        return tokens, positions

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images: [B, S, 3, H, W] in [0, 1]. Returns the feature layer's patch tokens
        ``[B, S, patches, 2 * embed_dim]`` (frame-causal over S)."""
        batch, frames = images.shape[:2]
        first = torch.zeros(batch, frames, dtype=torch.bool, device=images.device)
        first[:, 0] = True
        tokens, positions = self._embed_frames(images.flatten(0, 1), first.flatten())
        per_frame = tokens.shape[1]
        # Frame k attends to every token of frames 0..k (True = may attend).
        frame_of_token = torch.arange(frames * per_frame, device=images.device) // per_frame
        causal = frame_of_token[:, None] >= frame_of_token[None, :]
        global_positions = positions.reshape(batch, frames * per_frame, 2)

        feature_layer = self._feature_layer_index()
        for layer in range(feature_layer + 1):
            tokens, _ = self.frame_blocks[layer](tokens, positions)
            frame_out = tokens
            tokens = tokens.reshape(batch, frames * per_frame, -1)
            tokens, _ = self.global_blocks[layer](tokens, global_positions, attn_mask=causal)
            tokens = tokens.reshape(batch * frames, per_frame, -1)
            global_out = tokens
        features = torch.cat((frame_out, global_out), dim=-1)[:, self.config.patch_start_idx :]
        return features.reshape(batch, frames, *features.shape[1:])

    def new_stream(self, keep: tuple[int, int] | None = None) -> StreamState:
        return StreamState(past_kv=[None] * self.config.depth, keep=keep)

    def stream(self, frame: torch.Tensor, state: StreamState) -> torch.Tensor:
        """frame: [B, 3, H, W]. Encodes the next frame of each sequence, attending to the
        cached frames, and updates ``state`` in place. Returns [B, patches, 2 * embed_dim]."""
        batch = frame.shape[0]
        first = torch.full((batch,), state.frames_seen == 0, dtype=torch.bool, device=frame.device)
        tokens, positions = self._embed_frames(frame, first)
        feature_layer = self._feature_layer_index()
        for layer in range(feature_layer + 1):
            tokens, _ = self.frame_blocks[layer](tokens, positions)
            frame_out = tokens
            tokens, new_kv = self.global_blocks[layer](tokens, positions, past_kv=state.past_kv[layer])
            past = state.past_kv[layer]
            state.past_kv[layer] = new_kv if past is None else tuple(
                torch.cat((old, new), dim=2) for old, new in zip(past, new_kv)
            )
            global_out = tokens
        state.frames.append(state.frames_seen)
        state.frames_seen += 1
        if state.keep is not None and len(state.frames) > sum(state.keep):
            start, recent = state.keep
            per_frame = tokens.shape[1]
            cut = (len(state.frames) - recent) * per_frame
            head = start * per_frame
            state.past_kv = [
                None if kv is None else tuple(torch.cat((t[:, :, :head], t[:, :, cut:]), dim=2) for t in kv)
                for kv in state.past_kv
            ]
            state.frames = state.frames[:start] + state.frames[len(state.frames) - recent :]
        return torch.cat((frame_out, global_out), dim=-1)[:, self.config.patch_start_idx :]

    def stream_many(self, frames: torch.Tensor, states: list[StreamState]) -> torch.Tensor:
        """frames: [N, 3, H, W], the next frame of N streams of one sequence each (``states``,
        updated in place, as :meth:`stream` updates one). Streams whose caches hold as many frames
        (and agree on being new) run as one batch. Returns [N, patches, 2 * embed_dim]."""
        if frames.shape[0] != len(states):
            raise ValueError(f"{frames.shape[0]} frames for {len(states)} streams")
        groups: dict[tuple, list[int]] = {}
        for index, state in enumerate(states):
            groups.setdefault((state.frames_seen == 0, len(state.frames), state.keep), []).append(index)
        out: list[torch.Tensor | None] = [None] * len(states)
        for (_, _, keep), members in groups.items():
            first = states[members[0]]
            joined = StreamState(
                past_kv=[None if first.past_kv[layer] is None else tuple(
                    torch.cat([states[m].past_kv[layer][part] for m in members]) for part in range(2))
                    for layer in range(self.config.depth)],
                frames_seen=first.frames_seen, keep=keep, frames=list(first.frames))
            features = self.stream(frames[members], joined)
            for row, member in enumerate(members):
                state = states[member]
                state.past_kv = [None if kv is None else tuple(t[row:row + 1] for t in kv) for kv in joined.past_kv]
                # The cached frames' positions follow the same rule: only the count decides what is cut.
                kept = [*state.frames, state.frames_seen]
                if len(kept) > len(joined.frames):
                    start, recent = keep
                    kept = kept[:start] + kept[len(kept) - recent:]
                state.frames, state.frames_seen = kept, state.frames_seen + 1
                out[member] = features[row]
        return torch.stack(out)  # type: ignore[arg-type]
