"""The chat text of a sample for Qwen3-VL, and a dataset's prompts tokenised once.

- :mod:`.chat`: ``ChatTokenizer``, one per-step sample to ``input_ids``, ``labels`` and
  ``mm_token_type_ids`` (what the Qwen3-VL-Instruct template and processor give), ``collate_text``;
- :mod:`.cache`: the text cache's format and its reader (``find_text_cache``, ``TextCache``);
- :mod:`.cache_writer`: ``write_text_cache`` (``fnav-data tokenize``)."""

from fnav_data.text.cache import TextCache, find_text_cache
from fnav_data.text.cache_writer import write_text_cache
from fnav_data.text.chat import (
    DEFAULT_SYSTEM_PROMPT,
    IGNORE_INDEX,
    IMAGE_PLACEHOLDER,
    STEP_FIELD,
    ChatTokenizer,
    collate_text,
    image_token_counts,
    instruction_donors,
)

__all__ = ["DEFAULT_SYSTEM_PROMPT", "IGNORE_INDEX", "IMAGE_PLACEHOLDER", "STEP_FIELD", "ChatTokenizer", "TextCache",
           "collate_text", "find_text_cache", "image_token_counts", "instruction_donors", "write_text_cache"]
