"""Acting: the released-style agent, the robot server and the Habitat VLN-CE agent.

- :mod:`.inference`: policy-only inference (``predict_action``: greedy decoding or action
  scoring);
- :mod:`.agent`: ``FutureNavAgent``, an agent that behaves like the released FutureNav agent, for
  one episode or many at once, and ``run_agent`` (the agent of a run's model);
- :mod:`.server`: ``fnav-train serve``, an exported model to robots over HTTP, one agent per
  episode (``RobotServer``, ``make_app``);
- :mod:`.memory`: the server process's resident bytes and C heap, as ``GET /health`` reports them;
- :mod:`.habitat`: the agent as a Habitat VLN-CE agent (``HabitatAgent`` in process,
  ``RemoteHabitatAgent`` through ``fnav-train serve`` from the release's Python 3.9), and the
  release's evaluation loop (``evaluate_vlnce``; ``python -m fnav_train.serve.habitat``).

Imports the model and run wings."""
