# FutureNav-4B, the "0K" setting: R2R-CE + RxR-CE expert trajectories only (~2.43M samples:
# 631K + 1.80M), the four objectives.
#
#   fnav-train train --config src-train/configs/futurenav-4b-0k.yaml --out runs/fn4b-0k
#   torchrun --nnodes 8 --nproc-per-node 8 -m fnav_train.cli train --config ... --out ...
#
# Where each value comes from (FN = linglingxiansen/FutureNav @ ef4cb43, src/qwen_vl/train/
# argument.py: the released code has no training script, only these defaults; JV = MIV-XJTU/
# JanusVLN @ e35df4a, scripts/train.sh, the released recipe FutureNav's training code derives
# from; "chosen" = ours, where neither says):
#   model.path                 FN: default "Qwen/Qwen3-VL-4B-Instruct" (here: a local copy)
#   fusion_alpha 0.2           FN: lam default 0.2
#   merger_hidden_dim 4096     FN: vggt_merger_hidden_dim default 4096
#   reference_frame last       FN: reference_frame default "last" (JV's scripts pass first; the
#                              released checkpoints' config.json would say: not found)
#   fusion_mode released       chosen: the released model's fusion, to reproduce the paper
#   train_visual_merger true   the paper ("the language model, multimodal merger, and four
#                              world-action heads"); JV: --tune_mm_mlp True
#   train_deepstack_mergers false  FN: train_qwen.py's set_model (tune_mm_mlp) unfreezes visual.merger
#                              alone, not Qwen3-VL's deepstack mergers (fnav's default trains them too;
#                              tests/train/test_released_model.py)
#   objective weights 0.1      FN: forward/inverse/gen_loss_weight default 0.1 (a mean over 2048
#                              dims, as here: see fnav_train.model.config.ObjectiveConfig)
#   optim.lr 2e-5              JV: --learning_rate 2e-5 (language model; heads get it too in JV)
#   groups.merger.lr 1e-5      JV: --mm_projector_lr 1e-5 (every "merger" parameter: Qwen's and
#                              the VGGT merger). Note: FN's train entry never imports the
#                              trainer patch that applies it, so as released every group ran at 2e-5
#   weight_decay 0.01          JV: --weight_decay 0.01
#   grad_clip 1.0              JV sets none: the HF default 1.0 applies
#   cosine, warmup 3%          JV: --lr_scheduler_type cosine --warmup_ratio 0.03
#   batch 1 x accumulation 8   JV: --per_device_train_batch_size 1 --gradient_accumulation_steps 8;
#                              on 64 GPUs (JanusVLN issue #3: "64 H20 GPUs") a global batch of 512.
#                              With fewer GPUs raise train.grad_accumulation to keep 512.
#   total_steps 4747           1 epoch (JV: --num_train_epochs 1) of 2.43M / 512 (derived)
#   bf16, activation ckpt      JV: --bf16 --gradient_checkpointing
#   dtype float32, bf16        FN: train_qwen.py loads the model in bf16 and trains it under DeepSpeed
#                              ZeRO-2 with bf16 (scripts/zero2.json), whose optimizer keeps float32
#                              master weights and moments and computes in bf16: here float32 weights
#                              (model.dtype) with bf16 compute (train.precision; FSDP's mixed-precision
#                              policy). bf16 weights lose AdamW's updates at lr 2e-5 (bf16's spacing
#                              near 0.02 is 1.2e-4; tests/train/test_precision.py)
#   max/min pixels             JV and FN: 576*28*28 / 16*28*28
#   max_history 8              FN eval --num-history 8; JV create_data max_history_images = 8
#   qwen_source vggt           FN: the sample builder (data_qwen*.py) and the agent (eval/agent.py)
#                              both give Qwen3-VL the 644-wide VGGT image cropped to the patch grid,
#                              not the frame (fnav's library default `frame`: up to 13 levels apart
#                              at 640x480; tests/train/test_released_samples.py)
#   seed 42                    JV: --seed 42
#   checkpoint every 1000      JV: --save_steps 1000 (keep 3: chosen; JV keeps 1)
#   logging every 10           JV: --logging_steps 10
#   strategy fsdp              chosen (JV: DeepSpeed ZeRO-3): with float32 master weights, gradients
#                              and moments (16 bytes a trained parameter) DDP does not fit an 80 GB
#                              card; FSDP2 shards them (`fnav-train plan --gpus 8`: 17.8 GiB a rank)
#
# Expected result: the paper's Table 1 row "FutureNav-4B†" (R2R-CE and RxR-CE val-unseen NE, OS,
# SR, SPL, nDTW). The numbers are published only as an image (FN static/images/table_1_v3.png) and
# were not available to us; compare against the paper's table.
model:
  kind: qwen3vl
  path: /models/Qwen3-VL-4B-Instruct
  spatial_weights: /models/VGGT-1B/model.safetensors
  dtype: float32
  fusion_alpha: 0.2
  fusion_mode: released
  reference_frame: last
  target_norm: none
  train_visual_merger: true
  train_deepstack_mergers: false
  merger_hidden_dim: 4096
objectives:
  policy: true
  forward: true
  inverse: true
  gen: true
  policy_weight: 1.0
  forward_weight: 0.1
  inverse_weight: 0.1
  gen_weight: 0.1
data:
  # Built with `fnav-data build-shards` and `fnav-data encode-features --encoder vggt --name vggt`.
  datasets: [datasets/r2r-ce, datasets/rxr-ce]
  features: vggt
  batch_size: 1
  num_workers: 8
  seed: 42
  max_history: 8
  min_pixels: 12544      # 16 * 28 * 28
  max_pixels: 451584     # 576 * 28 * 28
  pixel_dtype: bfloat16
  qwen_source: vggt
optim:
  lr: 2.0e-5
  weight_decay: 0.01
  grad_clip: 1.0
  groups:
    language_model: {lr: 2.0e-5}
    merger: {lr: 1.0e-5}
    heads: {lr: 2.0e-5}
schedule:
  kind: cosine
  total_steps: 4747
  warmup_steps: 142      # 3% of total_steps
train:
  grad_accumulation: 8
  precision: bf16
  activation_checkpointing: true
  seed: 42
distributed:
  strategy: fsdp
logging:
  every: 10
checkpoint:
  every: 1000
  keep_last: 3
