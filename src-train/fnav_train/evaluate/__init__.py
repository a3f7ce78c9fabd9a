"""Evaluation: VLN-CE metrics, open loop over held-out shards, closed loop in an environment.

- :mod:`.metrics`: VLN-CE episode metrics from recorded trajectories (``compute_episode_metrics``,
  ``aggregate_metrics``, bootstrap intervals);
- :mod:`.open_loop`: policy and inverse-dynamics accuracy and world-model error over loader
  batches (``evaluate_open_loop``);
- :mod:`.closed_loop`: an agent driven through an environment, episodes side by side, results kept
  per episode (``evaluate_closed_loop``, ``run_episodes``);
- :mod:`.baselines`, :mod:`.world`: the reference agents, and the closed loop in the built-in
  world against them (``evaluate_in_world``).

Imports the model wing only (an agent is anything with ``reset`` and ``act``)."""
