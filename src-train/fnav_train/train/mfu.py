"""Model FLOPs utilisation: how much of the accelerators' dense bf16 peak the training step uses.

The estimate counts ``6 · N`` FLOPs per text token (forward 2N, backward 4N) for the language
model's ``N`` parameters (embeddings and LM head included), the standard dense-transformer
approximation. It leaves out attention's sequence-length term, the frozen vision tower's and
spatial encoder's forward passes and the heads, so it is a lower bound on the work done; the
same estimate across runs compares them.
"""

from __future__ import annotations

from torch import nn

#: Dense (no sparsity) bf16 tensor-core peaks, TFLOP/s per device, from the vendors' data sheets.
#: Matched in order against ``torch.cuda.get_device_name()``: more specific names first.
PEAK_BF16_TFLOPS: tuple[tuple[str, float], ...] = (
    ("H100 PCIe", 756.0),
    ("H100", 989.4),  # SXM
    ("H200", 989.4),
    ("A100", 312.0),
)


def peak_tflops(device_name: str) -> float | None:
    """The table's peak for a device name, or None when it is not in the table."""
    for key, value in PEAK_BF16_TFLOPS:
        if key in device_name:
            return value
    return None


def language_model_parameters(model: nn.Module) -> int:
    """Parameters of the language model and LM head (counted once when tied)."""
    seen: set[int] = set()
    count = 0
    for part in (model.model.language_model, model.lm_head):
        for parameter in part.parameters():
            if id(parameter) not in seen:
                seen.add(id(parameter))
                count += parameter.numel()
    return count


def model_flops_utilisation(tokens_per_s: float, parameters: int, devices: int, peak: float) -> float:
    """``6 · N · tokens/s`` over ``devices`` accelerators of ``peak`` TFLOP/s (tokens/s over the
    whole run, all ranks)."""
    if peak <= 0 or devices <= 0:
        raise ValueError(f"peak ({peak}) and devices ({devices}) must be positive")
    return 6.0 * parameters * tokens_per_s / (devices * peak * 1e12)
