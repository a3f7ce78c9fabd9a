# A few steps of a tiny random FutureNav on CPU: checks a dataset, the loader and the loop end to
# end in seconds. Not a model of anything. Point it at a dataset (fnav-data build-shards, with a
# 64-d feature cache for the tiny spatial encoder, e.g. `fnav-data encode-features DIR --encoder
# random-projection --option dim=64 --name targets`; or --set data.features=null to train
# without targets):
#
#   fnav-train train --config src-train/configs/smoke-cpu.yaml --out runs/smoke \
#       --set 'data.datasets=[datasets/mini]'
model:
  kind: tiny
  merger_hidden_dim: 64
  tiny: {hidden_size: 64, layers: 2, vision_depth: 1}
objectives:
  policy: true
  forward: true
  inverse: true
  gen: true
data:
  datasets: []            # set with --set 'data.datasets=[DIR]'
  features: targets
  tokenizer: tiny         # a word vocabulary of the datasets, made at the start (RUN/tokenizer.json)
  batch_size: 1
  num_workers: 1
  seed: 0
  min_pixels: 4096        # 64x64 Qwen frames: 4 merged tokens per image
  max_pixels: 4096
  vggt_width: 56          # the tiny spatial encoder's input width
  missing_targets: mask
optim:
  lr: 1.0e-3
  weight_decay: 0.01
  grad_clip: 1.0
  groups:
    heads: {lr: 3.0e-3}
schedule:
  kind: cosine
  total_steps: 6
  warmup_steps: 2
train:
  device: cpu
  grad_accumulation: 2
  precision: fp32
distributed:
  strategy: ddp
logging:
  every: 1
  tensorboard: true
checkpoint:
  every: 3
  keep_last: 2
