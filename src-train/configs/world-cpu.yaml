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
data:
  batch_size: 8
  num_workers: 1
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
