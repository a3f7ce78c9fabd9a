"""A training run's directory: its config, its model and its checkpoints.

- :mod:`.config`: ``RunConfig``, the typed run configuration loaded from YAML and validated up
  front (``ConfigError``);
- :mod:`.model`: the run's model and tokenizer, built from its config for training and rebuilt
  from a checkpoint for inference (``build_model``, ``load_run_model``, ``RunError``);
- :mod:`.checkpoints`: the checkpoints of a run, written with ``torch.distributed.checkpoint``
  (``CheckpointManager``, ``CheckpointError``).

Imports the model wing only."""
