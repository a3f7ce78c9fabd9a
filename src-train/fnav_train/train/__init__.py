"""Training: the loop and what it is made of.

- :mod:`.loop`: ``train``, the recipe of a run (each part below, in order), the optimizer steps,
  the checkpoints and exact resume;
- :mod:`.distributed`: joining a ``torchrun`` job (and its restarts), the ranks' agreement to stop
  (SIGTERM, SIGINT), and a rank that is gone;
- :mod:`.parallel`: the model made ready for the job (checkpointing, compile, DDP or FSDP);
- :mod:`.data`: the run's datasets as one index space (with the resolved run's tokenizer and
  pixel settings), this rank's micro-batches through the data package's DataLoader, and their
  position;
- :mod:`.optim`: AdamW over the model's parameter groups, and the schedule;
- :mod:`.state`: what a checkpoint holds (model, optimizer, schedule, progress, RNG states);
- :mod:`.step`: one optimizer step (gradient accumulation, clipping);
- :mod:`.logger`: the run's log, throughput and FLOPs utilisation; :mod:`.rng`: random state;
- :mod:`.during_training`: the closed loop in the built-in world while training (``eval.world``);
- :mod:`.dagger`: DAgger rounds in the built-in world on top of a run.

Imports the model, run, serve and evaluate wings."""
