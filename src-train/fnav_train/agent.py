"""An agent that behaves like the released FutureNav agent, one frame at a time.

Per step, as the released evaluation does:

* the frame is appended to the episode's frames; the prompt shows at most ``max_history``
  history frames plus the current one, chosen by the released history rule (``0..t`` while
  ``t <= max_history``, else ``linspace(0, t, max_history + 1)`` rounded down; the data core's
  rule, the same the training samples use);
* the prompt is the released system prompt and user text (``fnav_data.text.ChatTokenizer``
  defaults) with one vision block per image; the Qwen pixels of each image come from the
  spatial-encoder geometry (``qwen_source="vggt"``, as the released agent crops the VGGT tensor)
  unless told otherwise, through fnav-data's native image path;
* the spatial encoder is given only the current frame and keeps its key/value cache over the
  episode, trimmed after each frame to the first 8 and the last 48 frames
  (``StartRecentKVCache(start_size=8, recent_size=48)`` of the release);
* the action text is decoded greedily (``max_new_tokens`` 24) and parsed like the released
  agent (the exact name, else the first name found in the text, else ``MOVE_FORWARD``);
* from step ``max_steps`` on the agent says ``STOP`` (the release's step limit; VLN-CE episodes
  end at STOP or 500 steps).

It knows nothing of a simulator: ``reset(instruction)`` then ``act(rgb) -> action`` per frame.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np
import torch

from fnav_data.synth import MAX_EPISODE_STEPS

from .actions import STOP
from .inference import MAX_NEW_TOKENS, ActionVocabulary, predict_action
from .model import FutureNavModel

#: The released agent's spatial cache: the first 8 and the last 48 frames.
RELEASED_SPATIAL_CACHE = (8, 48)
#: VLN-CE ends an episode after 500 steps; the released agent stops itself there.
MAX_STEPS = MAX_EPISODE_STEPS


@dataclass
class _Frame:
    pixel_values: torch.Tensor  # [patches, C*T*P*P]
    grid_thw: torch.Tensor  # [3]
    spatial: torch.Tensor  # [rows, columns, D], as streamed at its step


@dataclass
class _Episode:
    instruction: str
    episode_id: object = None
    frames: list[_Frame] = field(default_factory=list)
    stream: object = None
    texts: list[str] = field(default_factory=list)


class FutureNavAgent:
    """``reset(instruction, episode_id=None)``, then ``act(rgb_uint8 [H, W, 3]) -> int`` (0..3).

    Args:
        model: a :class:`FutureNavModel` (e.g. ``from_released_checkpoint``); it is put in eval
            mode. Its ``fusion_mode`` decides which streamed features fuse with which image.
        tokenizer: what ``fnav_data.text.ChatTokenizer`` takes (a ``tokenizer.json`` path, a
            ``tokenizers.Tokenizer``, a transformers fast tokenizer) or a ``ChatTokenizer``.
        vocabulary: the action token ids and decoder (default: from ``tokenizer``).
        max_history, max_steps, max_new_tokens, spatial_cache: see the module doc (released values).
        image_options: for ``fnav_data.pixels.process_images`` (``qwen_source``, ``min_pixels``,
            ``max_pixels``, ``vggt_width``).
    """

    def __init__(
        self,
        model: FutureNavModel,
        tokenizer,
        *,
        vocabulary: ActionVocabulary | None = None,
        max_history: int | None = None,
        max_steps: int = MAX_STEPS,
        max_new_tokens: int = MAX_NEW_TOKENS,
        spatial_cache: tuple[int, int] | None = RELEASED_SPATIAL_CACHE,
        device: torch.device | str | None = None,
        **image_options,
    ) -> None:
        from fnav_data import _core
        from fnav_data.text import ChatTokenizer

        self.model = model.eval()
        self.chat = tokenizer if isinstance(tokenizer, ChatTokenizer) else ChatTokenizer(tokenizer)
        if vocabulary is None:
            from transformers import PreTrainedTokenizerFast

            vocabulary = ActionVocabulary.from_tokenizer(PreTrainedTokenizerFast(tokenizer_object=self.chat.tokenizer))
        self.vocabulary = vocabulary
        self.max_history = _core.DEFAULT_MAX_HISTORY if max_history is None else int(max_history)
        self.max_steps = int(max_steps)
        self.max_new_tokens = int(max_new_tokens)
        self.spatial_cache = spatial_cache
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        self.image_options = {"qwen_source": "vggt", **image_options}
        self._episode: _Episode | None = None

    # -- the episode --------------------------------------------------------------------------

    def reset(self, instruction: str, episode_id=None) -> None:
        """Starts an episode: no frames, an empty spatial cache."""
        if not instruction or not instruction.strip():
            raise ValueError("the instruction is empty")
        self._episode = _Episode(instruction=instruction, episode_id=episode_id)

    @property
    def step(self) -> int:
        """Frames seen in this episode."""
        return len(self._require().frames)

    @property
    def texts(self) -> list[str]:
        """The policy's raw answer text at each step (what was parsed into the action)."""
        return list(self._require().texts)

    def act(self, rgb: np.ndarray) -> int:
        """The action (0..3) for the current frame ``rgb`` (uint8 ``[H, W, 3]``)."""
        episode = self._require()
        frame = self._add_frame(episode, rgb)
        episode.frames.append(frame)
        if len(episode.frames) - 1 >= self.max_steps:
            episode.texts.append("")
            return STOP
        batch = self.prompt()
        prediction = predict_action(self.model, batch, self.vocabulary, mode="greedy",
                                    max_new_tokens=self.max_new_tokens)
        episode.texts.append(prediction.texts[0])
        return int(prediction.actions[0])

    def _require(self) -> _Episode:
        if self._episode is None:
            raise RuntimeError("call reset(instruction) before act(rgb)")
        return self._episode

    # -- one step's inputs -------------------------------------------------------------------

    def _add_frame(self, episode: _Episode, rgb: np.ndarray) -> _Frame:
        from PIL import Image

        from fnav_data.pixels import process_images

        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise ValueError(f"act takes an RGB frame, uint8 [H, W, 3]; got {rgb.dtype} {tuple(rgb.shape)}")
        png = io.BytesIO()  # lossless: the native path decodes exactly these pixels
        Image.fromarray(rgb).save(png, "PNG", compress_level=1)
        pixels = process_images([png.getvalue()], qwen=True, vggt=True, return_tensors="pt", **self.image_options)
        images_vggt = pixels["images_vggt"].to(self.device)
        features, episode.stream = self.model.vggt.encode_stream(images_vggt, episode.stream, keep=self.spatial_cache)
        patch = self.model.vggt.config.patch_size
        rows, columns = images_vggt.shape[-2] // patch, images_vggt.shape[-1] // patch
        return _Frame(
            pixel_values=pixels["pixel_values"].clone(),
            grid_thw=pixels["image_grid_thw"][0].clone(),
            spatial=features[0].reshape(rows, columns, -1),
        )

    def shown_frames(self) -> list[int]:
        """The frames the current step's prompt shows (the released history rule)."""
        from fnav_data import _core

        return _core.history_frames(len(self._require().frames) - 1, self.max_history)

    def prompt(self) -> dict[str, torch.Tensor]:
        """The current step's model inputs: prompt tokens, the shown frames' pixels and their
        streamed spatial features."""
        from fnav_data.text import image_token_counts

        episode = self._require()
        shown = [episode.frames[k] for k in self.shown_frames()]
        grid = torch.stack([f.grid_thw for f in shown])
        encoded = self.chat.encode(episode.instruction, image_token_counts(grid.numpy()), None,
                                   instruction_key=episode.episode_id)
        batch = self.chat.collate([encoded], padding_side="left")
        batch.pop("labels", None)
        batch = {k: v.to(self.device) for k, v in batch.items()}
        batch["pixel_values"] = torch.cat([f.pixel_values for f in shown]).to(self.device)
        batch["image_grid_thw"] = grid.to(self.device)
        batch["spatial_features"] = torch.stack([f.spatial for f in shown])[None]
        return batch


__all__ = ["FutureNavAgent", "MAX_NEW_TOKENS", "MAX_STEPS", "RELEASED_SPATIAL_CACHE"]
