"""Pages to open in a browser, from the file system, with no network.

- :mod:`.writer`: a self-contained page and its parts (``Page``, ``card``, ``table``, ...): what
  ``fnav-data view`` and ``fnav-train report`` write with;
- :mod:`.dataset_page`: ``view_dataset``, a built dataset's episodes as the model sees them
  (``fnav-data view``)."""

from fnav_data.pages.dataset_page import view_dataset
from fnav_data.pages.writer import Page, card, controls, esc, facts, problem, table

__all__ = ["Page", "card", "controls", "esc", "facts", "problem", "table", "view_dataset"]
