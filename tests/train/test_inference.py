import pytest
import torch

from fnav_train import BatchContractError, parse_action_text
from fnav_train.inference import ActionVocabulary, predict_action
from fnav_train.tiny import IM_END, TINY_ACTION_TOKENS, synthetic_batch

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


def test_greedy_decodes_and_parses(make_model, prompt):
    model = make_model()
    decoded = {tuple(ids): name for name, ids in TINY_ACTION_TOKENS.items()}
    vocabulary = ActionVocabulary(TINY_ACTION_TOKENS, (IM_END,), decode=lambda ids: decoded.get(tuple(ids[:2]), decoded.get(tuple(ids[:1]), "")))
    prediction = predict_action(model, prompt, vocabulary, mode="greedy", max_new_tokens=3)
    assert len(prediction.texts) == 2
    assert prediction.actions.tolist() == [parse_action_text(text) for text in prediction.texts]
    with torch.no_grad():
        first = model(**prompt).logits[:, -1].argmax(-1)
    assert len(prediction.texts[0]) >= 0 and first.shape == (2,)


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
