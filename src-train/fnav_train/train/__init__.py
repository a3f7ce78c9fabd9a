"""Training: the loop and what it is made of.

- :mod:`.loop`: ``train`` (the optimizer steps, checkpoints, exact resume, the closed loop while
  training);
- :mod:`.distributed`: joining a ``torchrun`` job, DDP or FSDP;
- :mod:`.data`: the run's datasets as one index space, this rank's micro-batches and their
  position;
- :mod:`.optim`: AdamW's parameter groups and the schedule;
- :mod:`.logger`, :mod:`.rng`, :mod:`.mfu`: the run's log, random state and FLOPs utilisation;
- :mod:`.dagger`: DAgger rounds in the built-in world on top of a run;
- :mod:`.learning_world`: the built-in world prepared for training (tests, benchmarks).

Imports the model, run, serve and evaluate wings."""
