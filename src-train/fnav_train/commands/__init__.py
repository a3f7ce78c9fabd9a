"""The ``fnav-train`` subcommands, one module each (:mod:`fnav_train.cli` lists them): what a
command parses and prints; the work is the other wings'.

- :mod:`.train`: ``train`` and ``resume``; :mod:`.dagger`: ``dagger``;
- :mod:`.evaluate`: ``eval`` (open loop over a dataset, or the closed loop in the built-in world);
- :mod:`.export`: ``export``; :mod:`.serve`: ``serve``; :mod:`.plot`: ``plot``; :mod:`.report`: ``report``;
- :mod:`.plan`: ``plan``; :mod:`.tokenizer`: ``tokenizer``; :mod:`.spatial_weights`:
  ``spatial-weights``;
- :mod:`.common`: what they share (the program's name, argument types, shared arguments)."""
