"""The FutureNav model: Qwen3-VL with fused spatial features and the world-action heads.

- :mod:`.futurenav`: ``FutureNavModel`` (the policy and its four objectives), ``FutureNavOutput``;
- :mod:`.config`: ``FutureNavConfig``, ``ObjectiveConfig`` (the model's own settings);
- :mod:`.heads`, :mod:`.objectives`, :mod:`.targets`: the world-action heads, their losses and the
  normalisation of their spatial-feature targets;
- :mod:`.positions`, :mod:`.batch`, :mod:`.vision_tower`: multimodal position ids, the batch
  contract with the data loader, the vision tower's attention;
- :mod:`.spatial`: the spatial encoder (the VGGT aggregator);
- :mod:`.weights`: state dicts read from local files and loaded with a report;
- :mod:`.parameters`: the parameter groups (each its own lr and weight decay in training);
- :mod:`.export`: a model as a released-style FutureNav checkpoint directory, and back;
- :mod:`.tiny`, :mod:`.word_tokenizer`, :mod:`.presets`: tiny random configs and their word-level
  tokenizers (tests, the built-in world), published Qwen3-VL sizes (benchmarks).

Imports nothing of the other wings."""
