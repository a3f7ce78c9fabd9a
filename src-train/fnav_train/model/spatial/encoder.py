"""The frozen spatial encoder: VGGT aggregator features for fusion and for targets.

Precision follows the release: float32 weights, run under autocast in ``compute_dtype``
(bfloat16 on GPUs that have it) rather than weights cast to bfloat16 (what a bf16 cast changes is
measured by ``bench/bench_vggt_precision.py``).
"""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path

import torch
from torch import nn

from fnav_train.model.weights import LoadReport, load_state_dict_file, load_into_module
from fnav_train.model.spatial.aggregator import StreamState, VGGTAggregator
from fnav_train.model.spatial.config import VGGTConfig

# Parts of a VGGT-1B / FutureNav file that FutureNav never runs; dropped on load and listed.
UNUSED_VGGT_PREFIXES = ("camera_head.", "point_head.", "depth_head.", "track_head.")


class VGGTSpatialEncoder(nn.Module):
    """Frozen VGGT aggregator. Always in eval mode, never receives gradients."""

    def __init__(self, config: VGGTConfig | None = None, compute_dtype: torch.dtype | None = None):
        super().__init__()
        self.config = config or VGGTConfig.vggt_1b()
        self.aggregator = VGGTAggregator(self.config)
        #: Autocast dtype of encode/stream (None or float32: plain float32, no autocast).
        self.compute_dtype = compute_dtype
        self.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True) -> VGGTSpatialEncoder:
        # Frozen: stays in eval mode whatever the parent module does.
        return super().train(False)

    @property
    def feature_dim(self) -> int:
        return self.config.feature_dim

    def _autocast(self, device: torch.device):
        if self.compute_dtype in (None, self._dtype()):
            return nullcontext()
        return torch.autocast(device_type=device.type, dtype=self.compute_dtype)

    @torch.no_grad()
    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """frames: [B, S, 3, H, W] in [0, 1] -> patch features [B, S, patches, feature_dim],
        frame k seeing frames 0..k."""
        with self._autocast(frames.device):
            return self.aggregator(frames.to(self._dtype()))

    @torch.no_grad()
    def encode_stream(
        self, frame: torch.Tensor, state: StreamState | None = None, keep: tuple[int, int] | None = None
    ) -> tuple[torch.Tensor, StreamState]:
        """Next frame [B, 3, H, W] of each stream -> ([B, patches, feature_dim], state). A new
        stream caches at most ``keep = (start, recent)`` frames (see ``StreamState``)."""
        state = state if state is not None else self.aggregator.new_stream(keep)
        with self._autocast(frame.device):
            return self.aggregator.stream(frame.to(self._dtype()), state), state

    @torch.no_grad()
    def encode_streams(self, frames: torch.Tensor, states: list[StreamState | None],
                       keep: tuple[int, int] | None = None) -> tuple[torch.Tensor, list[StreamState]]:
        """The next frame ``[N, 3, H, W]`` of each of N separate streams (one sequence each;
        None: a new one caching at most ``keep`` frames) -> ``([N, patches, feature_dim], states)``:
        what N calls of :meth:`encode_stream` give, with the streams at the same point batched."""
        states = [state if state is not None else self.aggregator.new_stream(keep) for state in states]
        with self._autocast(frames.device):
            return self.aggregator.stream_many(frames.to(self._dtype()), states), states

    @torch.no_grad()
    def pooled_features(self, frames: torch.Tensor) -> torch.Tensor:
        """Each frame [N, 3, H, W] encoded on its own, patch tokens mean-pooled -> [N, feature_dim].

        This is the forward/gen target and what ``encode-features`` writes to the cache.
        """
        return self.encode(frames[:, None]).mean(dim=2)[:, 0]

    def _dtype(self) -> torch.dtype:
        return self.aggregator.camera_token.dtype

    def load_weights(self, path: str | Path) -> LoadReport:
        """Load VGGT-1B (``aggregator.*``) or a FutureNav file (``vggt.aggregator.*``)."""
        state = load_state_dict_file(path)
        if any(key.startswith("vggt.") for key in state):
            state = {key[len("vggt.") :]: value for key, value in state.items() if key.startswith("vggt.")}
        return load_into_module(self, state, ignored_prefixes=UNUSED_VGGT_PREFIXES, source=str(path))
