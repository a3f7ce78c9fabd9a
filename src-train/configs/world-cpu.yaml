# The built-in world on CPU (scripts/demo.sh): a tiny FutureNav with all four objectives, trained
# from scratch on `fnav-data synth-world` episodes in about 14 minutes on 2 cores. Values here are
# ours (chosen by measurement for that budget, issue 25's notes), not the paper's. Point it at the world's train shards with a
# 64-d feature cache named `targets`:
#
#   fnav-train train --config src-train/configs/world-cpu.yaml --out runs/world \
#       --set 'data.datasets=[datasets/world-train]'
base: smoke-cpu.yaml
model:
  # Ours: a 64-wide vision tower (32 was the tiny default) doubled the held-out success at 1300
  # steps (SR 0.23 against 0.10) at the same speed; 128 cost 25% of the speed and gained nothing.
  tiny: {hidden_size: 96, layers: 2, vision_depth: 1, vision_hidden_size: 64}
  # Ours: the paper freezes a pretrained tower; this one starts random, and frozen it would stay
  # a fixed random projection of the pixels (issue 12's note: the inverse head then learns left
  # from right far more slowly).
  train_vision_tower: true
  # Ours: each frame's spatial features from the frame alone, in training and in the agent, so the
  # agent's inputs are the ones training saw (streamed, they would see the shown frames in training
  # and the whole episode in the agent). The random tiny encoder learned no use for context anyway.
  spatial_context: frame
objectives:
  # Ours: STOP is one label in ~36 and decides success; unweighted, the policy never stops (recall
  # STOP 0/9 in issue 25). Weights of STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT. STOP at 8 / 12 / 16
  # on the tuning split (seed 0): SR 45 / 44 / 32; 8 and 12 tie (paired CI -8 to +10), 12 stays
  # (bench/results/world_tuning/stops-short-2026-12-25.md).
  policy_class_weights: [12.0, 1.0, 1.5, 1.5]
data:
  # History: the shards' own (demo.sh builds them at the released 8). At 12 the agent counts its
  # first turns in place as the expert does (at 8 it stops counting at the 9th action), but SR on
  # val_tune was 42 against 44 at 44% more time a step
  # (bench/results/world_tuning/failures-history-length-2026-12-25.md).
  # Ours: the prompt shows the current frame's step ({step}). From the 9th action the released rule
  # spreads the 8 history frames over the episode, and the frames alone no longer say how far it
  # has come: without the step most failures stopped short (31 of 56 on val_tune, a median 0.20 of
  # the route; 13 of 55 with it). val_tune SR, 200 episodes, seeds 0 / 1: 43.5 / 19.5 without,
  # 49.5 / 46.0 with (paired +6, CI -2 to +14; +26.5, CI +18.5 to +34.5)
  # (bench/results/world_tuning/step-prompt-2026-12-25.md). Serve its export as it is: the export
  # keeps this prompt.
  user_template: "These images are your historical observations and your current observation, at step {step}.\n Your task is to {instruction} \n You should take one of the following actions:\n MOVE_FORWARD\n TURN_LEFT\n TURN_RIGHT\n STOP."
  # Ours: no system turn. The released one is ~55 tokens of constant text (a third of a world
  # sample's ~175) that a model trained from scratch has no use for; without it a step is ~15%
  # faster. Eval, the agent and the export read it from the run's config.
  system_prompt: null
  # Ours: 32 samples a step run at ~95 samples/s against ~80 at 8 (the step's fixed costs shared).
  batch_size: 32
  # 0 on 2 cores: a worker process takes a core from the step's two threads (0.32-0.35 s a step
  # against 0.36-0.39 with one worker on the world's history-16 shards); more cores, more workers.
  num_workers: 0
optim:
  # Ours: the best of 0.5, 1 and 2 times these rates on the tuning split (val_tune SR 39 / 44 / 37,
  # seed 0; bench/results/world_tuning/demo-recipe-lr-2026-12-25.md).
  lr: 2.0e-3
  groups:
    heads: {lr: 3.0e-3}
schedule:
  kind: cosine
  total_steps: 2800
  warmup_steps: 50
train:
  grad_accumulation: 1
logging:
  every: 50
checkpoint:
  every: 700
  keep_last: 1
# The learning curve: closed loop on the first 24 episodes of the tuning split (held-out houses of
# its own, neither the training houses nor val_unseen's, which is only reported) every 700 steps
# (set eval.world to the world; demo.sh does). About 15 s each on 2 cores.
eval:
  split: val_tune
  episodes: 24
  every: 700
