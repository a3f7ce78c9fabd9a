"""Acting: the released-style agent and the robot server.

- :mod:`.inference`: policy-only inference (``predict_action``: greedy decoding or action
  scoring);
- :mod:`.agent`: ``FutureNavAgent``, an agent that behaves like the released FutureNav agent, for
  one episode or many at once, and ``run_agent`` (the agent of a run's model);
- :mod:`.server`: ``fnav-train serve``, an exported model to robots over HTTP, one agent per
  episode (``RobotServer``, ``make_app``).

Imports the model and run wings."""
