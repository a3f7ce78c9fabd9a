"""Published Qwen3-VL sizes: what ``fnav-train plan`` plans for when the recipe's checkpoint is
not on this machine, and random-weight runs (benchmarks, shape checks).

For real training load the checkpoint's own config with ``FutureNavModel.from_qwen3vl``.
Values mirror the public ``Qwen/Qwen3-VL-4B-Instruct`` and ``Qwen3-VL-8B-Instruct`` config.json.
"""

from __future__ import annotations

from transformers import Qwen3VLConfig

#: Qwen3-VL's vocabulary size (the published configs'; the tiny model takes it with
#: ``qwen_vocabulary=True``).
QWEN_VOCAB_SIZE = 151936


def _qwen3vl_config(hidden: int, intermediate: int, vision: dict, tie_word_embeddings: bool) -> Qwen3VLConfig:
    """The fields the published 4B and 8B configs share, with their own sizes."""
    return Qwen3VLConfig(
        text_config=dict(
            vocab_size=QWEN_VOCAB_SIZE, hidden_size=hidden, intermediate_size=intermediate, num_hidden_layers=36,
            num_attention_heads=32, num_key_value_heads=8, head_dim=128, max_position_embeddings=262144,
            rope_parameters={"rope_type": "default", "rope_theta": 5000000.0, "mrope_section": [24, 20, 20],
                             "mrope_interleaved": True},
        ),
        vision_config=dict(num_heads=16, out_hidden_size=hidden, patch_size=16, spatial_merge_size=2,
                           temporal_patch_size=2, num_position_embeddings=2304, **vision),
        tie_word_embeddings=tie_word_embeddings,
    )


def qwen3vl_4b_config() -> Qwen3VLConfig:
    """Values of the public ``Qwen/Qwen3-VL-4B-Instruct`` config.json."""
    return _qwen3vl_config(2560, 9728, dict(depth=24, hidden_size=1024, intermediate_size=4096,
                                            deepstack_visual_indexes=[5, 11, 17]), tie_word_embeddings=True)


def qwen3vl_8b_config() -> Qwen3VLConfig:
    """Values of the public ``Qwen/Qwen3-VL-8B-Instruct`` config.json."""
    return _qwen3vl_config(4096, 12288, dict(depth=27, hidden_size=1152, intermediate_size=4304,
                                             deepstack_visual_indexes=[8, 16, 24]), tie_word_embeddings=False)
