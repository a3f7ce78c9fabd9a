"""The batch contract between the data loader and ``FutureNavModel.forward``, and where
in each sequence the heads read their hidden states."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from fnav_data.loader import BATCH_KEYS, OPTIONAL_BATCH_KEYS
from fnav_data.text import IGNORE_INDEX
from fnav_train.errors import FnavTrainError

#: ``mm_token_type_ids`` values (transformers' processor convention): 0 text, 1 image, 2 video.
IMAGE_TOKEN_TYPE, VIDEO_TOKEN_TYPE = 1, 2

#: Keys the model takes that no loader batch holds (the loader's keys, ``BATCH_KEYS`` and
#: ``OPTIONAL_BATCH_KEYS``, and their shapes are :mod:`fnav_data.loader`'s):
#: ``spatial_features`` ``[B, S, rows, columns, D]``, the spatial features of each sample's images
#: that an agent streamed already, in time order (in place of ``images_vggt``); ``next_images_vggt``
#: ``[B, 3, H, W]`` in [0, 1], frame t+1, for targets the frozen encoder computes online.
MODEL_ONLY_KEYS = ("spatial_features", "next_images_vggt")
#: Every batch key ``FutureNavModel.forward`` takes. It accepts and ignores the loader's optional
#: evaluation keys (no objective reads the current frame's target).
INPUT_KEYS = frozenset(BATCH_KEYS + OPTIONAL_BATCH_KEYS + MODEL_ONLY_KEYS)


class BatchContractError(FnavTrainError, ValueError):
    """The batch does not follow the loader contract (see ``INPUT_KEYS``)."""


def check_batch_keys(keys) -> None:
    unknown = sorted(set(keys) - INPUT_KEYS)
    if unknown:
        raise BatchContractError(
            f"unknown batch keys {unknown}; FutureNavModel.forward takes {sorted(INPUT_KEYS)}"
        )


@dataclass
class SequenceLayout:
    """Positions the objectives need, one entry per sample (all tensors on the batch device).

    ``image_spans`` lists, for every image of the batch in ``image_grid_thw`` order, its
    (sample, first token, end token). ``images_per_sample`` counts them per sample.
    """

    image_spans: list[tuple[int, int, int]]
    images_per_sample: list[int]
    context_index: torch.Tensor  # [B] token just before the assistant's answer
    action_index: torch.Tensor  # [B] last action token (teacher-forced), not a labelled <|im_end|>
    has_action: torch.Tensor  # [B] bool: the sample has labelled action tokens
    last_image_index: torch.Tensor  # [B] last token of the current image
    current_image_weights: torch.Tensor  # [B, L] averaging weights over the current image
    previous_image_weights: torch.Tensor  # [B, L] ... over the previous image (current if none)


def _span_weights(spans_by_sample: list[tuple[int, int] | None], length: int, device) -> torch.Tensor:
    weights = torch.zeros(len(spans_by_sample), length, device=device)
    for sample, span in enumerate(spans_by_sample):
        if span is not None:
            weights[sample, span[0] : span[1]] = 1.0 / (span[1] - span[0])
    return weights


def locate_sequence_layout(
    input_ids: torch.Tensor,
    attention_mask: torch.Tensor | None,
    labels: torch.Tensor | None,
    mm_token_type_ids: torch.Tensor | None,
    image_grid_thw: torch.Tensor | None,
    merge_size: int,
    end_token_ids: tuple[int, ...] = (),
) -> SequenceLayout:
    """``end_token_ids``: tokens closing the answer (``<|im_end|>``); when labelled they are
    skipped when locating the last action token."""
    batch, length = input_ids.shape
    device = input_ids.device
    valid = attention_mask.bool() if attention_mask is not None else torch.ones_like(input_ids, dtype=torch.bool)

    image_spans: list[tuple[int, int, int]] = []
    images_per_sample = [0] * batch
    current: list[tuple[int, int] | None] = [None] * batch
    previous: list[tuple[int, int] | None] = [None] * batch
    if image_grid_thw is not None and len(image_grid_thw):
        if mm_token_type_ids is None:
            raise BatchContractError("image_grid_thw is given but mm_token_type_ids is missing")
        tokens_per_image = (image_grid_thw.prod(-1) // merge_size**2).tolist()
        is_image = (mm_token_type_ids == IMAGE_TOKEN_TYPE) & valid
        positions_by_sample = [torch.nonzero(row).flatten().tolist() for row in is_image]
        image_cursor = 0
        for sample, positions in enumerate(positions_by_sample):
            offset = 0
            while offset < len(positions):
                if image_cursor >= len(tokens_per_image):
                    raise BatchContractError(
                        f"sample {sample} has more image tokens than image_grid_thw describes "
                        f"({len(tokens_per_image)} images)"
                    )
                count = tokens_per_image[image_cursor]
                start = positions[offset]
                end = positions[offset + count - 1] + 1 if offset + count <= len(positions) else None
                if end is None or end - start != count:
                    raise BatchContractError(
                        f"image {image_cursor} (sample {sample}) should cover {count} consecutive "
                        "image tokens; mm_token_type_ids and image_grid_thw disagree"
                    )
                image_spans.append((sample, start, end))
                images_per_sample[sample] += 1
                previous[sample] = current[sample]
                current[sample] = (start, end)
                image_cursor += 1
                offset += count
        if image_cursor != len(tokens_per_image):
            raise BatchContractError(
                f"image_grid_thw describes {len(tokens_per_image)} images but the batch has "
                f"image tokens for {image_cursor}"
            )
    previous = [prev if prev is not None else cur for prev, cur in zip(previous, current)]

    last_valid = (valid.long() * torch.arange(length, device=device)).amax(dim=1)
    if labels is not None:
        labelled = labels != IGNORE_INDEX
        action_tokens = labelled
        if end_token_ids:
            ends = torch.tensor(end_token_ids, dtype=labels.dtype, device=labels.device)
            action_tokens = labelled & ~torch.isin(labels, ends)
        has_action = action_tokens.any(dim=1)
        positions = torch.arange(length, device=device).expand(batch, -1)
        first_label = torch.where(labelled, positions, length).amin(dim=1)
        last_action = torch.where(action_tokens, positions, -1).amax(dim=1)
        context_index = torch.where(has_action, (first_label - 1).clamp(min=0), last_valid)
        action_index = torch.where(has_action, last_action, last_valid)
    else:
        has_action = torch.zeros(batch, dtype=torch.bool, device=device)
        context_index = last_valid
        action_index = last_valid

    last_image_index = torch.tensor(
        [span[1] - 1 if span is not None else 0 for span in current], device=device, dtype=torch.long
    )
    return SequenceLayout(
        image_spans=image_spans,
        images_per_sample=images_per_sample,
        context_index=context_index,
        action_index=action_index,
        has_action=has_action,
        last_image_index=last_image_index,
        current_image_weights=_span_weights(current, length, device),
        previous_image_weights=_span_weights(previous, length, device),
    )
