"""A built-in navigation world: procedural houses, VLN-CE's action model, expert episodes written
in the real VLN-CE and StreamVLN layouts (``fnav-data synth-world``), and the closed-loop
environment over them (:class:`WorldEnvironment`).

Modules: :mod:`.layout` (floor plans), :mod:`.render` (ray-cast frames), :mod:`.navigation`
(actions, collisions, geodesic distance, the expert), :mod:`.instructions` (route
descriptions), :mod:`.generate` (the writer), :mod:`.env` (the environment), :mod:`.topdown`
(maps). numpy and Pillow only.
"""

from .env import WorldEnvironment, WorldEpisode, WorldError, load_world
from .generate import WorldOptions, synth_world, world_sources

__all__ = ["WorldEnvironment", "WorldEpisode", "WorldError", "WorldOptions", "load_world", "synth_world",
           "world_sources"]
