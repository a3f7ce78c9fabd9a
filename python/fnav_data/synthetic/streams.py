"""The keys of the synthetic content's random streams (``conventions.derived_rng(seed, KEY, ...)``),
one per kind of content and all in one place, so that adding a stream never shifts another."""

EPISODE = 1  # an episode's length, actions, start, instruction
FRAME = 2  # a frame rendered on its own
POOL = 3  # the pool of distinct frames large runs draw from
SCENES = 4  # the scan names
SHUFFLE = 5  # the order of shuffled chat records
VOCAB = 6  # reserved (R2R's vocabulary is built from the word lists, drawing nothing)
