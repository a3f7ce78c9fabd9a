"""bench/gpu_check.py's --tiny path, so the GPU check runs the first time a GPU is at hand: the
same code as on the GPU (the recipes' model, step, loader and agent) on the CPU with the tiny model."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

from fnav_helpers import needs_qwen_tokenizer

ROOT = Path(__file__).resolve().parents[2]
OBJECTIVES = {"policy only": {"total", "policy"}, "all four": {"total", "policy", "forward", "inverse", "gen"}}


@needs_qwen_tokenizer
def test_the_gpu_checks_tiny_path_fills_every_row_of_its_table(tmp_path):
    out = tmp_path / "out"
    command = [sys.executable, str(ROOT / "bench" / "gpu_check.py"), "--tiny", "--out", str(out), "--steps", "2",
               "--loader-batches", "4", "--fed-steps", "1", "--agent-steps", "10", "--agent-episodes", "2"]
    environment = {**os.environ, "OMP_NUM_THREADS": "2", "HF_HUB_OFFLINE": "1"}
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, env=environment)
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads((out / "gpu_check.json").read_text())

    for name, objectives in OBJECTIVES.items():
        step = results["step"][name]
        assert not step.get("out_of_memory") and len(step["times"]) == 2 and step["step_s"] > 0
        assert set(step["losses"]) == objectives and all(math.isfinite(v) for v in step["losses"].values())
        # The plan is asked about the batch that was stepped: a 9-frame sample and its own text (its
        # image tokens follow the frame, the loader's the released VGGT crop: equal at 64x64 and 640x480).
        assert step["plan"]["sequence_tokens"] == step["tokens"] and step["plan"]["total_gib"] > 0
    assert results["step"]["policy only"]["trainable_parameters"] < results["step"]["all four"]["trainable_parameters"]
    for dtype in ("uint8", "bfloat16"):
        loader = results["loader"][dtype]
        assert loader["samples_per_s"] > 0 and loader["fed_samples_per_s"] > 0 and not loader["out_of_memory"]
    assert set(results["device_inputs"]) == {"pixel_values", "images_vggt"}
    agent = results["agent"]
    assert agent["steps"] == 10 and agent["episodes"] == 2 and agent["step_ms"] > 0 and agent["batched_step_ms"] > 0

    table = (out / "gpu_check.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| part")]
    assert [row.split(" | ")[0] for row in rows] == ["| step"] * 2 + ["| loader alone"] * 2 + ["| loader + step"] * 2 \
        + ["| uint8 frames made into inputs on the device"] * 2 + ["| agent"] * 2
    assert table in done.stdout  # printed as written
