"""FutureNav: a Qwen3-VL policy with fused spatial features and world-action heads.

State-dict names equal the released FutureNav checkpoint's: ``model.*`` and ``lm_head.*``
(the Qwen3-VL backbone), ``vggt.aggregator.*`` (spatial encoder), ``merger_vggt.*``,
``forward_head.*``, ``inverse_head.*``, ``gen_head.*``, ``inverse_next_proj.*``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration
from transformers.models.qwen3_vl.modeling_qwen3_vl import BaseModelOutputWithDeepstackFeatures

from .batch import BatchContractError, SequenceLayout, check_batch_keys, locate_sequence_layout
from .checkpoint import LoadReport, load_into_module, load_state_dict_file
from .config import OBJECTIVES, FutureNavConfig, ObjectiveConfig
from .heads import SpatialMerger, build_world_action_heads, init_new_module
from .objectives import inverse_loss, masked_mse, policy_loss
from .spatial.encoder import UNUSED_VGGT_PREFIXES, VGGTSpatialEncoder

HEAD_NAMES = ("forward_head", "inverse_head", "gen_head", "inverse_next_proj")
HEAD_OF_OBJECTIVE = {"forward": "forward_head", "inverse": "inverse_head", "gen": "gen_head"}
FUTURENAV_PREFIXES = ("vggt.", "merger_vggt.") + tuple(f"{name}." for name in HEAD_NAMES)


@dataclass
class FutureNavOutput:
    """``loss`` is the weighted sum; ``losses`` holds each enabled objective unweighted."""

    loss: torch.Tensor | None
    losses: dict[str, torch.Tensor] = field(default_factory=dict)
    logits: torch.Tensor | None = None
    predictions: dict[str, torch.Tensor] = field(default_factory=dict)


class FutureNavModel(nn.Module):
    """Qwen3-VL + frozen VGGT spatial encoder + ``merger_vggt`` + the four heads.

    ``forward(**batch)`` takes the data loader's batch unchanged (keys in
    ``fnav_train.batch.BATCH_KEYS``) and returns a :class:`FutureNavOutput`.
    Trainable: language model, LM head, merger, heads of enabled objectives.
    Frozen (no grads, eval mode): the Qwen3-VL vision tower, the spatial encoder and
    ``inverse_next_proj`` (no objective uses it).
    """

    def __init__(
        self,
        backbone: Qwen3VLForConditionalGeneration,
        config: FutureNavConfig | None = None,
        spatial_encoder: VGGTSpatialEncoder | None = None,
    ):
        super().__init__()
        self.config = config or FutureNavConfig()
        self.qwen_config: Qwen3VLConfig = backbone.config
        # Take the backbone's children so their names are top-level, as in the release.
        self.model = backbone.model
        self.lm_head = backbone.lm_head
        self.vggt = spatial_encoder if spatial_encoder is not None else VGGTSpatialEncoder(self.config.spatial)
        if self.vggt.config != self.config.spatial:
            self.config.spatial = self.vggt.config
        hidden = self.qwen_config.text_config.hidden_size
        feature_dim = self.vggt.feature_dim
        self.merger_vggt = SpatialMerger(
            feature_dim, self.config.merger_hidden_dim, hidden, self.qwen_config.vision_config.spatial_merge_size
        )
        for name, head in build_world_action_heads(hidden, feature_dim).items():
            setattr(self, name, head)
        # A base Qwen3-VL checkpoint has none of these: initialise them on purpose.
        for name in ("merger_vggt",) + HEAD_NAMES:
            init_new_module(getattr(self, name))
        self.apply_trainable_policy()

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_qwen_config(
        cls, qwen_config: Qwen3VLConfig, config: FutureNavConfig | None = None
    ) -> FutureNavModel:
        """Random weights, e.g. for tests and benchmarks."""
        return cls(Qwen3VLForConditionalGeneration(qwen_config), config)

    @classmethod
    def from_qwen3vl(
        cls,
        path: str | Path,
        config: FutureNavConfig | None = None,
        spatial_weights: str | Path | None = None,
        **from_pretrained_kwargs,
    ) -> FutureNavModel:
        """Start from a local Qwen3-VL checkpoint directory (no hub access) and, optionally,
        local VGGT-1B weights. Merger and heads start from explicit random init."""
        from_pretrained_kwargs.setdefault("local_files_only", True)
        backbone = Qwen3VLForConditionalGeneration.from_pretrained(str(path), **from_pretrained_kwargs)
        model = cls(backbone, config)
        dtype = next(backbone.parameters()).dtype
        model.vggt.to(dtype)
        model.merger_vggt.to(dtype)
        for name in HEAD_NAMES:
            getattr(model, name).to(dtype)
        if spatial_weights is not None:
            model.vggt.load_weights(spatial_weights)
        return model

    @classmethod
    def from_released_checkpoint(
        cls, path: str | Path, config: FutureNavConfig | None = None, **from_pretrained_kwargs
    ) -> tuple[FutureNavModel, LoadReport]:
        """Load a released FutureNav checkpoint directory (config.json + safetensors shards).

        The backbone comes through ``from_pretrained``; the spatial encoder, merger and heads
        are then loaded strictly from the same files. ``fusion_mode`` defaults to ``"released"``
        here, because that is how released weights were trained, and ``fusion_alpha`` /
        ``merger_hidden_dim`` come from the checkpoint config's ``lam`` /
        ``vggt_merger_hidden_dim`` when it has them (released defaults 0.2 / 4096).
        """
        if config is None:
            released = Qwen3VLConfig.from_pretrained(str(path), local_files_only=True)
            config = FutureNavConfig(
                fusion_mode="released",
                fusion_alpha=float(getattr(released, "lam", 0.2)),
                merger_hidden_dim=int(getattr(released, "vggt_merger_hidden_dim", 4096)),
            )
        model = cls.from_qwen3vl(path, config, **from_pretrained_kwargs)
        state = _read_tensors_with_prefixes(Path(path), FUTURENAV_PREFIXES)
        return model, model.load_futurenav_state_dict(state, source=str(path))

    def load_futurenav_state_dict(self, state: dict[str, torch.Tensor], source: str = "state dict") -> LoadReport:
        """Strictly load the FutureNav parts (spatial encoder, merger, heads) of a released
        state dict; backbone keys are ignored here (``from_pretrained`` loads them)."""
        own = {key: value for key, value in state.items() if key.startswith(FUTURENAV_PREFIXES)}
        ignored_vggt = tuple(f"vggt.{prefix}" for prefix in UNUSED_VGGT_PREFIXES)
        return load_into_module(_FutureNavParts(self), own, ignored_prefixes=ignored_vggt, source=source)

    def load_released_state_dict(self, state: dict[str, torch.Tensor], source: str = "state dict") -> LoadReport:
        """Strictly load a complete released state dict (backbone included)."""
        ignored_vggt = tuple(f"vggt.{prefix}" for prefix in UNUSED_VGGT_PREFIXES)
        optional = ("lm_head.weight",) if self.qwen_config.tie_word_embeddings else ()
        return load_into_module(self, state, ignored_prefixes=ignored_vggt, optional_keys=optional, source=source)

    # ------------------------------------------------------------ trainable / frozen
    def set_objectives(self, objectives: ObjectiveConfig) -> None:
        self.config.objectives = objectives
        self.apply_trainable_policy()

    def apply_trainable_policy(self) -> None:
        self.requires_grad_(True)
        self.model.visual.requires_grad_(False)
        self.vggt.requires_grad_(False)
        self.inverse_next_proj.requires_grad_(False)
        for objective, head in HEAD_OF_OBJECTIVE.items():
            getattr(self, head).requires_grad_(self.config.objectives.enabled(objective))
        self.train(self.training)

    def train(self, mode: bool = True) -> FutureNavModel:
        super().train(mode)
        # Frozen parts stay in eval mode (no dropout, fixed statistics).
        self.model.visual.eval()
        self.vggt.eval()
        return self

    def trainable_parameters(self) -> list[nn.Parameter]:
        """What the optimizer should get."""
        return [parameter for parameter in self.parameters() if parameter.requires_grad]

    # ----------------------------------------------------------------------- forward
    @property
    def merge_size(self) -> int:
        return self.qwen_config.vision_config.spatial_merge_size

    def forward(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        labels: torch.Tensor | None = None,
        mm_token_type_ids: torch.Tensor | None = None,
        pixel_values: torch.Tensor | None = None,
        image_grid_thw: torch.Tensor | None = None,
        images_vggt: torch.Tensor | None = None,
        action_labels: torch.Tensor | None = None,
        prev_action_labels: torch.Tensor | None = None,
        next_targets: torch.Tensor | None = None,
        next_target_mask: torch.Tensor | None = None,
        next_images_vggt: torch.Tensor | None = None,
        **unknown,
    ) -> FutureNavOutput:
        """One training step's forward over a loader batch.

        Keys (see ``fnav_train.batch.BATCH_KEYS``): ``input_ids, attention_mask, labels,
        mm_token_type_ids, pixel_values, image_grid_thw`` (Qwen3-VL inputs; labels -100
        except the action tokens), ``images_vggt [B,S,3,H,W]`` (frames for fusion),
        ``action_labels [B]`` (action at t; not used by a loss), ``prev_action_labels [B]``
        (-1 at episode start), ``next_targets [B,D]`` + ``next_target_mask [B]`` (cached
        targets) or ``next_images_vggt [B,3,H,W]`` (targets computed online).
        An unknown key is an error, never silently dropped.
        """
        check_batch_keys(unknown)
        objectives = self.config.objectives
        layout = locate_sequence_layout(
            input_ids, attention_mask, labels, mm_token_type_ids, image_grid_thw, self.merge_size,
            self.config.answer_end_token_ids,
        )
        hidden = self._hidden_states(
            input_ids, attention_mask, mm_token_type_ids, pixel_values, image_grid_thw, images_vggt, layout
        )

        losses: dict[str, torch.Tensor] = {}
        if labels is None:
            # Not a training batch: return next-token logits, run no head.
            return FutureNavOutput(loss=None, losses=losses, logits=self.lm_head(hidden))
        if objectives.policy:
            losses["policy"] = policy_loss(hidden, labels, self.lm_head)
        needs_targets = objectives.forward or objectives.gen
        if needs_targets or objectives.inverse:
            summary = _Summaries(hidden, layout)
        if needs_targets:
            targets, target_mask = self._next_targets(next_targets, next_target_mask, next_images_vggt, hidden)
            if objectives.forward:
                prediction = self.forward_head(torch.cat((summary.last_image, summary.action), dim=-1))
                losses["forward"] = masked_mse(prediction, targets, target_mask & layout.has_action)
            if objectives.gen:
                prediction = self.gen_head(torch.cat((summary.context, summary.current_image), dim=-1))
                losses["gen"] = masked_mse(prediction, targets, target_mask)
        if objectives.inverse:
            if prev_action_labels is None:
                raise BatchContractError("the inverse objective is enabled but the batch has no prev_action_labels")
            logits = self.inverse_head(summary.inverse_input())
            losses["inverse"] = inverse_loss(logits, prev_action_labels.to(logits.device))

        total = None
        for name in OBJECTIVES:
            if name in losses:
                weighted = objectives.weight(name) * losses[name]
                total = weighted if total is None else total + weighted
        return FutureNavOutput(loss=total, losses=losses)

    @torch.no_grad()
    def predict_world_state(self, **batch) -> dict[str, torch.Tensor]:
        """Forward/gen predictions ``[B, D]`` and inverse logits ``[B, 4]`` for a batch whose
        assistant turn holds the (e.g. predicted) action marked in ``labels``."""
        check_batch_keys(batch)
        layout = locate_sequence_layout(
            batch["input_ids"],
            batch.get("attention_mask"),
            batch.get("labels"),
            batch.get("mm_token_type_ids"),
            batch.get("image_grid_thw"),
            self.merge_size,
            self.config.answer_end_token_ids,
        )
        hidden = self._hidden_states(
            batch["input_ids"],
            batch.get("attention_mask"),
            batch.get("mm_token_type_ids"),
            batch.get("pixel_values"),
            batch.get("image_grid_thw"),
            batch.get("images_vggt"),
            layout,
        )
        summary = _Summaries(hidden, layout)
        return {
            "forward_prediction": self.forward_head(torch.cat((summary.last_image, summary.action), dim=-1)),
            "gen_prediction": self.gen_head(torch.cat((summary.context, summary.current_image), dim=-1)),
            "inverse_logits": self.inverse_head(summary.inverse_input()),
        }

    # --------------------------------------------------------------------- internals
    def _hidden_states(
        self, input_ids, attention_mask, mm_token_type_ids, pixel_values, image_grid_thw, images_vggt, layout,
        cache=None, position_ids=None, use_cache: bool = False,
    ):
        encoder_outputs = None
        if pixel_values is not None:
            encoder_outputs = {"image": self.fused_image_features(pixel_values, image_grid_thw, images_vggt, layout)}
        outputs = self.model(
            input_ids=input_ids,
            attention_mask=attention_mask,
            image_grid_thw=image_grid_thw,
            mm_token_type_ids=mm_token_type_ids,
            mm_encoder_outputs=encoder_outputs,
            position_ids=position_ids,
            cache=cache,
            use_cache=use_cache,
        )
        if use_cache:
            return outputs.last_hidden_state, outputs.cache
        return outputs.last_hidden_state

    def fused_image_features(
        self,
        pixel_values: torch.Tensor,
        image_grid_thw: torch.Tensor,
        images_vggt: torch.Tensor | None,
        layout: SequenceLayout,
    ) -> BaseModelOutputWithDeepstackFeatures:
        """Qwen3-VL image embeddings (frozen tower) plus ``alpha * merger_vggt(spatial)``."""
        with torch.no_grad():
            vision = self.model.get_image_features(pixel_values, image_grid_thw, return_dict=True)
        image_embeds = list(vision.pooler_output)
        if images_vggt is not None:
            spatial = self._spatial_embeddings(images_vggt, image_grid_thw, layout, image_embeds)
            alpha = self.config.fusion_alpha
            image_embeds = [qwen + alpha * extra.to(qwen.dtype) for qwen, extra in zip(image_embeds, spatial)]
        return BaseModelOutputWithDeepstackFeatures(
            pooler_output=tuple(image_embeds), deepstack_features=vision.deepstack_features
        )

    def _spatial_embeddings(
        self, images_vggt: torch.Tensor, image_grid_thw: torch.Tensor, layout: SequenceLayout, image_embeds
    ) -> list[torch.Tensor]:
        if images_vggt.ndim != 5:
            raise BatchContractError(f"images_vggt must be [B, S, 3, H, W], got {tuple(images_vggt.shape)}")
        batch, frames = images_vggt.shape[:2]
        too_many = [b for b, count in enumerate(layout.images_per_sample) if count > frames]
        if too_many:
            raise BatchContractError(
                f"samples {too_many} have more images than images_vggt has frames ({frames})"
            )
        patch = self.vggt.config.patch_size
        rows, columns = images_vggt.shape[-2] // patch, images_vggt.shape[-1] // patch
        features = self.vggt.encode(images_vggt)  # [B, S, P, D], no grad
        features = features.to(self.merger_vggt.mlp[0].weight.dtype)
        token_counts = [embed.shape[0] for embed in image_embeds]

        if self.config.fusion_mode == "released":
            # Each sample's current frame, concatenated, stretched over all image tokens
            # (a sample without images contributes nothing, as in the released code).
            current = torch.stack(
                [features[b, count - 1] for b, count in enumerate(layout.images_per_sample) if count > 0]
            )
            merged = self.merger_vggt(current, rows, columns).flatten(0, 1)
            total = sum(token_counts)
            if merged.shape[0] != total:
                merged = F.interpolate(
                    merged.T[None], size=total, mode="linear", align_corners=False
                )[0].T
            return list(torch.split(merged, token_counts))

        # per_frame: image k of a sample uses that sample's frame k.
        frame_of_image = []
        for b, count in enumerate(layout.images_per_sample):
            frame_of_image.extend((b, k) for k in range(count))
        selected = torch.stack([features[b, k] for b, k in frame_of_image])
        merged = self.merger_vggt(selected, rows, columns)
        merged_rows, merged_columns = self.merger_vggt.merged_grid(rows, columns)
        grid = merged.reshape(len(frame_of_image), merged_rows, merged_columns, -1).permute(0, 3, 1, 2)
        outputs = []
        for index, (_, grid_h, grid_w) in enumerate(image_grid_thw.tolist()):
            size = (grid_h // self.merge_size, grid_w // self.merge_size)
            resampled = grid[index : index + 1]
            if tuple(resampled.shape[-2:]) != size:
                resampled = F.interpolate(resampled, size=size, mode="bilinear", align_corners=False)
            outputs.append(resampled[0].flatten(1).T)
        return outputs

    def _next_targets(self, next_targets, next_target_mask, next_images_vggt, hidden):
        batch = hidden.shape[0]
        if next_targets is None:
            if next_images_vggt is None:
                raise BatchContractError(
                    "forward/gen objectives need next_targets (from the feature cache) or "
                    "next_images_vggt (online targets); the batch has neither"
                )
            next_targets = self.vggt.pooled_features(next_images_vggt)
        if next_targets.shape[-1] != self.vggt.feature_dim:
            raise BatchContractError(
                f"next_targets has width {next_targets.shape[-1]}, the spatial encoder gives {self.vggt.feature_dim}"
            )
        if next_target_mask is None:
            next_target_mask = torch.ones(batch, dtype=torch.bool, device=hidden.device)
        return next_targets.to(hidden.device), next_target_mask.to(hidden.device).bool()


class _Summaries:
    """The hidden-state summaries the heads read."""

    def __init__(self, hidden: torch.Tensor, layout: SequenceLayout):
        rows = torch.arange(hidden.shape[0], device=hidden.device)
        self.context = hidden[rows, layout.context_index]
        self.action = hidden[rows, layout.action_index]
        self.last_image = hidden[rows, layout.last_image_index]
        dtype = hidden.dtype
        self.current_image = torch.bmm(layout.current_image_weights.to(dtype)[:, None], hidden)[:, 0]
        self.previous_image = torch.bmm(layout.previous_image_weights.to(dtype)[:, None], hidden)[:, 0]

    def inverse_input(self) -> torch.Tensor:
        difference = self.current_image - self.previous_image
        return torch.cat((self.context, self.previous_image, self.current_image, difference), dim=-1)


class _FutureNavParts(nn.Module):
    """A view holding only the non-backbone parts, for strict loading of those keys."""

    def __init__(self, model: FutureNavModel):
        super().__init__()
        self.vggt = model.vggt
        self.merger_vggt = model.merger_vggt
        for name in HEAD_NAMES:
            setattr(self, name, getattr(model, name))


def _read_tensors_with_prefixes(path: Path, prefixes: tuple[str, ...]) -> dict[str, torch.Tensor]:
    """Read only the named tensors from safetensors shards (the backbone is not read twice)."""
    from .checkpoint import _weight_files

    files = _weight_files(path)
    if not all(file.suffix == ".safetensors" for file in files):
        state = load_state_dict_file(path)
        return {key: value for key, value in state.items() if key.startswith(prefixes)}
    from safetensors import safe_open

    state: dict[str, torch.Tensor] = {}
    for file in files:
        with safe_open(str(file), framework="pt") as handle:
            for key in handle.keys():
                if key.startswith(prefixes):
                    state[key] = handle.get_tensor(key)
    return state
