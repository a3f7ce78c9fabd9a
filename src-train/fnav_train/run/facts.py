"""What a run's config decides beyond its own fields, each fact computed by one function here:
the spatial encoder's architecture, the images' pixel options, the prompts' history length, the
model's config, and what its weights' dtype loses. :class:`fnav_train.run.resolved.ResolvedRun`
asks each once and hands the result on; the disk checks (:mod:`.paths`) ask the same functions,
before a run is resolved."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fnav_train.run.schema import DataConfig, ModelConfig, RunConfig

if TYPE_CHECKING:
    from fnav_train.model.config import FutureNavConfig
    from fnav_train.model.spatial.config import VGGTConfig

__all__ = ["futurenav_config", "image_options", "low_precision_weights_warning", "spatial_encoder_config",
           "training_history"]


def spatial_encoder_config(model: ModelConfig) -> VGGTConfig:
    """The spatial encoder of ``model.kind``: the tiny one for ``tiny``, VGGT-1B otherwise (by
    name, from :func:`fnav_train.model.spatial.registry.spatial_config`)."""
    from fnav_train.model.spatial.registry import spatial_config

    return spatial_config("tiny" if model.kind == "tiny" else "1b")


def image_options(data: DataConfig) -> dict:
    """The pixel settings of the run's images (``fnav_data.pixels.process_images``' options): the
    ones its loader makes the training batches with, and so its agent's."""
    return dict(qwen_source=data.qwen_source, min_pixels=data.min_pixels, max_pixels=data.max_pixels,
                vggt_width=data.vggt_width)


def training_history(config: RunConfig) -> tuple[int | None, str]:
    """The history length the run's prompts had: ``data.max_history``, else what its first
    dataset was built with; (None, why) when neither is known (the agent's default applies)."""
    import fnav_data

    if config.data.max_history is not None:
        return config.data.max_history, "the run's data.max_history"
    for directory in config.data.datasets[:1]:
        try:
            built = fnav_data.open_dataset(directory).built_max_history
        except fnav_data.FnavError as e:
            return None, f"the default: the run's dataset cannot be read to learn its max_history: {e}"
        if built is not None:
            return built, f"what {directory} was built with"
    return None, "the default: the run names no dataset that records its max_history"


def futurenav_config(config: RunConfig, answer_end_token_ids: tuple[int, ...] | None = None) -> FutureNavConfig:
    """The :class:`FutureNavConfig` of ``config.model`` and ``config.objectives`` (the answer's
    end tokens from the run's tokenizer; the default Qwen ``<|im_end|>`` without one)."""
    from fnav_train.model.config import FutureNavConfig

    settings = config.model
    ends = {} if answer_end_token_ids is None else {"answer_end_token_ids": answer_end_token_ids}
    return FutureNavConfig(
        fusion_alpha=settings.fusion_alpha, fusion_mode=settings.fusion_mode,
        reference_frame=settings.reference_frame, spatial_context=settings.spatial_context,
        target_norm=settings.target_norm,
        train_visual_merger=settings.train_visual_merger, train_deepstack_mergers=settings.train_deepstack_mergers,
        train_vision_tower=settings.train_vision_tower,
        merger_hidden_dim=settings.merger_hidden_dim,
        spatial=spatial_encoder_config(settings),
        objectives=config.objectives, **ends,
    )


def low_precision_weights_warning(config: RunConfig) -> str | None:
    """What training in ``model.dtype: bfloat16`` loses, said at the start of such a run."""
    if config.model.dtype == "float32":
        return None
    return (f"warning: model.dtype {config.model.dtype}: the optimizer updates {config.model.dtype} weights, and an "
            f"update below their spacing is lost (lr {config.optim.lr:g} on a weight near 0.02, whose bfloat16 "
            "spacing is 1.2e-4); model.dtype float32 keeps float32 master weights (as the release trains)")
