"""FutureNav settings that sit on top of a Qwen3-VL config."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from fnav_train.model.spatial.config import VGGTConfig

OBJECTIVES = ("policy", "forward", "inverse", "gen")
FUSION_MODES = ("per_frame", "released")
#: Which frame the spatial encoder treats as its reference (VGGT's first frame): ``"last"`` (the
#: released training default) reverses each sample's frames so the current one leads; ``"first"``
#: keeps them in time order, as the released agent streams them at evaluation.
REFERENCE_FRAMES = ("last", "first")
#: What each frame's spatial features see: ``"stream"`` (the release) the frames streamed before
#: it (a sample's shown frames in training, the whole episode in the agent); ``"frame"`` the frame
#: alone, so a frame's features are the same in training and in the agent, and the same as its
#: forward/gen target's (the feature cache encodes each frame on its own).
SPATIAL_CONTEXTS = ("stream", "frame")
#: What the released model code assumes when a checkpoint's config.json has no reference_frame
#: (its training arguments write one; "last" is their default).
RELEASED_MODEL_REFERENCE_FRAME = "first"
#: The space the forward and generation heads predict in (``fnav_train.model.targets``): the cached
#: features as they are (the paper), standardised per dimension, or ZCA-whitened.
TARGET_NORMS = ("none", "standardise", "whiten")


@dataclass
class ObjectiveConfig:
    """Which objectives run and their weights: L = sum(weight * loss) over enabled ones.

    Defaults follow the paper: ``L_policy + 0.1 L_forward + 0.1 L_inverse + 0.1 L_gen``.
    ``policy_class_weights`` (ours) weighs the policy loss's samples by their action.
    A disabled objective's head is not run and is frozen (so DDP sees no unused parameter).

    The scale of λ: the paper writes the forward and generation losses as a squared L2 norm,
    ``||ŝ - s||²``; here (as in the released code) they are the *mean* over the ``D`` target
    dimensions (D = 2048 for VGGT-1B), ``||ŝ - s||² / D``. So ``forward_weight = 0.1`` here is
    ``0.1 / 2048 ≈ 4.9e-5`` on the paper's squared norm; to weight the squared norm by 0.1, set
    ``0.1 * D``. With ``target_norm`` other than ``"none"`` the targets are first mapped to unit
    variance, which changes the loss scale again (see ``FutureNavConfig``).
    """

    policy: bool = True
    forward: bool = True
    inverse: bool = True
    gen: bool = True
    policy_weight: float = 1.0
    forward_weight: float = 0.1
    inverse_weight: float = 0.1
    gen_weight: float = 0.1
    #: Per action class (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT), how much a sample of that
    #: action counts in the policy loss (a weighted mean over the answer tokens); null: all alike
    #: (the paper). Ours, for imbalanced data: STOP is one step of an episode of ~50.
    policy_class_weights: tuple[float, float, float, float] | None = None

    def enabled(self, name: str) -> bool:
        if name not in OBJECTIVES:
            raise KeyError(f"unknown objective {name!r}; known: {OBJECTIVES}")
        return bool(getattr(self, name))

    def weight(self, name: str) -> float:
        return float(getattr(self, f"{name}_weight"))


@dataclass
class FutureNavConfig:
    """Model settings beyond the Qwen3-VL backbone.

    fusion_mode:
      * ``"per_frame"`` (default): each image token block is fused with the spatial features
        of its own frame, resampled (bilinear, 2-D) to that image's merged-token grid.
      * ``"released"``: as the released code, only the last frame the spatial encoder streams is
        merged into tokens, which are stretched linearly over the image tokens (of each sample
        on its own: identical to the release at batch size 1; the release stretches over the
        whole batch, which leaks one sample's frames into another's). Use it to reproduce
        released checkpoints.
    reference_frame: ``"last"`` (the released training default: each sample's frames are
      streamed newest first, so in ``released`` fusion the kept "last streamed" frame is the
      *oldest* one) or ``"first"`` (time order: the kept frame is the current one, as the
      released agent streams at evaluation). ``per_frame`` fusion maps features back to their
      own frames either way.
    spatial_context: what a frame's spatial features are computed from (``SPATIAL_CONTEXTS``):
      ``"stream"`` (default, the release: in training the sample's shown frames streamed in
      ``reference_frame`` order; the agent streams the whole episode, with the released cache
      rule, so the two differ once a frame has earlier frames) or ``"frame"`` (ours: each frame
      encoded on its own, in training and in the agent alike; what a model trained from scratch
      in the built-in world uses, so that its inputs at inference are the ones it trained on).
    target_norm: the space the forward and generation heads predict in (``TARGET_NORMS``):
      ``"none"`` (default, the paper: the cached features as they are), ``"standardise"``
      (``(s - mean) / std`` per dimension, from the cache's stats.npy) or ``"whiten"``
      (``(s - mean) @ W``, the cache's ZCA matrix from ``fnav-data feature-stats``). Where the
      per-dimension variances differ widely, the MSE on raw features is dominated by the
      high-variance dimensions; normalised targets weight every dimension (whitened: every
      direction) equally. Set the statistics with
      ``model.set_target_statistics(fnav_data.features.open_features(dataset, name))``; they are buffers
      in the state dict.
    train_visual_merger: train Qwen3-VL's multimodal merger (``visual.merger`` and the deepstack
      mergers ``visual.deepstack_merger_list``), as the paper does ("the language model,
      multimodal merger, and four world-action heads"); False freezes it with the vision tower.
    train_deepstack_mergers: with ``train_visual_merger``, whether the deepstack mergers train too
      (default True, ours). The released training script's ``set_model`` (``tune_mm_mlp``)
      unfreezes ``visual.merger`` alone, so False trains what the release trains.
    train_vision_tower: train the rest of Qwen3-VL's vision tower too (patch embedding, blocks).
      Off by default: the paper freezes it, a pretrained tower being the point. On is for models
      trained from scratch (the tiny model on the built-in world), whose random tower would
      otherwise stay a fixed random projection of the pixels.
    """

    fusion_alpha: float = 0.2
    fusion_mode: str = "per_frame"
    reference_frame: str = "last"
    spatial_context: str = "stream"
    target_norm: str = "none"
    train_visual_merger: bool = True
    train_deepstack_mergers: bool = True
    train_vision_tower: bool = False
    merger_hidden_dim: int = 4096
    # Tokens that close the assistant's answer (Qwen's ``<|im_end|>`` = 151645). The loader
    # labels it by default; it is policy-supervised but never taken as the "last action
    # token" that ``forward_head`` reads.
    answer_end_token_ids: tuple[int, ...] = (151645,)
    spatial: VGGTConfig = field(default_factory=VGGTConfig.vggt_1b)
    objectives: ObjectiveConfig = field(default_factory=ObjectiveConfig)

    def __post_init__(self) -> None:
        self.answer_end_token_ids = tuple(int(i) for i in self.answer_end_token_ids)
        if self.fusion_mode not in FUSION_MODES:
            raise ValueError(f"fusion_mode must be one of {FUSION_MODES}, got {self.fusion_mode!r}")
        if self.reference_frame not in REFERENCE_FRAMES:
            raise ValueError(f"reference_frame must be one of {REFERENCE_FRAMES}, got {self.reference_frame!r}")
        if self.spatial_context not in SPATIAL_CONTEXTS:
            raise ValueError(f"spatial_context must be one of {SPATIAL_CONTEXTS}, got {self.spatial_context!r}")
        if self.target_norm not in TARGET_NORMS:
            raise ValueError(f"target_norm must be one of {TARGET_NORMS}, got {self.target_norm!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> FutureNavConfig:
        values = dict(values)
        spatial = VGGTConfig.from_dict(values.pop("spatial", {}))
        objectives = ObjectiveConfig(**values.pop("objectives", {}))
        return cls(spatial=spatial, objectives=objectives, **values)
