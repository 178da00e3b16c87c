"""LeRobotDataset v3.0 (LeRobot 0.4's format): export a pih demonstration file, import one back.

Modules, in the order data flows through them:

- :mod:`pih.data.lerobot.layout`: the folder's paths, feature names and the pih -> LeRobot key map.
- :mod:`pih.data.lerobot.stats`: ``stats.json`` statistics (min, max, mean, std, count, q01..q99).
- :mod:`pih.data.lerobot.video`: the wrist frames as lossless MP4 (PyAV), read back by timestamp.
- :mod:`pih.data.lerobot.writer`: ``export_lerobot`` (``pih export-dataset --format lerobot``).
- :mod:`pih.data.lerobot.reader`: ``open_lerobot``, ``read_episodes``, ``import_lerobot``
  (``pih import-dataset --format lerobot``).

Importing this package does nothing; import the module you need.
"""
