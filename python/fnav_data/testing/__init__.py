"""Test and benchmark scaffolding of the data package. No product module imports it
(tests/test_layout.py holds that).

- :mod:`.lerobot`: ``write_lerobot``, InternData-N1 VLN-CE roots in the LeRobot v2.1 layout;
- :mod:`.write_inputs`: synthetic inputs of any kind and size from the command line
  (``python -m fnav_data.testing.write_inputs``)."""
