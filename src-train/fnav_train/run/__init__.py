"""A training run's directory: its config, its model and its checkpoints.

- :mod:`.config`: ``RunConfig``, the typed run configuration loaded from YAML and validated up
  front (``ConfigError``);
- :mod:`.model`: the run's model, built from its config for training and rebuilt from a
  checkpoint for inference (``build_model``, ``load_run_model``, ``RunError``);
- :mod:`.tokenizer`: the run's tokenizer (written for ``tiny``, checked against the
  instructions, opened with the run's prompt);
- :mod:`.checkpoints`: the checkpoints of a run, written with ``torch.distributed.checkpoint``
  (``CheckpointManager``, ``CheckpointError``), and a checkpoint's model weights loaded alone;
- :mod:`.plan`: ``fnav-train plan``, a recipe's memory and FLOPs per rank before any GPU time.

Imports the model wing only."""
