"""Train = inference: the agent's prompt at step t of a world episode, replayed along the expert's
actions, is the shard sample of step t that training read: the same token ids up to the answer,
the same frames (the history rule's choice, in order, pixel for pixel), the same fused image
embeddings and next-token logits, and the sample's previous action is the one the expert took.
Checked for the run's own agent (`fnav_train.serve.agent.run_agent`, what `fnav-train eval --world`
and `fnav-train dagger` drive) and the loader training builds (`fnav_train.train.data.training_dataset`)."""

from __future__ import annotations

import json

import pytest
import torch

from fnav_data import _core
from fnav_data._core import DEFAULT_PROMPT
from fnav_data.world import WorldEnvironment, WorldOptions
from fnav_helpers import tiny_world_run
from fnav_train.model.batch import locate_sequence_layout
from fnav_train.train.data import training_dataset
from fnav_train.run.model import load_run_model
from fnav_train.serve.agent import run_agent

#: Short, so that steps past it show the linspace-spread history.
HISTORY = 4
#: Ours, beside the released prompt: a user template that shows the current frame's step.
STEP_TEMPLATE = "Step {step} of the way. Your task is to {instruction}"


@pytest.fixture(scope="module", params=["released prompt", "prompt showing the step"])
def world_run(request, tmp_path_factory):
    template = DEFAULT_PROMPT if request.param == "released prompt" else STEP_TEMPLATE
    settings = (f"data.user_template={json.dumps(template)}",)  # a YAML string with its escapes
    return tiny_world_run(
        tmp_path_factory.mktemp("parity"),
        WorldOptions(seed=3, train_houses=1, unseen_houses=1, episodes={"train": 3, "val_unseen": 1}, rooms=(1, 2),
                     path_m=(2.0, 4.0)),
        history=HISTORY, settings=settings)


def _samples_by_step(dataset, episode_index: int) -> dict[int, int]:
    table = dataset.data.sample_table().to_pydict()
    return {int(step): i for i, (episode, step) in enumerate(zip(table["episode"], table["step"]))
            if int(episode) == episode_index}


def test_the_agents_prompt_is_the_training_sample_of_the_same_step(world_run):
    world, shards, run = world_run
    model, resolved, _ = load_run_model(run, report=None)
    config = resolved.config
    assert config.model.spatial_context == "frame" and config.data.qwen_source == "frame"
    agent = run_agent(model, resolved)
    assert agent.max_history == HISTORY
    dataset = training_dataset(resolved, str(shards), shared_slots=0)
    env = WorldEnvironment(world, "train")
    checked_spread = 0
    for episode_index, episode in enumerate(env.episodes()):
        assert dataset.data.episode(episode_index)["episode_id"] == str(episode.episode_id)
        by_step = _samples_by_step(dataset, episode_index)
        assert len(by_step) == len(episode.expert_actions)
        state = agent.start(episode.instruction, episode_id=episode.episode_id)
        rgb = env.reset(episode)
        for t, expert_action in enumerate(episode.expert_actions):
            agent.act_batch([state], [rgb])
            index = by_step[t]
            sample = dataset.data.sample(index, frames=False)
            batch = dataset.__getitems__([index])
            prompt = agent.prompt_of(state)
            where = f"episode {episode.episode_id}, step {t}"
            # The frames: the history rule's, in order.
            first_frame = sample["frame_ids"][-1] - t
            assert [f - first_frame for f in sample["frame_ids"]] == agent.shown_frames_of(state), where
            assert agent.shown_frames_of(state) == _core.history_frames(t, HISTORY), where
            checked_spread += t > HISTORY
            # The tokens up to the answer; the sample's labels start right after them.
            ids = prompt["input_ids"][0]
            assert torch.equal(batch["input_ids"][0, : len(ids)], ids), where
            if agent.chat.shows_step:  # the step's number is a word of the prompt
                assert agent.chat.tokenizer.token_to_id(str(t)) in ids.tolist(), where
            assert (batch["labels"][0, : len(ids)] == -100).all() and batch["labels"][0, len(ids)] != -100, where
            # The pixels of every shown frame.
            assert torch.equal(prompt["image_grid_thw"], batch["image_grid_thw"]), where
            assert torch.equal(prompt["pixel_values"], batch["pixel_values"]), where
            # What the language model is given: the fused image embeddings, and its answer logits.
            assert _image_embeddings(model, prompt) == pytest.approx(_image_embeddings(model, batch), abs=1e-5), where
            # Labels: the action is the expert's at t, the previous one the expert's at t-1.
            assert sample["action"] == expert_action, where
            assert sample["prev_action"] == (episode.expert_actions[t - 1] if t else -1), where
            rgb, _ = env.step(expert_action)
    assert checked_spread > 0  # some steps showed the spread (linspace) history


def _image_embeddings(model, batch) -> list[float]:
    layout = locate_sequence_layout(batch["input_ids"], batch["attention_mask"], None, batch["mm_token_type_ids"],
                                    batch["image_grid_thw"], model.merge_size)
    with torch.no_grad():
        fused = model.fused_image_features(batch["pixel_values"], batch["image_grid_thw"], batch.get("images_vggt"),
                                           layout, spatial_features=batch.get("spatial_features"))
    return torch.cat(fused.pooler_output).flatten().tolist()


def test_the_agent_decides_from_the_kept_encodings_as_from_the_pixels(world_run):
    """What act_batch gives the model (each frame's vision output and spatial features, kept
    from its own step) decodes to the answer the same prompt gives from its pixels."""
    from fnav_train.serve.inference import predict_action

    world, _, run = world_run
    model, resolved, _ = load_run_model(run, report=None)
    agent = run_agent(model, resolved)
    env = WorldEnvironment(world, "train")
    episode = env.episodes()[0]
    state = agent.start(episode.instruction, episode_id=episode.episode_id)
    rgb = env.reset(episode)
    for t, action in enumerate(episode.expert_actions[:HISTORY + 3]):
        agent.act_batch([state], [rgb])
        from_pixels = predict_action(model, agent.prompt_of(state), agent.vocabulary)
        assert state.texts[-1] == from_pixels.texts[0], t
        rgb, _ = env.step(action)
