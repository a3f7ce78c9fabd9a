# The built-in world on CPU (scripts/demo.sh): a tiny FutureNav with all four objectives, trained
# from scratch on `fnav-data synth-world` episodes in a few minutes on 2 cores. Values here are
# ours (chosen for that budget), not the paper's. Point it at the world's train shards with a
# 64-d feature cache named `targets`:
#
#   fnav-train train --config src-train/configs/world-cpu.yaml --out runs/world \
#       --set 'data.datasets=[datasets/world-train]'
base: smoke-cpu.yaml
model:
  tiny: {hidden_size: 96, layers: 2, vision_depth: 1}
  # Ours: the paper freezes a pretrained tower; this one starts random, and frozen it would stay
  # a fixed random projection of the pixels (issue 12's note: the inverse head then learns left
  # from right far more slowly).
  train_vision_tower: true
  # Ours: each frame's spatial features from the frame alone, in training and in the agent, so the
  # agent's inputs are the ones training saw (streamed, they would see the shown frames in training
  # and the whole episode in the agent). The random tiny encoder learned no use for context anyway.
  spatial_context: frame
data:
  batch_size: 8
  # 0 on 2 cores: a worker process takes a core from the step's two threads (0.32-0.35 s a step
  # against 0.36-0.39 with one worker on the world's history-16 shards); more cores, more workers.
  num_workers: 0
optim:
  lr: 2.0e-3
  groups:
    heads: {lr: 3.0e-3}
schedule:
  kind: cosine
  total_steps: 300
  warmup_steps: 20
train:
  grad_accumulation: 1
logging:
  every: 10
checkpoint:
  every: 100
  keep_last: 1
