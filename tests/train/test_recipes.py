"""The recipes in src-train/configs/: each loads and validates, builds on its base as documented,
and the ablation rows switch exactly the objectives they name; `base:` chains are read with each
value's origin kept for error messages."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from fnav_train.run.loading import load_run_config
from fnav_train.run.schema import ConfigError

CONFIGS = Path(__file__).resolve().parents[2] / "src-train" / "configs"
RECIPES = sorted(p.name for p in CONFIGS.glob("*.yaml"))
#: JanusVLN's global batch: 1 per device x 8 accumulation x 64 GPUs.
GLOBAL_BATCH, GPUS = 512, 64


def test_every_recipe_is_listed():
    assert {"futurenav-4b-0k.yaml", "futurenav-4b-full.yaml", "futurenav-8b-0k.yaml", "futurenav-8b-full.yaml",
            "ablation-policy-only.yaml", "ablation-inverse.yaml", "ablation-forward.yaml", "ablation-gen.yaml",
            "smoke-cpu.yaml", "world-cpu.yaml"} <= set(RECIPES)


@pytest.mark.parametrize("name", RECIPES)
def test_each_recipe_loads_and_validates(name):
    # The CPU recipes name their dataset on the command line.
    on_command_line = name in ("smoke-cpu.yaml", "world-cpu.yaml")
    config = load_run_config(CONFIGS / name, ["data.datasets=[datasets/mini]"] if on_command_line else [])
    assert config.schedule.total_steps > 0


@pytest.mark.parametrize(("name", "samples"), [("futurenav-4b-0k.yaml", 2.43e6), ("futurenav-4b-full.yaml", 10.4e6),
                                               ("futurenav-8b-0k.yaml", 2.43e6), ("futurenav-8b-full.yaml", 10.4e6)])
def test_paper_recipes_train_one_epoch_at_a_global_batch_of_512(name, samples):
    config = load_run_config(CONFIGS / name)
    assert config.data.batch_size * config.train.grad_accumulation * GPUS == GLOBAL_BATCH
    assert config.schedule.total_steps == math.ceil(samples / GLOBAL_BATCH)
    assert config.schedule.warmup_steps == round(0.03 * config.schedule.total_steps)
    assert (config.optim.lr, config.optim.groups.merger.lr, config.optim.weight_decay) == (2e-5, 1e-5, 0.01)
    objectives = config.objectives
    assert all(objectives.enabled(o) for o in ("policy", "forward", "inverse", "gen"))
    assert (objectives.forward_weight, objectives.inverse_weight, objectives.gen_weight) == (0.1, 0.1, 0.1)
    assert config.model.fusion_alpha == 0.2 and config.model.merger_hidden_dim == 4096
    # Qwen3-VL sees the VGGT image, as the released sample builder and agent give it
    assert config.data.qwen_source == "vggt"
    # ... and trains the mergers the released training script unfreezes: visual.merger alone
    assert config.model.train_visual_merger and not config.model.train_deepstack_mergers


def test_the_8b_recipes_differ_from_the_4b_ones_only_in_backbone():
    four = load_run_config(CONFIGS / "futurenav-4b-full.yaml")
    eight = load_run_config(CONFIGS / "futurenav-8b-full.yaml")
    assert eight.model.path.endswith("Qwen3-VL-8B-Instruct")
    # float32 master weights, gradients and moments fit an 80 GB card only sharded, at either size
    assert eight.distributed.strategy == four.distributed.strategy == "fsdp"
    eight.model.path = four.model.path
    assert eight == four
    assert len(four.data.datasets) == 5 and four.data.datasets[:2] == ["datasets/r2r-ce", "datasets/rxr-ce"]


@pytest.mark.parametrize(("name", "extra"), [("ablation-policy-only.yaml", None), ("ablation-inverse.yaml", "inverse"),
                                             ("ablation-forward.yaml", "forward"), ("ablation-gen.yaml", "gen")])
def test_ablation_rows_enable_exactly_their_objectives(name, extra):
    config = load_run_config(CONFIGS / name)
    enabled = {o for o in ("policy", "forward", "inverse", "gen") if config.objectives.enabled(o)}
    assert enabled == {"policy"} | ({extra} if extra else set())
    full = load_run_config(CONFIGS / "futurenav-4b-0k.yaml")
    config.objectives = full.objectives
    assert config == full, "nothing else differs from the all-four recipe"


def test_a_base_chain_keeps_each_values_origin(tmp_path):
    tiny = "model: {kind: tiny}\ndata: {datasets: [d], tokenizer: tiny}\n"
    (tmp_path / "root.yaml").write_text(tiny + "optim: {lr: 1.0e-4, weight_decay: -1.0}\nschedule: {total_steps: 10}\n")
    (tmp_path / "child.yaml").write_text("base: root.yaml\noptim: {lr: 3.0e-4}\n")
    with pytest.raises(ConfigError, match=r"root\.yaml: optim\.weight_decay"):
        load_run_config(tmp_path / "child.yaml")
    (tmp_path / "root.yaml").write_text(tiny + "optim: {lr: 1.0e-4}\nschedule: {total_steps: 10}\n")
    config = load_run_config(tmp_path / "child.yaml", ["schedule.warmup_steps=2"])
    assert (config.optim.lr, config.schedule.total_steps, config.schedule.warmup_steps) == (3e-4, 10, 2)


def test_base_loops_and_missing_bases_are_refused(tmp_path):
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(ConfigError, match="loop"):
        load_run_config(tmp_path / "a.yaml")
    (tmp_path / "c.yaml").write_text("base: nowhere.yaml\n")
    with pytest.raises(ConfigError, match="nowhere.yaml: no such config file"):
        load_run_config(tmp_path / "c.yaml")
    (tmp_path / "d.yaml").write_text("base: [x]\n")
    with pytest.raises(ConfigError, match="base: expected the path of a recipe"):
        load_run_config(tmp_path / "d.yaml")


def test_a_template_showing_the_step_is_refused_with_the_stored_human_turns(tmp_path):
    recipe = tmp_path / "step.yaml"
    recipe.write_text("model: {kind: tiny}\ndata: {datasets: [d], tokenizer: tiny, user_template: 'Step {step}: "
                      "{instruction}'}\nschedule: {total_steps: 10}\n")
    assert load_run_config(recipe).data.user_template == "Step {step}: {instruction}"
    with pytest.raises(ConfigError, match=r"data\.user_template.*shows \{step\}, but with data\.use_human_text"):
        load_run_config(recipe, ["data.use_human_text=true"])
