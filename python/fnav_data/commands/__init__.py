"""The ``fnav-data`` subcommands, one module each (:mod:`fnav_data.cli` lists them): what a
command parses and prints; the work is the other folders'.

- :mod:`.build_shards`: ``build-shards``; :mod:`.merge`: ``merge``; :mod:`.inspect`: ``inspect``;
  :mod:`.verify`: ``verify``; :mod:`.export`: ``export``;
- :mod:`.encode_features`: ``encode-features``; :mod:`.feature_stats`: ``feature-stats``;
- :mod:`.tokenize`: ``tokenize``; :mod:`.view`: ``view``;
- :mod:`.synth_world`: ``synth-world``; :mod:`.make_sample`: ``make-sample``;
- :mod:`.common`: what they share (the program's name, progress bars, byte sizes);
- :mod:`.failures`: an error's message and hint, and the exit status of a stop (``main``'s)."""
