"""The built-in sample sources of ``fnav-data make-sample``: one source of each of three layouts."""

from __future__ import annotations

import os

from fnav_data.conventions import source_spec
from fnav_data.synthetic.chat import write_chat
from fnav_data.synthetic.streamvln import write_streamvln
from fnav_data.synthetic.vlnce import write_vlnce


def write_sample(root) -> list[str]:
    """The built-in demo dataset (20 episodes, 320x240 frames) under ``root``; returns the
    ``--source`` specs for ``fnav-data build-shards``."""
    root = os.fspath(root)
    small = (320, 240)
    v = write_vlnce(os.path.join(root, "r2r"), n_episodes=8, split="val_seen", frames="steps",
                    size=small, seed=0, episode_len=(6, 16))
    s = write_streamvln(os.path.join(root, "streamvln"), n_videos=4, instructions_per_video=2,
                        numbering_start=1, size=small, seed=1, episode_len=(6, 16), dataset="ScaleVLN")
    c = write_chat(os.path.join(root, "chat"), n_episodes=4, jsonl=True, id_style="numbered",
                   size=small, seed=2, episode_len=(6, 16))
    return [
        source_spec("vlnce", v.episodes_path, gt=v.gt_path, frames=v.frames_root, name="r2r"),
        source_spec("streamvln", s.dataset_root, name="scalevln"),
        source_spec("chat", c.path, name="chat"),
    ]
