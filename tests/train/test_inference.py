import contextlib

import pytest
import torch

from fnav_train import BatchContractError, parse_action_text
from fnav_train.serve.inference import ActionVocabulary, predict_action
from fnav_train.model.tiny import IM_END
from tiny_batches import TINY_ACTION_TOKENS, synthetic_batch

PROMPT_KEYS = ("input_ids", "attention_mask", "mm_token_type_ids")


def prompt_of(batch):
    """Cut each training sample before its answer (equal-length prompts, no padding)."""
    cut = int((batch["labels"][0] != -100).nonzero()[0])
    prompt = {key: batch[key][:, :cut] for key in PROMPT_KEYS}
    prompt.update({key: batch[key] for key in ("pixel_values", "image_grid_thw", "images_vggt")})
    return prompt


@pytest.fixture
def prompt(qwen_config):
    return prompt_of(synthetic_batch(qwen_config, images_per_sample=(2, 2)))


VOCABULARY = ActionVocabulary(TINY_ACTION_TOKENS, (IM_END,))


def test_parse_action_text_like_the_released_agent():
    assert parse_action_text(" TURN_LEFT\n") == 2
    assert parse_action_text("I will STOP now") == 0
    assert parse_action_text("go MOVE_FORWARD") == 1
    assert parse_action_text("???") == 1  # released fallback


def test_scoring_mode_equals_full_sequence_log_probabilities(make_model, prompt):
    model = make_model()
    prediction = predict_action(model, prompt, VOCABULARY, mode="score")
    length = prompt["input_ids"].shape[1]
    with torch.no_grad():
        for index, ids in enumerate(TINY_ACTION_TOKENS.values()):
            full = dict(prompt)
            full["input_ids"] = torch.cat((prompt["input_ids"], torch.tensor([ids] * 2)), dim=1)
            full["attention_mask"] = torch.ones_like(full["input_ids"])
            full["mm_token_type_ids"] = torch.cat(
                (prompt["mm_token_type_ids"], torch.zeros(2, len(ids), dtype=torch.long)), dim=1
            )
            log_probs = model(**full).logits.log_softmax(-1)
            expected = sum(log_probs[:, length - 1 + j, token] for j, token in enumerate(ids))
            torch.testing.assert_close(prediction.scores[:, index], expected, atol=1e-4, rtol=1e-4)
    assert torch.equal(prediction.actions, prediction.scores.argmax(1))


def left_padded_prompts(qwen_config):
    """Two prompts of different lengths (2 images and 1 image), left-padded, plus each alone."""
    batch = synthetic_batch(qwen_config, images_per_sample=(2, 1))
    rows = [ids[: int((labels != -100).nonzero()[0])] for ids, labels in zip(batch["input_ids"], batch["labels"])]
    width = max(len(row) for row in rows)
    input_ids = torch.zeros(2, width, dtype=torch.long)
    attention_mask = torch.zeros(2, width, dtype=torch.long)
    for index, row in enumerate(rows):
        input_ids[index, width - len(row):] = row
        attention_mask[index, width - len(row):] = 1
    image = qwen_config.image_token_id
    padded = dict(input_ids=input_ids, attention_mask=attention_mask, mm_token_type_ids=(input_ids == image).long(),
                  pixel_values=batch["pixel_values"], image_grid_thw=batch["image_grid_thw"],
                  images_vggt=batch["images_vggt"])
    patches = int(batch["image_grid_thw"][0].prod())
    alone = [
        dict(input_ids=row[None], attention_mask=torch.ones(1, len(row), dtype=torch.long),
             mm_token_type_ids=(row[None] == image).long(),
             pixel_values=batch["pixel_values"][first * patches:(first + count) * patches],
             image_grid_thw=batch["image_grid_thw"][first:first + count],
             images_vggt=batch["images_vggt"][index:index + 1, :count])
        for index, (row, first, count) in enumerate(zip(rows, (0, 2), (2, 1)))
    ]
    return padded, alone


def test_left_padded_scoring_equals_each_prompt_alone(make_model, qwen_config):
    model = make_model()
    padded, alone = left_padded_prompts(qwen_config)
    scores = predict_action(model, padded, VOCABULARY, mode="score").scores
    for row, prompt in enumerate(alone):
        torch.testing.assert_close(scores[row], predict_action(model, prompt, VOCABULARY, mode="score").scores[0],
                                   atol=1e-4, rtol=1e-4)


def test_greedy_equals_uncached_argmax_decoding_on_left_padded_prompts(make_model, qwen_config):
    model = make_model()
    padded, _ = left_padded_prompts(qwen_config)
    as_text = ActionVocabulary(TINY_ACTION_TOKENS, (IM_END,), decode=lambda ids: " ".join(map(str, ids)))
    prediction = predict_action(model, padded, as_text, mode="greedy", max_new_tokens=4)
    expected, current = [[], []], dict(padded)
    with torch.no_grad():
        for _ in range(4):  # full re-encoding every step, no KV cache
            token = model(**current).logits[:, -1].argmax(-1)
            for row in range(2):
                expected[row].append(int(token[row]))
            ones = torch.ones(2, 1, dtype=torch.long)
            current = dict(current, input_ids=torch.cat((current["input_ids"], token[:, None]), 1),
                           attention_mask=torch.cat((current["attention_mask"], ones), 1),
                           mm_token_type_ids=torch.cat((current["mm_token_type_ids"], 0 * ones), 1))
    # Decoding stops at the end token; compare up to it.
    for row in range(2):
        stop = expected[row].index(IM_END) if IM_END in expected[row] else 4
        assert prediction.texts[row] == " ".join(map(str, expected[row][:stop]))
    assert prediction.actions.tolist() == [parse_action_text(text) for text in prediction.texts]


@pytest.mark.parametrize("mode", ["score", "greedy"])
def test_policy_only_inference_does_not_run_the_heads(make_model, prompt, mode):
    model = make_model()
    calls = []
    for name in ("forward_head", "inverse_head", "gen_head", "inverse_next_proj"):
        getattr(model, name).register_forward_hook(lambda *args, name=name: calls.append(name))
    predict_action(model, prompt, VOCABULARY, mode=mode)
    assert calls == []


def test_right_padded_prompts_are_refused(make_model, prompt):
    prompt = dict(prompt)
    prompt["attention_mask"] = prompt["attention_mask"].clone()
    prompt["attention_mask"][0, -1] = 0
    with pytest.raises(BatchContractError, match="left-padded"):
        predict_action(make_model(), prompt, VOCABULARY)


def test_the_prefill_runs_the_last_layer_for_the_last_position_alone(make_model, qwen_config, monkeypatch):
    """The prefill's last-position layer gives the last logits and the cache (every position of
    every layer) of the plain forward, on left-padded prompts."""
    from fnav_train.serve import inference

    model = make_model().eval()
    assert len(model.model.language_model.layers) > len(qwen_config.vision_config.deepstack_visual_indexes)
    padded, _ = left_padded_prompts(qwen_config)
    prompt = inference._prompt(padded)
    shapes = []
    original = inference._LastPositionLayer.forward

    def recording(self, hidden, *args, **kwargs):
        shapes.append(tuple(hidden.shape))
        return original(self, hidden, *args, **kwargs)

    monkeypatch.setattr(inference._LastPositionLayer, "forward", recording)
    logits, cache, _, _ = inference._prefill(model, prompt)
    assert len(shapes) == 1 and shapes[0][:2] == tuple(padded["input_ids"].shape)  # the layer saw every position
    assert type(model.model.language_model.layers[-1]).__name__ == "Qwen3VLTextDecoderLayer"  # put back
    with monkeypatch.context() as plain:
        plain.setattr(inference, "_last_position_only", lambda model: contextlib.nullcontext())
        expected_logits, expected_cache, _, _ = inference._prefill(model, prompt)
    torch.testing.assert_close(logits, expected_logits, atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        torch.testing.assert_close(logits, model(**padded).logits[:, -1].float(), atol=1e-5, rtol=1e-5)
    for got, want in zip(cache.layers, expected_cache.layers):
        torch.testing.assert_close(got.keys, want.keys, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(got.values, want.values, atol=1e-5, rtol=1e-5)
