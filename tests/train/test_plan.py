"""``fnav-train plan``: its parameter counts are the model's own, its activation and FLOP figures
agree with what PyTorch records on a tiny model, and it prints the real recipes' tables."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from fnav_train import cli
from fnav_train.model.futurenav import FutureNavModel
from fnav_train.run.loading import load_run_config
from fnav_train.run.schema import ConfigError
from fnav_train.run.facts import futurenav_config
from fnav_train.run.plan import (
    decoder_flops,
    language_model_activation_bytes,
    layer_activation_bytes,
    meta_model,
    parameter_groups,
    plan_run,
    qwen_shapes,
)
from fnav_train.train.parallel import apply_activation_checkpointing

CONFIGS = Path(__file__).resolve().parents[2] / "src-train" / "configs"
#: How far the activation and FLOP estimates may be from what PyTorch records on the tiny model.
ACTIVATION_TOLERANCE = 0.05
FLOP_TOLERANCE = 0.10
TOKENS = 256


@pytest.fixture(scope="module")
def tiny():
    config = load_run_config(CONFIGS / "smoke-cpu.yaml", ["data.datasets=[unused]"])
    qwen, _ = qwen_shapes(config)
    torch.manual_seed(0)
    model = FutureNavModel.from_qwen_config(qwen, futurenav_config(config))
    model.apply_trainable_policy()
    return config, qwen, model.train()


def test_the_plan_counts_the_models_own_parameters(tiny):
    config, qwen, model = tiny
    planned = parameter_groups(meta_model(config, qwen), 4)
    assert planned == parameter_groups(model, 4)
    unique = {id(p): p for p in model.parameters()}.values()  # a tied tensor once
    assert sum(g.parameters for g in planned) == sum(p.numel() for p in unique)
    assert sum(g.parameters for g in planned if g.trainable) == sum(p.numel() for p in unique if p.requires_grad)
    assert {g.name for g in planned if not g.trainable} >= {"spatial encoder"}


def _saved_activation_bytes(model, inputs: torch.Tensor, positions: torch.Tensor) -> int:
    """Bytes of the tensors autograd keeps for backward, parameters left out."""
    parameters = {p.untyped_storage().data_ptr() for p in model.parameters()}
    saved: dict[int, int] = {}

    def pack(tensor):
        storage = tensor.untyped_storage()
        if storage.data_ptr() not in parameters:
            saved[storage.data_ptr()] = storage.nbytes()
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        model.model.language_model(inputs_embeds=inputs, position_ids=positions)
    return sum(saved.values())


def _decoder_inputs(qwen, dtype):
    inputs = torch.randn(1, TOKENS, qwen.text_config.hidden_size, dtype=dtype, requires_grad=True)
    return inputs, torch.arange(TOKENS)[None, None].expand(3, 1, TOKENS)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_the_activation_estimate_is_what_autograd_keeps(tiny, dtype):
    config, qwen, model = tiny
    model = model.to(dtype) if dtype != torch.float32 else model
    try:
        measured = _saved_activation_bytes(model, *_decoder_inputs(qwen, dtype))
        estimate = language_model_activation_bytes(qwen.text_config, TOKENS, dtype.itemsize, checkpointing=False)
        assert abs(estimate - measured) <= ACTIVATION_TOLERANCE * measured, (estimate, measured)
    finally:
        model.float()


@pytest.mark.parametrize("tokens", [TOKENS, 4 * TOKENS])
def test_the_activation_estimate_under_autocast_over_float32_weights(tiny, tokens):
    """DDP's precision: float32 master weights, bfloat16 autocast. Autograd keeps the per-token
    activations of :func:`layer_activation_bytes` (``float32_weights``) plus autocast's bfloat16
    copy of every trained weight matrix, once whatever the length."""
    config, qwen, model = tiny
    inputs = torch.randn(1, tokens, qwen.text_config.hidden_size, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        measured = _saved_activation_bytes(model, inputs, torch.arange(tokens)[None, None].expand(3, 1, tokens))
    copies = 2 * sum(p.numel() for p in model.model.language_model.layers.parameters() if p.ndim == 2)
    estimate = language_model_activation_bytes(qwen.text_config, tokens, 2, checkpointing=False,
                                               float32_weights=True) + copies
    assert abs(estimate - measured) <= ACTIVATION_TOLERANCE * measured, (estimate, measured)


def test_with_activation_checkpointing_each_layer_keeps_its_input(tiny):
    config, qwen, _ = tiny
    torch.manual_seed(0)
    model = FutureNavModel.from_qwen_config(qwen, futurenav_config(config)).train()
    apply_activation_checkpointing(model)
    measured = _saved_activation_bytes(model, *_decoder_inputs(qwen, torch.float32))
    text = qwen.text_config
    # each layer's input, and the final norm's input, inverse norm and output
    kept = text.num_hidden_layers * TOKENS * text.hidden_size * 4 + TOKENS * (2 * text.hidden_size + 1) * 4
    assert abs(kept - measured) <= ACTIVATION_TOLERANCE * measured, (kept, measured)
    # ... and the backward pass's peak adds one layer's activations to that
    one_layer = layer_activation_bytes(text, TOKENS, 4)
    assert language_model_activation_bytes(text, TOKENS, 4, checkpointing=True) == kept + one_layer


def test_the_flop_estimate_is_what_pytorch_counts(tiny):
    _, qwen, model = tiny
    inputs, positions = _decoder_inputs(qwen, torch.float32)
    with FlopCounterMode(display=False) as counter:
        model.model.language_model(inputs_embeds=inputs, position_ids=positions).last_hidden_state.sum().backward()
    estimate = decoder_flops(model, qwen.text_config, TOKENS, checkpointing=False)
    assert abs(estimate - counter.get_total_flops()) <= FLOP_TOLERANCE * counter.get_total_flops()


@pytest.mark.parametrize("recipe", ["futurenav-4b-0k.yaml", "futurenav-8b-full.yaml"])
@pytest.mark.parametrize("gpus", [1, 8])
def test_plan_prints_the_real_recipes_at_1_and_8_gpus(recipe, gpus, capsys):
    assert cli.main(["plan", "--config", str(CONFIGS / recipe), "--gpus", str(gpus), "--gpu-memory", "80"]) == 0
    out = capsys.readouterr().out
    size = "8B" if "8b" in recipe else "4B"
    assert f"the built-in Qwen3-VL-{size} shapes" in out
    assert f"{gpus} GPU{'s' if gpus > 1 else ''} of 80.00 GiB" in out
    for row in ("| trainable | language_model |", "| frozen | spatial encoder |", "| gradients |",
                "| largest micro-batch that fits |", "per optimizer step"):
        assert row in out, row


def test_sharding_divides_the_optimizer_state_and_a_bigger_card_fits_more():
    def plan(strategy: str, memory: float):
        config = load_run_config(CONFIGS / "futurenav-8b-full.yaml",
                                 ["data.datasets=[unused]", f"distributed.strategy={strategy}"])
        return plan_run(config, gpus=8, gpu_memory_gib=memory)

    ddp, fsdp = plan("ddp", 80), plan("fsdp", 80)
    assert fsdp.optimizer * 8 == pytest.approx(ddp.optimizer, rel=1e-6)
    assert fsdp.largest_micro_batch > ddp.largest_micro_batch
    assert plan("fsdp", 141).largest_micro_batch > fsdp.largest_micro_batch


def test_a_plan_without_shapes_or_gpus_says_what_to_give(tmp_path, capsys):
    config = load_run_config(CONFIGS / "futurenav-4b-0k.yaml", ["data.datasets=[unused]", "model.path=/models/mine"])
    with pytest.raises(ConfigError, match="--model-config"):
        plan_run(config)
    assert cli.main(["plan", "--config", str(CONFIGS / "futurenav-4b-0k.yaml"), "--gpus", "0"]) == 2
    assert "--gpus must be at least 1" in capsys.readouterr().err
