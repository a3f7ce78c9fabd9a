"""FutureNav: a Qwen3-VL policy with fused spatial features and world-action heads.

State-dict names equal the released FutureNav checkpoint's: ``model.*`` and ``lm_head.*``
(the Qwen3-VL backbone), ``vggt.aggregator.*`` (spatial encoder), ``merger_vggt.*``,
``forward_head.*``, ``inverse_head.*``, ``gen_head.*``, ``inverse_next_proj.*``.

Why one module of ~600 lines: the model class, whose loading, fusion and forward pass share the
backbone's internals; the heads, objectives, targets, positions, batch contract and spatial
encoder are modules of their own beside it.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration
from transformers.models.qwen3_vl.modeling_qwen3_vl import BaseModelOutputWithDeepstackFeatures

from fnav_train.model.batch import BatchContractError, SequenceLayout, check_batch_keys, locate_sequence_layout
from fnav_train.model.weights import LoadReport, load_into_module, load_tensors_with_prefixes
from fnav_train.model.config import OBJECTIVES, RELEASED_MODEL_REFERENCE_FRAME, FutureNavConfig, ObjectiveConfig
from fnav_train.model.heads import SpatialMerger, build_world_action_heads, init_new_module
from fnav_train.model.objectives import inverse_loss, masked_mse, policy_loss
from fnav_train.model.vision_tower import use_cpu_lean_modules
from fnav_train.model.positions import VisionGridInputs, multimodal_position_ids
from fnav_train.model.spatial.encoder import UNUSED_VGGT_PREFIXES, VGGTSpatialEncoder
from fnav_train.model.targets import TargetNormaliser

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



class _DropLoadReport(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "LOAD REPORT" not in str(record.msg)


def _backbone_without_report(path, loaded_afterwards: tuple[str, ...], from_pretrained_kwargs: dict):
    """The Qwen3-VL backbone of ``path`` without transformers' load report, and a warning naming
    the keys it would have listed that are not the caller's (missing ones, unknown ones)."""
    report_logger = logging.getLogger("transformers.modeling_utils")
    quiet = _DropLoadReport()
    report_logger.addFilter(quiet)
    try:
        backbone, info = Qwen3VLForConditionalGeneration.from_pretrained(
            str(path), output_loading_info=True, **from_pretrained_kwargs)
    finally:
        report_logger.removeFilter(quiet)
    unknown = sorted(key for key in info.get("unexpected_keys", ()) if not key.startswith(loaded_afterwards))
    missing = sorted(info.get("missing_keys", ()))
    if unknown or missing:
        logging.getLogger(__name__).warning(
            "%s: the backbone's load left %d keys of the model at their initial values (%s) and ignored %d keys "
            "of the checkpoint (%s)", path, len(missing), ", ".join(missing[:5]) or "none", len(unknown),
            ", ".join(unknown[:5]) or "none")
    return backbone

class FutureNavModel(nn.Module):
    """Qwen3-VL + frozen VGGT spatial encoder + ``merger_vggt`` + the four heads.

    ``forward(**batch)`` takes the data loader's batch unchanged (keys in
    ``fnav_train.model.batch.INPUT_KEYS``) and returns a :class:`FutureNavOutput`.
    Trainable (the paper: "the language model, multimodal merger, and four world-action heads"):
    language model, LM head, Qwen3-VL's multimodal merger (``visual.merger`` and the deepstack
    mergers; ``train_visual_merger=False`` freezes them), ``merger_vggt`` and the heads of
    enabled objectives. Frozen (no grads, eval mode): the rest of the Qwen3-VL vision tower, the
    spatial encoder and ``inverse_next_proj`` (no objective uses it).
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
        # The space forward/gen predict in; no buffers (so nothing in the state dict) for "none".
        self.target_norm = TargetNormaliser(self.config.target_norm, feature_dim)
        # A base Qwen3-VL checkpoint has none of these: initialise them on purpose.
        for name in ("merger_vggt",) + HEAD_NAMES:
            init_new_module(getattr(self, name))
        self.apply_trainable_policy()
        use_cpu_lean_modules(self.model.visual)
        self._vision_grid_inputs = VisionGridInputs(self.model.visual)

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
        *,
        allow_random_spatial_encoder: bool = False,
        loaded_afterwards: tuple[str, ...] = (),
        **from_pretrained_kwargs,
    ) -> FutureNavModel:
        """Start from a local Qwen3-VL checkpoint directory (no hub access) and local VGGT-1B
        weights (``spatial_weights``). Merger and heads start from explicit random init.

        Without ``spatial_weights`` this refuses: a random spatial encoder trains and evaluates
        without complaint but means nothing. ``allow_random_spatial_encoder=True`` (tests and
        benchmarks only) keeps random weights. ``loaded_afterwards``: key prefixes of the
        checkpoint the caller loads itself (a released checkpoint's spatial encoder and heads):
        transformers' load report would call them all UNEXPECTED, so it is replaced by a warning
        about the other keys only, when there are any.
        """
        if spatial_weights is None and not allow_random_spatial_encoder:
            raise ValueError(
                "from_qwen3vl needs spatial_weights (the VGGT-1B weights file, e.g. "
                "/models/VGGT-1B/model.safetensors); random spatial weights are allowed only with "
                "allow_random_spatial_encoder=True, for tests"
            )
        from_pretrained_kwargs.setdefault("local_files_only", True)
        if loaded_afterwards:
            backbone = _backbone_without_report(path, loaded_afterwards, from_pretrained_kwargs)
        else:
            backbone = Qwen3VLForConditionalGeneration.from_pretrained(str(path), **from_pretrained_kwargs)
        model = cls(backbone, config)
        model.hold_weights_in(next(backbone.parameters()).dtype)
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
        ``merger_hidden_dim`` / ``reference_frame`` come from the checkpoint config's ``lam`` /
        ``vggt_merger_hidden_dim`` / ``reference_frame`` when it has them (else what the released
        model code assumes: 0.2 / 4096 / "first"). The report says which reference frame is in
        force and why.
        """
        if config is None:
            config, notes = cls.released_config(path)
        else:
            notes = [f"reference_frame {config.reference_frame!r}: from the config given"]
        # The spatial weights are in the checkpoint itself, loaded strictly just below.
        model = cls.from_qwen3vl(path, config, allow_random_spatial_encoder=True,
                                 loaded_afterwards=FUTURENAV_PREFIXES, **from_pretrained_kwargs)
        state = load_tensors_with_prefixes(Path(path), FUTURENAV_PREFIXES)
        report = model.load_futurenav_state_dict(state, source=str(path))
        report.notes.extend(notes)
        return model, report

    @staticmethod
    def released_config(path: str | Path, base: FutureNavConfig | None = None) -> tuple[FutureNavConfig, list[str]]:
        """The settings a released checkpoint was trained with: ``base`` (default
        ``FutureNavConfig()``) with ``fusion_mode="released"`` and ``fusion_alpha``,
        ``merger_hidden_dim`` and ``reference_frame`` from its config.json (``lam``,
        ``vggt_merger_hidden_dim``, ``reference_frame``; absent ones take what the released model
        code assumes: 0.2, 4096 and "first"), and a note per setting saying where it came from."""
        released = Qwen3VLConfig.from_pretrained(str(path), local_files_only=True)
        base = base or FutureNavConfig()
        reference = getattr(released, "reference_frame", None)
        if reference is None:
            reference = RELEASED_MODEL_REFERENCE_FRAME
            notes = [f"reference_frame {reference!r}: config.json does not say; the released model code's "
                     "default applies"]
        else:
            notes = [f"reference_frame {reference!r}: from config.json"]
        values = {**base.to_dict(), "spatial": base.spatial.to_dict(), "objectives": asdict(base.objectives)}
        values.update(
            fusion_mode="released",
            fusion_alpha=float(getattr(released, "lam", base.fusion_alpha)),
            merger_hidden_dim=int(getattr(released, "vggt_merger_hidden_dim", base.merger_hidden_dim)),
            reference_frame=str(reference),
        )
        return FutureNavConfig.from_dict(values), notes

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
        # Released checkpoints were trained on raw targets: statistics of a normalised space are
        # set from the feature cache instead (set_target_statistics).
        optional += tuple(f"target_norm.{name}" for name, _ in self.target_norm.named_buffers())
        return load_into_module(self, state, ignored_prefixes=ignored_vggt, optional_keys=optional, source=source)

    def hold_weights_in(self, dtype: torch.dtype) -> None:
        """Keeps the backbone, ``merger_vggt`` and the heads in ``dtype`` (what the optimizer
        updates: float32 master weights for training, bfloat16 to serve); the spatial encoder keeps
        float32 weights and runs under autocast in ``dtype``, as in the release."""
        self.model.to(dtype)
        self.lm_head.to(dtype)
        self.merger_vggt.to(dtype)
        for name in HEAD_NAMES:
            getattr(self, name).to(dtype)
        self.vggt.compute_dtype = dtype

    # ------------------------------------------------------------ trainable / frozen
    def set_target_statistics(self, cache) -> None:
        """Takes the target statistics ``target_norm`` needs from an open feature cache
        (``fnav_data.features.open_features(dataset, name)``: mean/std, and the whitening matrix that
        ``fnav-data feature-stats`` computes for ``"whiten"``); nothing for ``"none"``."""
        self.target_norm.set_from_feature_cache(cache)

    def set_objectives(self, objectives: ObjectiveConfig) -> None:
        self.config.objectives = objectives
        self.apply_trainable_policy()

    def apply_trainable_policy(self) -> None:
        self.requires_grad_(True)
        self.model.visual.requires_grad_(self.config.train_vision_tower)
        # Their own switches, whatever the tower's; visual_mergers() is visual.merger, then the deepstack ones.
        settings = self.config
        for index, merger in enumerate(self.visual_mergers()):
            merger.requires_grad_(settings.train_visual_merger and (index == 0 or settings.train_deepstack_mergers))
        self.vggt.requires_grad_(False)
        self.inverse_next_proj.requires_grad_(False)
        for objective, head in HEAD_OF_OBJECTIVE.items():
            getattr(self, head).requires_grad_(self.config.objectives.enabled(objective))
        self.train(self.training)

    def train(self, mode: bool = True) -> FutureNavModel:
        super().train(mode)
        # Frozen parts stay in eval mode (no dropout, fixed statistics).
        if not self.config.train_vision_tower:
            self.model.visual.eval()
        self.vggt.eval()
        return self

    def visual_mergers(self) -> list[nn.Module]:
        """Qwen3-VL's multimodal merger: ``visual.merger`` and the deepstack mergers."""
        visual = self.model.visual
        return [visual.merger, *getattr(visual, "deepstack_merger_list", [])]

    def trainable_parameters(self) -> list[nn.Parameter]:
        """What the optimizer should get."""
        return [parameter for parameter in self.parameters() if parameter.requires_grad]

    # ----------------------------------------------------------------------- forward
    @property
    def merge_size(self) -> int:
        return self.qwen_config.vision_config.spatial_merge_size

    def position_ids(self, input_ids, mm_token_type_ids, image_grid_thw, attention_mask) -> torch.Tensor:
        """The language model's M-RoPE position ids ``[3, B, L]`` for a batch with images."""
        if mm_token_type_ids is None:
            raise BatchContractError("a batch with images needs mm_token_type_ids (for the M-RoPE positions)")
        return multimodal_position_ids(
            self.model, input_ids, mm_token_type_ids, image_grid_thw, attention_mask, self.merge_size
        )

    def forward(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        labels: torch.Tensor | None = None,
        mm_token_type_ids: torch.Tensor | None = None,
        pixel_values: torch.Tensor | None = None,
        image_grid_thw: torch.Tensor | None = None,
        images_vggt: torch.Tensor | None = None,
        spatial_features: torch.Tensor | None = None,
        action_labels: torch.Tensor | None = None,
        prev_action_labels: torch.Tensor | None = None,
        next_targets: torch.Tensor | None = None,
        next_target_mask: torch.Tensor | None = None,
        next_images_vggt: torch.Tensor | None = None,
        current_targets: torch.Tensor | None = None,
        current_target_mask: torch.Tensor | None = None,
        previous_frame_gap: torch.Tensor | None = None,
        **unknown,
    ) -> FutureNavOutput:
        """One training step's forward over a loader batch.

        Keys (see ``fnav_train.model.batch.INPUT_KEYS``): ``input_ids, attention_mask, labels,
        mm_token_type_ids, pixel_values, image_grid_thw`` (Qwen3-VL inputs; labels -100
        except the action tokens), ``images_vggt [B,S,3,H,W]`` (frames for fusion),
        ``action_labels [B]`` (action at t; not used by a loss), ``prev_action_labels [B]``
        (-1 at episode start), ``next_targets [B,D]`` + ``next_target_mask [B]`` (cached
        targets) or ``next_images_vggt [B,3,H,W]`` (targets computed online);
        ``current_targets``/``current_target_mask``/``previous_frame_gap`` (evaluation) are accepted, unused.
        An unknown key is an error, never silently dropped.
        """
        check_batch_keys(unknown)
        objectives = self.config.objectives
        layout = locate_sequence_layout(
            input_ids, attention_mask, labels, mm_token_type_ids, image_grid_thw, self.merge_size,
            self.config.answer_end_token_ids,
        )
        hidden = self._hidden_states(
            input_ids, attention_mask, mm_token_type_ids, pixel_values, image_grid_thw, images_vggt, layout,
            spatial_features=spatial_features,
        )

        losses: dict[str, torch.Tensor] = {}
        if labels is None:
            # Not a training batch: return next-token logits, run no head.
            return FutureNavOutput(loss=None, losses=losses, logits=self.lm_head(hidden))
        if objectives.policy:
            weights = None
            if objectives.policy_class_weights is not None:
                if action_labels is None:
                    raise BatchContractError("objectives.policy_class_weights needs the batch's action_labels")
                classes = torch.tensor(objectives.policy_class_weights, device=hidden.device)
                weights = classes[action_labels.to(hidden.device)]
            losses["policy"] = policy_loss(hidden, labels, self.lm_head, weights)
        needs_targets = objectives.forward or objectives.gen
        if needs_targets or objectives.inverse:
            summary = HeadSummaries(hidden, layout)
        if needs_targets:
            targets, target_mask = self._next_targets(next_targets, next_target_mask, next_images_vggt, hidden)
            targets = self.target_norm.normalise(targets)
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
        """For a batch whose assistant turn holds the (e.g. predicted) action marked in
        ``labels``: the forward/gen head outputs ``[B, D]`` (``*_prediction``, in the
        ``target_norm`` space the heads were trained in), the same mapped back to the cache's
        feature space (``*_features``; equal to the predictions for ``"none"``) and the inverse
        logits ``[B, 4]``."""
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
        summary = HeadSummaries(hidden, layout)
        forward = self.forward_head(torch.cat((summary.last_image, summary.action), dim=-1))
        gen = self.gen_head(torch.cat((summary.context, summary.current_image), dim=-1))
        return {
            "forward_prediction": forward,
            "gen_prediction": gen,
            "forward_features": self.target_norm.denormalise(forward),
            "gen_features": self.target_norm.denormalise(gen),
            "inverse_logits": self.inverse_head(summary.inverse_input()),
        }

    # --------------------------------------------------------------------- internals
    def _hidden_states(
        self, input_ids, attention_mask, mm_token_type_ids, pixel_values, image_grid_thw, images_vggt, layout,
        cache=None, position_ids=None, use_cache: bool = False, spatial_features=None, vision=None,
    ):
        encoder_outputs = None
        if pixel_values is not None or vision is not None:
            encoder_outputs = {"image": self.fused_image_features(
                pixel_values, image_grid_thw, images_vggt, layout, spatial_features=spatial_features, vision=vision)}
        if position_ids is None and cache is None and image_grid_thw is not None:
            position_ids = self.position_ids(input_ids, mm_token_type_ids, image_grid_thw, attention_mask)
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

    def image_features(self, pixel_values: torch.Tensor, image_grid_thw: torch.Tensor
                       ) -> BaseModelOutputWithDeepstackFeatures:
        """The Qwen3-VL vision tower's output per image (``pooler_output``: one tensor per image;
        ``deepstack_features``: per deepstack layer, one per image), before spatial fusion. The
        tower sees each image on its own, so an image's output does not depend on the others."""
        return self.model.get_image_features(
            pixel_values, image_grid_thw, return_dict=True, **self._vision_grid_inputs(image_grid_thw)
        )

    def fused_image_features(
        self,
        pixel_values: torch.Tensor | None,
        image_grid_thw: torch.Tensor,
        images_vggt: torch.Tensor | None,
        layout: SequenceLayout,
        spatial_features: torch.Tensor | None = None,
        vision: BaseModelOutputWithDeepstackFeatures | None = None,
    ) -> BaseModelOutputWithDeepstackFeatures:
        """Qwen3-VL image embeddings plus ``alpha * merger_vggt(spatial)``. The tower is frozen
        (its parameters need no grad, so autograd records nothing before the merger); the
        merger trains unless ``train_visual_merger`` is off.

        ``spatial_features [B, S, rows, columns, D]`` instead of ``images_vggt``: features already
        computed, frame k of sample b at ``[b, k]``, streamed in time order (what an agent that
        streams one frame per step has; in ``released`` fusion the current frame's is kept).
        ``vision``: :meth:`image_features` already computed (an agent keeps each frame's), instead
        of ``pixel_values``."""
        if vision is None:
            vision = self.image_features(pixel_values, image_grid_thw)
        image_embeds = list(vision.pooler_output)
        if images_vggt is not None or spatial_features is not None:
            spatial = self._spatial_embeddings(image_grid_thw, layout, image_embeds, images_vggt, spatial_features)
            alpha = self.config.fusion_alpha
            qwen = torch.cat(image_embeds)
            fused = qwen + alpha * torch.cat(spatial).to(qwen.dtype)
            image_embeds = fused.split([embed.shape[0] for embed in image_embeds])
        return BaseModelOutputWithDeepstackFeatures(
            pooler_output=tuple(image_embeds), deepstack_features=vision.deepstack_features
        )

    def _spatial_embeddings(
        self, image_grid_thw: torch.Tensor, layout: SequenceLayout, image_embeds, images_vggt=None,
        spatial_features=None,
    ) -> list[torch.Tensor]:
        given = images_vggt if spatial_features is None else spatial_features
        name, shape = ("images_vggt", "[B, S, 3, H, W]") if spatial_features is None else (
            "spatial_features", "[B, S, rows, columns, D]")
        if given.ndim != 5:
            raise BatchContractError(f"{name} must be {shape}, got {tuple(given.shape)}")
        batch, frames = given.shape[:2]
        too_many = [b for b, count in enumerate(layout.images_per_sample) if count > frames]
        if too_many:
            raise BatchContractError(f"samples {too_many} have more images than {name} has frames ({frames})")
        counts = layout.images_per_sample
        order = torch.arange(frames, device=given.device).repeat(batch, 1)
        if spatial_features is not None:
            # Already encoded, streamed in time order.
            rows, columns = spatial_features.shape[2:4]
            features = spatial_features.flatten(2, 3)
        else:
            patch = self.vggt.config.patch_size
            rows, columns = images_vggt.shape[-2] // patch, images_vggt.shape[-1] // patch
            if self.config.spatial_context == "frame":
                # Each frame on its own: the order is the frames' own (nothing is streamed).
                features = self.vggt.encode(images_vggt.flatten(0, 1)[:, None])[:, 0].unflatten(0, (batch, frames))
            else:
                # order[b, j] is the frame the encoder streams j-th for sample b: newest first with
                # reference_frame "last", in time order with "first". Padding frames stay after a
                # sample's own; the encoder is causal over frames, so they change nothing before them.
                if self.config.reference_frame == "last":
                    for b, count in enumerate(counts):
                        order[b, :count] = torch.arange(count - 1, -1, -1, device=images_vggt.device)
                rows_index = torch.arange(batch, device=images_vggt.device)[:, None]
                features = self.vggt.encode(images_vggt[rows_index, order])  # [B, S, P, D] streamed order, no grad
        features = features.to(self.merger_vggt.mlp[0].weight.dtype)
        token_counts = [embed.shape[0] for embed in image_embeds]

        if self.config.fusion_mode == "released":
            # The last frame each sample streams, merged and stretched over that sample's own
            # image tokens (the release stretches over the whole batch's; at batch size 1 the
            # two are the same). A sample without images contributes nothing.
            outputs, start = [], 0
            for b, count in enumerate(counts):
                own = token_counts[start : start + count]
                start += count
                if count == 0:
                    continue
                merged = self.merger_vggt(features[b, count - 1][None], rows, columns)[0]
                total = sum(own)
                if merged.shape[0] != total:
                    merged = F.interpolate(merged.T[None], size=total, mode="linear", align_corners=False)[0].T
                outputs.extend(torch.split(merged, own))
            return outputs

        # per_frame: image k of a sample uses that sample's frame k (wherever it was streamed):
        # position streamed_at[b, k] of the streamed order.
        streamed_at = torch.argsort(order, dim=1)
        counts_tensor = torch.tensor(counts, device=given.device)
        sample_of_image = torch.repeat_interleave(torch.arange(batch, device=given.device), counts_tensor)
        first_image = torch.cumsum(counts_tensor, 0) - counts_tensor
        frame_of_image = torch.arange(len(sample_of_image), device=given.device) - first_image[sample_of_image]
        selected = features[sample_of_image, streamed_at[sample_of_image, frame_of_image]]
        merged = self.merger_vggt(selected, rows, columns)
        merged_rows, merged_columns = self.merger_vggt.merged_grid(rows, columns)
        grid = merged.reshape(len(selected), merged_rows, merged_columns, -1).permute(0, 3, 1, 2)
        merge = self.merge_size
        sizes = [(grid_h // merge, grid_w // merge) for _, grid_h, grid_w in image_grid_thw.tolist()]
        if all(size == (merged_rows, merged_columns) for size in sizes):  # one shape: nothing to resample
            return list(grid.flatten(2).transpose(1, 2).unbind(0))
        outputs = []
        for index, size in enumerate(sizes):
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


class HeadSummaries:
    """The hidden-state summaries the heads read (and open-loop evaluation reads as they do)."""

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
