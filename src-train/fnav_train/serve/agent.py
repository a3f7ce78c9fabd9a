"""An agent that behaves like the released FutureNav agent, for one episode or many at once.

Per step, as the released evaluation does:

* the frame is appended to the episode's frames; the prompt shows at most ``max_history``
  history frames plus the current one, chosen by the released history rule (``0..t`` while
  ``t <= max_history``, else ``linspace(0, t, max_history + 1)`` rounded down; the data core's
  rule, the same the training samples use);
* the prompt is the released system prompt and user text (``fnav_data.text.ChatTokenizer``
  defaults, or the run's own) with one vision block per image; the Qwen pixels of each image come
  from the spatial-encoder geometry (``qwen_source="vggt"``, as the released agent crops the VGGT
  tensor) unless told otherwise, through fnav-data's native image path;
* the spatial encoder is given only the current frame and keeps its key/value cache over the
  episode, trimmed after each frame to the first 8 and the last 48 frames
  (``StartRecentKVCache(start_size=8, recent_size=48)`` of the release); a model with
  ``spatial_context="frame"`` encodes each frame on its own instead, as it trained;
* the action text is decoded greedily (``max_new_tokens`` 24) and parsed like the released
  agent (the exact name, else the first name found in the text, else ``MOVE_FORWARD``);
* from step ``max_steps`` on the agent says ``STOP`` (the release's step limit; VLN-CE episodes
  end at STOP or 500 steps).

Each frame is encoded once: its vision-tower output and its streamed spatial features are kept
with the episode and reused by every later prompt that shows the frame (the tower sees each
image on its own, so this is what encoding the shown frames again would give). What is kept per
frame: its encoded bytes always (a lossless PNG of the frame, or the JPEG/PNG it came as, 8-bit);
its streamed spatial features only while a prompt can still use them (with the released fusion,
which reads the current frame's alone, only the newest frame's); its vision-tower output for at
most ``max_encoded_frames`` frames (default: every frame), the current prompt's first, encoded
again from its bytes when a later prompt shows it. A long episode (a robot's) so costs its 8-bit
frames plus a bounded number of encoded ones.

One episode: ``reset(instruction)`` then ``act(rgb) -> action`` per frame. Many at once (a batched
closed loop): ``start(instruction)`` gives an :class:`AgentEpisode` per environment, and
``act_batch(episodes, frames)`` steps them all with one vision-tower call and one batched
language-model call (left-padded prompts). It knows nothing of a simulator.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

from fnav_data.conventions import MAX_EPISODE_STEPS

from fnav_train.actions import STOP
from fnav_train.serve.inference import MAX_NEW_TOKENS, ActionVocabulary, predict_action
from fnav_train.model.futurenav import FutureNavModel

if TYPE_CHECKING:
    from fnav_train.run.resolved import ResolvedRun

#: The released agent's spatial cache: the first 8 and the last 48 frames.
RELEASED_SPATIAL_CACHE = (8, 48)
#: VLN-CE ends an episode after 500 steps; the released agent stops itself there.
MAX_STEPS = MAX_EPISODE_STEPS


@dataclass
class _Frame:
    png: bytes  # the frame's JPEG/PNG bytes, which the native path decodes to its exact pixels
    grid_thw: torch.Tensor  # [3]
    image: torch.Tensor | None  # the vision tower's output [tokens, hidden]; None once dropped
    deepstack: tuple[torch.Tensor, ...] | None  # per deepstack layer [tokens, hidden]; None once dropped
    spatial: torch.Tensor | None  # [rows, columns, D], as streamed at its step; None once no prompt uses it

    def nbytes(self) -> int:
        tensors = [self.grid_thw, self.image, self.spatial, *(self.deepstack or ())]
        return len(self.png) + sum(t.numel() * t.element_size() for t in tensors if t is not None)


@dataclass
class AgentEpisode:
    """One episode's state: its instruction, the frames seen (encoded once), the spatial
    encoder's stream and the policy's raw answers."""

    instruction: str
    episode_id: object = None
    frames: list[_Frame] = field(default_factory=list)
    stream: object = None
    texts: list[str] = field(default_factory=list)
    frame_shape: tuple[int, ...] | None = None  # the first frame's; every later frame must match it

    @property
    def step(self) -> int:
        """Frames seen in this episode."""
        return len(self.frames)

    def nbytes(self) -> int:
        """Bytes the episode's kept frames hold (encoded bytes and tensors; not the spatial stream)."""
        return sum(frame.nbytes() for frame in self.frames)


class _EpisodeMark:
    """What a step changes in an episode, to put it back when the step fails."""

    def __init__(self, episode: AgentEpisode):
        self.episode = episode
        self.frames, self.texts = len(episode.frames), len(episode.texts)
        self.frame_shape = episode.frame_shape
        self.stream = None if episode.stream is None else episode.stream.snapshot()

    def restore(self) -> None:
        episode = self.episode
        del episode.frames[self.frames:], episode.texts[self.texts:]
        episode.frame_shape, episode.stream = self.frame_shape, self.stream


class FutureNavAgent:
    """``reset(instruction, episode_id=None)``, then ``act(rgb_uint8 [H, W, 3]) -> int`` (0..3);
    or, for many episodes at once, ``start`` and ``act_batch``.

    Args:
        model: a :class:`FutureNavModel` (e.g. ``from_released_checkpoint``); it is put in eval
            mode. Its ``fusion_mode`` decides which streamed features fuse with which image.
        tokenizer: what ``fnav_data.text.ChatTokenizer`` takes (a ``tokenizer.json`` path, a
            ``tokenizers.Tokenizer``, a transformers fast tokenizer) or a ``ChatTokenizer`` (with
            the prompt the model was trained with).
        vocabulary: the action token ids and decoder (default: from ``tokenizer``).
        max_history, max_steps, max_new_tokens, spatial_cache: see the module doc (released values).
        max_encoded_frames: the most frames per episode whose vision-tower output is kept (at
            least the ``max_history + 1`` a prompt shows; None keeps every frame's, the fastest).
        image_options: for ``fnav_data.pixels.process_images`` (``qwen_source``, ``min_pixels``,
            ``max_pixels``, ``vggt_width``; ``threads``: decoding a batch's frames on that many).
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
        max_encoded_frames: int | None = None,
        device: torch.device | str | None = None,
        **image_options,
    ) -> None:
        from fnav_data import _core
        from fnav_data.text import ChatTokenizer

        self.model = model.eval()
        self.chat = tokenizer if isinstance(tokenizer, ChatTokenizer) else ChatTokenizer(tokenizer)
        if vocabulary is None:
            vocabulary = ActionVocabulary.from_chat(self.chat)
        self.vocabulary = vocabulary
        self.max_history = _core.DEFAULT_MAX_HISTORY if max_history is None else int(max_history)
        self.max_steps = int(max_steps)
        self.max_new_tokens = int(max_new_tokens)
        self.spatial_cache = spatial_cache
        if max_encoded_frames is not None and max_encoded_frames < self.max_history + 1:
            raise ValueError(f"max_encoded_frames must be at least max_history + 1 = {self.max_history + 1} (the "
                             f"frames one prompt shows), got {max_encoded_frames}")
        self.max_encoded_frames = max_encoded_frames
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        self.image_options = {"qwen_source": "vggt", **image_options}
        self._episode: AgentEpisode | None = None

    # -- one episode --------------------------------------------------------------------------

    def reset(self, instruction: str, episode_id=None) -> None:
        """Starts an episode: no frames, an empty spatial cache."""
        self._episode = self.start(instruction, episode_id)

    @property
    def step(self) -> int:
        """Frames seen in this episode."""
        return self._require().step

    @property
    def texts(self) -> list[str]:
        """The policy's raw answer text at each step (what was parsed into the action)."""
        return list(self._require().texts)

    def kept_bytes(self) -> int:
        """Bytes the current episode's frames hold (:meth:`AgentEpisode.nbytes`)."""
        return self._require().nbytes()

    def act(self, rgb: np.ndarray, encoded: bytes | None = None) -> int:
        """The action (0..3) for the current frame ``rgb`` (uint8 ``[H, W, 3]``); ``encoded``: see
        :meth:`act_batch`."""
        return self.act_batch([self._require()], [rgb], None if encoded is None else [encoded])[0]

    def shown_frames(self) -> list[int]:
        """The frames the current step's prompt shows (the released history rule)."""
        return self.shown_frames_of(self._require())

    def prompt(self) -> dict[str, torch.Tensor]:
        """The current step's model inputs: prompt tokens, the shown frames' pixels and their
        streamed spatial features (what :meth:`act` gave the model, with the pixels instead of
        the kept vision-tower output)."""
        return self.prompt_of(self._require())

    def _require(self) -> AgentEpisode:
        if self._episode is None:
            raise RuntimeError("call reset(instruction) before act(rgb)")
        return self._episode

    # -- many episodes ------------------------------------------------------------------------

    def start(self, instruction: str, episode_id=None) -> AgentEpisode:
        """A new episode's state, for :meth:`act_batch`."""
        if not instruction or not instruction.strip():
            raise ValueError("the instruction is empty")
        return AgentEpisode(instruction=instruction, episode_id=episode_id)

    @torch.inference_mode()  # ~12% faster than no_grad at 16 episodes (no version counting)
    def act_batch(self, episodes: list[AgentEpisode], frames: list[np.ndarray | None],
                  encoded: list[bytes | None] | None = None) -> list[int]:
        """Each episode's action for its current frame: the new frames through the vision tower in
        one call per frame size, the prompts through the language model in one batch per spatial
        grid (frames of one aspect ratio share one).

        ``encoded``: the frames' JPEG/PNG bytes when the caller has them (a robot's frames), each
        the bytes ``frames[i]`` was decoded from by ``fnav_data.pixels.decode_rgb``; they are kept
        instead of a lossless PNG made from the pixels (smaller, the same pixels; None for a frame
        without). ``frames[i]`` may be None where ``encoded[i]`` is given: the bytes are decoded
        here, once (their header gives the size). When it raises (a frame the pixel path cannot
        use, the model failing) every episode is as it was before the call."""
        if len(episodes) != len(frames) or (encoded is not None and len(encoded) != len(frames)):
            raise ValueError(f"{len(episodes)} episodes but {len(frames)} frames"
                             + ("" if encoded is None else f" and {len(encoded)} encoded frames"))
        if len({id(episode) for episode in episodes}) != len(episodes):
            raise ValueError("an episode is given twice in one batch")
        shapes = [_frame_shape(rgb, None if encoded is None else encoded[k], k) for k, rgb in enumerate(frames)]
        # Before anything changes: a refused frame leaves no trace.
        for position, (episode, shape) in enumerate(zip(episodes, shapes)):
            problem = self.frame_problem(shape[1], shape[0])
            if problem is not None:
                from fnav_data import ImageError

                raise ImageError(f"image {position} of the batch: {problem}", image=position, field="frame")
            if episode.frame_shape is not None and shape != episode.frame_shape:
                raise ValueError(f"episode {episode.episode_id!r}: a frame of shape {shape} after frames of "
                                 f"{episode.frame_shape}; one episode's frames share one size")
        marks = [_EpisodeMark(episode) for episode in episodes]
        try:
            actions = self._step_episodes(episodes, frames, shapes, encoded)
        except BaseException:  # a frame the pixel path refuses, or the model failing: every episode as it was
            for mark in marks:
                mark.restore()
            raise
        for episode in episodes:
            self._drop_unneeded(episode)
        return actions

    def _step_episodes(self, episodes: list[AgentEpisode], frames: list[np.ndarray | None],
                       shapes: list[tuple[int, ...]], encoded: list[bytes | None] | None) -> list[int]:
        """:meth:`act_batch` after its checks, before anything is dropped."""
        for episode, frame, shape in zip(episodes, self._encode_frames(episodes, frames, shapes, encoded), shapes):
            episode.frames.append(frame)
            episode.frame_shape = shape
        actions: list[int | None] = [None] * len(episodes)
        asking = []
        for index, episode in enumerate(episodes):
            if episode.step - 1 >= self.max_steps:
                episode.texts.append("")
                actions[index] = STOP
            else:
                asking.append(index)
        # One language-model batch per spatial-feature grid: the fusion merges one grid per batch.
        grids: dict[tuple[int, ...], list[int]] = {}
        for index in asking:
            grids.setdefault(tuple(episodes[index].frames[-1].spatial.shape[:2]), []).append(index)
        for members in grids.values():
            batch, vision = self._prompt_batch([episodes[index] for index in members])
            prediction = predict_action(self.model, batch, self.vocabulary, mode="greedy",
                                        max_new_tokens=self.max_new_tokens, vision=vision)
            for row, index in enumerate(members):
                episodes[index].texts.append(prediction.texts[row])
                actions[index] = int(prediction.actions[row])
        return [int(action) for action in actions]

    def _drop_unneeded(self, episode: AgentEpisode) -> None:
        """Drops what no later prompt needs, then the encoded frames past ``max_encoded_frames``
        (the oldest the current prompt does not show first).

        Spatial features: the released fusion reads the newest frame's alone; features of a frame
        on its own (``spatial_context="frame"``) are made again from its bytes like the vision
        output; streamed ones cannot be, and are kept while a later prompt can show their frame
        (the history rule never shows frames ``0 < j < (t + 1) // max_history`` after step t)."""
        recomputable = self.model.config.spatial_context == "frame"
        if self.model.config.fusion_mode == "released" and episode.step >= 2:
            episode.frames[-2].spatial = None
        elif not recomputable and episode.step > self.max_history + 1:
            for frame in episode.frames[1:max(1, episode.step // self.max_history - 1)]:
                frame.spatial = None
        if self.max_encoded_frames is None:
            return
        shown = set(self.shown_frames_of(episode))
        kept = [k for k, frame in enumerate(episode.frames) if frame.image is not None]
        for k in [k for k in kept if k not in shown][: max(0, len(kept) - self.max_encoded_frames)]:
            frame = episode.frames[k]
            frame.image = frame.deepstack = None
            if recomputable:
                frame.spatial = None

    def shown_frames_of(self, episode: AgentEpisode) -> list[int]:
        from fnav_data import _core

        return _core.history_frames(episode.step - 1, self.max_history)

    def frame_problem(self, width: int, height: int) -> str | None:
        """Why the model cannot take a ``width`` x ``height`` frame, or None. The spatial fusion
        merges ``merge x merge`` patches of the spatial encoder's image (its VGGT crop), so a
        frame too flat or too narrow to give that many patch rows and columns has no spatial
        tokens (the pixel path itself refuses one that gives no VGGT rows at all)."""
        from fnav_data import _core
        from fnav_data.pixels import vggt_geometry

        vggt_width = self.image_options.get("vggt_width", _core.VGGT_WIDTH)
        _, resized_width, _, cropped_height = vggt_geometry(height, width, vggt_width)
        patch, merge = self.model.vggt.config.patch_size, self.model.merge_size
        rows, columns = cropped_height // patch, resized_width // patch
        if rows >= merge and columns >= merge:
            return None
        return (f"{width}x{height} is too far from the camera's shape for the model: the spatial encoder sees it as "
                f"{resized_width}x{cropped_height} pixels, {columns}x{rows} patches of {patch}, and the spatial fusion "
                f"merges {merge}x{merge} of them")

    # -- one step's inputs -------------------------------------------------------------------

    def _png(self, rgb: np.ndarray) -> bytes:
        from PIL import Image

        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise ValueError(f"act takes an RGB frame, uint8 [H, W, 3]; got {rgb.dtype} {tuple(rgb.shape)}")
        png = io.BytesIO()  # lossless: the native path decodes exactly these pixels
        Image.fromarray(rgb).save(png, "PNG", compress_level=1)
        return png.getvalue()

    def _pixels(self, pngs: list[bytes]) -> dict[str, torch.Tensor]:
        from fnav_data.pixels import process_images

        return process_images(pngs, qwen=True, vggt=True, return_tensors="pt", **self.image_options)

    def _encode_frames(self, episodes: list[AgentEpisode], rgbs: list[np.ndarray | None],
                       shapes: list[tuple[int, ...]], encoded: list[bytes | None] | None = None) -> list[_Frame]:
        """The new frames' vision-tower outputs (one call per frame size) and their spatial
        features, each streamed after its own episode's earlier frames. A frame the pixel path
        refuses is a ``fnav_data.ImageError`` whose ``image`` is its position in ``rgbs``."""
        from fnav_data import ImageError

        pngs = [self._png(rgb) if data is None else bytes(data)
                for rgb, data in zip(rgbs, encoded if encoded is not None else [None] * len(rgbs))]
        groups: dict[tuple, list[int]] = {}
        for index, shape in enumerate(shapes):
            groups.setdefault(shape, []).append(index)
        encoded: list[_Frame | None] = [None] * len(rgbs)
        streamed = self.model.config.spatial_context != "frame"  # else each frame on its own, as it trained
        for indices in groups.values():
            try:
                grid, vision, features, streams = self._encode_pngs(
                    [pngs[index] for index in indices], [episodes[i].stream for i in indices] if streamed else None)
            except ImageError as error:  # its position in this size's group, made the batch's
                if error.image is None or not 0 <= error.image < len(indices):
                    raise
                raise error.at(indices[error.image]) from None
            for k, index in enumerate(indices):
                episodes[index].stream = streams[k] if streamed else None
                encoded[index] = _Frame(png=pngs[index], grid_thw=grid[k].clone(), image=vision.pooler_output[k],
                                        deepstack=tuple(layer[k] for layer in vision.deepstack_features),
                                        spatial=features[k])
        return encoded  # type: ignore[return-value]

    def _prompt_text(self, episodes: list[AgentEpisode]) -> dict[str, torch.Tensor]:
        from fnav_data.text import image_token_counts

        encoded = []
        for episode in episodes:
            grid = torch.stack([episode.frames[k].grid_thw for k in self.shown_frames_of(episode)])
            encoded.append(self.chat.encode(episode.instruction, image_token_counts(grid.numpy()), None,
                                            instruction_key=episode.episode_id, step=episode.step - 1))
        batch = self.chat.collate(encoded, padding_side="left")
        batch.pop("labels", None)
        return {key: value.to(self.device) for key, value in batch.items()}

    def _reencode(self, frames: list[_Frame]) -> None:
        """What was dropped of the shown ``frames`` and can be made again from their bytes: the
        vision-tower output, and spatial features of a frame on its own."""
        again_spatial = self.model.config.spatial_context == "frame" and self.model.config.fusion_mode != "released"
        missing = [frame for frame in frames if frame.image is None or (again_spatial and frame.spatial is None)]
        groups: dict[tuple, list[_Frame]] = {}
        for frame in missing:
            groups.setdefault(tuple(frame.grid_thw.tolist()), []).append(frame)
        for group in groups.values():
            _, vision, spatial, _ = self._encode_pngs([frame.png for frame in group], None, spatial=again_spatial)
            for k, frame in enumerate(group):
                frame.image = vision.pooler_output[k]
                frame.deepstack = tuple(layer[k] for layer in vision.deepstack_features)
                if again_spatial:
                    frame.spatial = spatial[k]

    def _encode_pngs(self, pngs: list[bytes], streams: list | None, spatial: bool = True):
        """One size's frames through the vision tower and the spatial encoder: ``(grid_thw,
        vision output, spatial features [n, rows, columns, D] or None, new streams or None)``.
        With ``streams`` each frame is streamed after its episode's earlier frames (the released
        cache); without, encoded on its own."""
        pixels = self._pixels(pngs)
        grid = pixels["image_grid_thw"]
        vision = self.model.image_features(pixels["pixel_values"].to(self.device), grid.to(self.device))
        if not spatial:
            return grid, vision, None, None
        images_vggt = pixels["images_vggt"].to(self.device)
        patch = self.model.vggt.config.patch_size
        rows, columns = images_vggt.shape[-2] // patch, images_vggt.shape[-1] // patch
        if streams is None:
            features, streams = self.model.vggt.encode(images_vggt[:, None])[:, 0], None
        else:
            features, streams = self.model.vggt.encode_streams(images_vggt, streams, keep=self.spatial_cache)
        return grid, vision, features.reshape(len(pngs), rows, columns, -1), streams

    def _spatial_of(self, frames: list[_Frame]) -> torch.Tensor:
        """The shown frames' streamed features ``[S, rows, columns, D]``; a dropped one (never
        read: the released fusion reads the last frame's) is zeros."""
        if self.model.config.fusion_mode != "released" and any(frame.spatial is None for frame in frames):
            raise RuntimeError("a shown frame's spatial features were dropped: the agent's keep rule is wrong")
        newest = frames[-1].spatial
        return torch.stack([newest.new_zeros(newest.shape) if frame.spatial is None else frame.spatial
                            for frame in frames])

    def _prompt_batch(self, episodes: list[AgentEpisode]):
        """The batch for the prompts of ``episodes`` (no pixels) and its kept vision output."""
        from transformers.models.qwen3_vl.modeling_qwen3_vl import BaseModelOutputWithDeepstackFeatures

        batch = self._prompt_text(episodes)
        shown = [[episode.frames[k] for k in self.shown_frames_of(episode)] for episode in episodes]
        images = [frame for frames in shown for frame in frames]
        self._reencode(images)
        batch["pixel_values"] = None
        batch["image_grid_thw"] = torch.stack([frame.grid_thw for frame in images]).to(self.device)
        batch["spatial_features"] = _stack_padded([self._spatial_of(frames) for frames in shown])
        layers = len(images[0].deepstack)
        vision = BaseModelOutputWithDeepstackFeatures(
            pooler_output=tuple(frame.image for frame in images),
            deepstack_features=[tuple(frame.deepstack[layer] for frame in images) for layer in range(layers)])
        return batch, vision

    def prompt_of(self, episode: AgentEpisode) -> dict[str, torch.Tensor]:
        """The prompt of ``episode``'s current step with the shown frames' pixels (see :meth:`prompt`)."""
        batch = self._prompt_text([episode])
        frames = [episode.frames[k] for k in self.shown_frames_of(episode)]
        self._reencode(frames)
        pixels = self._pixels([frame.png for frame in frames])
        batch["pixel_values"] = pixels["pixel_values"].to(self.device)
        batch["image_grid_thw"] = pixels["image_grid_thw"].to(self.device)
        batch["spatial_features"] = self._spatial_of(frames)[None]
        return batch


def _frame_shape(rgb: np.ndarray | None, data: bytes | None, position: int) -> tuple[int, ...]:
    """A frame's ``[H, W, 3]`` shape: its pixels', or its bytes' header's (they decode to RGB);
    a header that does not check is an ``ImageError`` naming the frame's ``position``."""
    if rgb is not None:
        return tuple(np.asarray(rgb).shape)
    if data is None:
        raise ValueError("a frame needs its pixels or its encoded bytes")
    from fnav_data import ImageError
    from fnav_data.pixels import check_image

    try:
        _, width, height = check_image(data)
    except ImageError as error:
        raise error.at(position) from None
    return (height, width, 3)


def _stack_padded(per_sample: list[torch.Tensor]) -> torch.Tensor:
    """``[B, S_max, ...]`` from per-sample ``[S_b, ...]`` tensors, zeros after a sample's own."""
    longest = max(tensor.shape[0] for tensor in per_sample)
    out = per_sample[0].new_zeros((len(per_sample), longest, *per_sample[0].shape[1:]))
    for row, tensor in enumerate(per_sample):
        out[row, : tensor.shape[0]] = tensor
    return out


def run_agent(model: FutureNavModel, run: ResolvedRun, *, device=None, max_steps: int | None = None):
    """The agent of a run's model: the resolved run's tokenizer and prompt, pixel settings and
    history length (``run.history_from`` says where that came from), so that its prompts are the
    ones training saw (``tests/train/test_parity.py``)."""
    return FutureNavAgent(model, run.chat, device=device, max_steps=MAX_STEPS if max_steps is None else max_steps,
                          max_history=run.history, **run.image_options)


__all__ = ["AgentEpisode", "FutureNavAgent", "MAX_NEW_TOKENS", "MAX_STEPS", "RELEASED_SPATIAL_CACHE", "run_agent"]
