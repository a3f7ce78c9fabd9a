"""What a run shows a reader: its log drawn, and the run report, a page to open in a browser.

- :mod:`.curves`: a run's ``log.jsonl`` read once and drawn (losses, learning rates, the
  closed-loop learning curve): ``fnav-train plot``'s picture, and the report's;
- :mod:`.evaluations`: the closed-loop evaluations a run holds, each agent's summary and
  per-episode records, and their table as ``table.md`` has it (``ReportError``);
- :mod:`.replay`: an episode record replayed in the built-in world: the frames the agent saw,
  its top-down map;
- :mod:`.run_page`: the report page of one or several runs (``fnav-train report``), written with
  :mod:`fnav_data.pages.writer`.

Imports the evaluate, run and model wings."""
