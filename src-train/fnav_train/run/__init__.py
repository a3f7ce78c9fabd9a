"""A training run: its config, resolved once, its directory, its model and its checkpoints.

- :mod:`.schema`: ``RunConfig``, the typed tree of the run configuration with its defaults, and
  the checks types cannot make (``check_run_config``, ``ConfigError``);
- :mod:`.loading`: the tree read from YAML recipes (``base:`` chains) and ``--set`` overrides,
  errors naming where a value came from, and saved as ``RUN/config.yaml``;
- :mod:`.paths`: what the config points to on disk, checked before any work;
- :mod:`.facts`: what the config decides beyond its fields (the spatial encoder, the pixel
  options, the prompts' history length, the model's config), each in one function;
- :mod:`.resolved`: ``ResolvedRun``, the config with those facts and the run's tokenizer,
  made once (``start_run`` for training, ``resolve_run``) and handed to every part;
- :mod:`.directory`: the run directory started (or resumed, or continued by a torchrun restart)
  and its config read back;
- :mod:`.tokenizer`: the run's tokenizer (which file, written for ``tiny``, checked against the
  instructions, opened with the run's prompt);
- :mod:`.model`: the run's model, built from the resolved run for training and rebuilt from a
  checkpoint for inference (``build_model``, ``load_run_model``, ``RunError``);
- :mod:`.checkpoints`: the checkpoints of a run, written with ``torch.distributed.checkpoint``
  (``CheckpointManager``, ``CheckpointError``), and a checkpoint's model weights loaded alone;
- :mod:`.plan`: ``fnav-train plan``, a recipe's memory and FLOPs per rank before any GPU time.

Imports the model wing only."""
