"""The batch-wide position ids equal transformers' own loops, for every layout the loader makes."""

import pytest
import torch
from transformers.vision_utils import get_vision_interpolation_indices_and_weights, get_vision_position_ids

from fnav_train.model.positions import VisionGridInputs, _padding_only_at_the_ends, multimodal_position_ids

GRIDS = ((1, 4, 4), (1, 4, 6), (1, 6, 4), (1, 2, 2), (1, 8, 2))


def _batch(qwen_config, seed: int, left_padded: bool, adjacent_images: bool = False):
    generator = torch.Generator().manual_seed(seed)

    def draw(low: int, high: int) -> int:
        return int(torch.randint(low, high, (1,), generator=generator))

    def text(most: int) -> list[int]:
        return torch.randint(20, 400, (draw(1, most),), generator=generator).tolist()

    merge = qwen_config.vision_config.spatial_merge_size
    image, start, end = qwen_config.image_token_id, qwen_config.vision_start_token_id, qwen_config.vision_end_token_id
    rows, grids = [], []
    for _ in range(draw(1, 5)):
        ids = text(6)
        for _ in range(draw(0, 5)):
            grid = GRIDS[draw(0, len(GRIDS))]
            grids.append(grid)
            tokens = [image] * (grid[0] * grid[1] * grid[2] // merge**2)
            ids += tokens if adjacent_images else [start, *tokens, end]
        ids += text(9)
        rows.append(ids)
    length = max(map(len, rows))
    input_ids = torch.zeros(len(rows), length, dtype=torch.long)
    attention_mask = torch.zeros_like(input_ids)
    for row, ids in enumerate(rows):
        span = slice(length - len(ids), length) if left_padded else slice(0, len(ids))
        input_ids[row, span] = torch.tensor(ids)
        attention_mask[row, span] = 1
    grid_thw = torch.tensor(grids, dtype=torch.long).reshape(-1, 3)
    return input_ids, (input_ids == image).long(), grid_thw, attention_mask


@pytest.mark.parametrize("left_padded", [False, True])
def test_multimodal_position_ids_equal_get_rope_index(make_model, qwen_config, left_padded):
    backbone = make_model().model
    merge = qwen_config.vision_config.spatial_merge_size
    compared = 0
    for seed in range(40):
        input_ids, types, grid_thw, mask = _batch(qwen_config, seed, left_padded)
        if not len(grid_thw):
            continue
        expected, _ = backbone.get_rope_index(input_ids, types, grid_thw, attention_mask=mask)
        ours = multimodal_position_ids(backbone, input_ids, types, grid_thw, mask, merge)
        assert ours.dtype == expected.dtype
        assert torch.equal(ours, expected), seed
        compared += 1
        if not left_padded:  # no mask at all: every token counts
            expected, _ = backbone.get_rope_index(input_ids, types, grid_thw)
            assert torch.equal(multimodal_position_ids(backbone, input_ids, types, grid_thw, None, merge), expected)
    assert compared >= 20


def test_images_not_separated_by_text_are_left_to_transformers(make_model, qwen_config):
    """get_rope_index takes a run of adjacent images for one image (and fails when the grids then
    do not add up); the fallback gives its result or its error."""
    backbone = make_model().model
    merge = qwen_config.vision_config.spatial_merge_size
    outcomes = set()
    for seed in range(40):
        input_ids, types, grid_thw, mask = _batch(qwen_config, seed, False, adjacent_images=True)
        if len(grid_thw) < 2:
            continue
        try:
            expected, _ = backbone.get_rope_index(input_ids, types, grid_thw, attention_mask=mask)
        except RuntimeError:
            with pytest.raises(RuntimeError):
                multimodal_position_ids(backbone, input_ids, types, grid_thw, mask, merge)
            outcomes.add("error")
            continue
        assert torch.equal(multimodal_position_ids(backbone, input_ids, types, grid_thw, mask, merge), expected)
        outcomes.add("equal")
    assert outcomes == {"error", "equal"}


def test_padding_inside_a_row_is_left_to_transformers(make_model, qwen_config):
    """get_rope_index drops masked tokens, so masking the end/start tokens between two images
    joins them into one run; the fallback gives its result or its error."""
    backbone = make_model().model
    merge = qwen_config.vision_config.spatial_merge_size
    start, end = qwen_config.vision_start_token_id, qwen_config.vision_end_token_id
    joined = 0
    for seed in range(40):
        input_ids, types, grid_thw, mask = _batch(qwen_config, seed, False)
        between = [(row, k) for row, k in ((input_ids[:, :-1] == end) & (input_ids[:, 1:] == start)).nonzero().tolist()]
        if not between:
            continue
        row, k = between[0]
        mask = mask.clone()
        mask[row, k : k + 2] = 0  # the images either side now touch
        assert not _padding_only_at_the_ends(mask.bool())
        joined += 1
        try:
            expected, _ = backbone.get_rope_index(input_ids, types, grid_thw, attention_mask=mask)
        except RuntimeError:
            with pytest.raises(RuntimeError):
                multimodal_position_ids(backbone, input_ids, types, grid_thw, mask, merge)
            continue
        assert torch.equal(multimodal_position_ids(backbone, input_ids, types, grid_thw, mask, merge), expected)
    assert joined >= 5


def test_a_grid_that_does_not_match_the_image_tokens_raises_as_transformers_does(make_model, qwen_config):
    backbone = make_model().model
    input_ids, types, grid_thw, mask = next(
        b for seed in range(40) if len((b := _batch(qwen_config, seed, False))[2]) >= 2
    )
    with pytest.raises(Exception) as expected:
        backbone.get_rope_index(input_ids, types, grid_thw[:-1], attention_mask=mask)
    merge = qwen_config.vision_config.spatial_merge_size
    with pytest.raises(type(expected.value)):
        multimodal_position_ids(backbone, input_ids, types, grid_thw[:-1], mask, merge)


def test_vision_grid_inputs_equal_transformers_for_mixed_and_repeated_grids(make_model):
    visual = make_model().model.visual
    inputs = VisionGridInputs(visual)
    for grids in ([(1, 4, 4)] * 17, [(1, 4, 6), (1, 4, 4), (1, 4, 6), (2, 6, 4)], [(1, 8, 2)]):
        grid_thw = torch.tensor(grids)
        indices, weights = get_vision_interpolation_indices_and_weights(
            grid_thw, visual.num_grid_per_side, mode=visual.interpolation_mode,
            align_corners=visual.interpolation_align_corners, spatial_merge_size=visual.spatial_merge_size,
        )
        positions = get_vision_position_ids(grid_thw, visual.spatial_merge_size)
        for _ in range(2):  # computed, then from the cache
            given = inputs(grid_thw)
            assert torch.equal(given["image_position_ids"], positions)
            assert torch.equal(given["image_interp_indices"], indices)
            assert torch.equal(given["image_interp_weights"], weights)


def test_the_forward_gives_the_loss_of_transformers_own_position_ids(make_model, batch):
    """The forward's loss is the one transformers' own position ids give."""
    model = make_model()
    model.eval()
    ours = model(**batch).loss
    backbone = model.model
    positions, _ = backbone.get_rope_index(
        batch["input_ids"], batch["mm_token_type_ids"], batch["image_grid_thw"], attention_mask=batch["attention_mask"]
    )
    model.position_ids = lambda *args: positions
    model._vision_grid_inputs = lambda grid: {}  # transformers computes them
    assert torch.equal(ours, model(**batch).loss)
