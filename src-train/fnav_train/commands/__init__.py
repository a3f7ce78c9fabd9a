"""The ``fnav-train`` subcommands, one module each (:mod:`fnav_train.cli` lists them): what a
command parses and prints; the work is the other wings'."""
