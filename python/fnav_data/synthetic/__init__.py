"""Synthetic VLN inputs in the real layouts the readers accept: ``fnav-data make-sample``'s
sample sources, and the datasets tests and benchmarks build (small, or large with a frame pool).

- :mod:`.vlnce`: ``write_vlnce``, a VLN-CE split (R2R with ``instruction_vocab``, or RxR),
  ground truth and frames in the ``step_NNNN_ACTION`` or the StreamVLN ``rgb/NNN`` layout;
- :mod:`.streamvln`: ``write_streamvln``, StreamVLN trajectory data;
- :mod:`.chat`: ``write_chat``, per-step chat training files (JanusVLN/FutureNav), JSON or JSONL;
- :mod:`.sample`: ``write_sample``, the built-in sample, one source of each (``make-sample``);
- :mod:`.episodes`: the content they share: actions, instructions, scans, prefix-stable episodes,
  ``history_indices``;
- :mod:`.frames`: ``make_frame``, real JPEG/PNG frames, and ``tag_image``, unique copies;
- :mod:`.streams`: the keys of their random streams.

The VLN-CE facts and file conventions the writers share with the built-in world are
:mod:`fnav_data.conventions`'. Every writer is deterministic: the same arguments and seed give
byte-identical files (no time stamps, gzip ``mtime=0``, a fixed key order). Each returns what it
wrote (a ``*Fixture``: paths, and each episode's actions and instructions) for a test or a
benchmark to check against. The LeRobot layout's fixture is test scaffolding:
:mod:`fnav_data.testing.lerobot`."""

from fnav_data.synthetic.chat import ChatFixture, write_chat
from fnav_data.synthetic.episodes import history_indices, make_actions
from fnav_data.synthetic.frames import make_frame, tag_image
from fnav_data.synthetic.sample import write_sample
from fnav_data.synthetic.streamvln import StreamVlnFixture, write_streamvln
from fnav_data.synthetic.vlnce import VlnceFixture, write_vlnce

__all__ = ["ChatFixture", "StreamVlnFixture", "VlnceFixture", "history_indices", "make_actions", "make_frame",
           "tag_image", "write_chat", "write_sample", "write_streamvln", "write_vlnce"]
