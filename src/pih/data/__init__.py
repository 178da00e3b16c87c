"""Demonstration data: expert episodes, the robomimic-layout HDF5 file, splits (and features).

Modules, in the order data flows through them:

- :mod:`pih.data.schema`: the :class:`~pih.data.schema.Episode` value and the file's names and version.
- :mod:`pih.data.episodes`: one expert rollout -> :class:`~pih.data.schema.Episode`; per-episode seeds.
- :mod:`pih.data.shards`: crash-safe per-episode files written while collecting, and their manifest.
- :mod:`pih.data.workers`: the (spawned) worker processes that run episodes and write shards.
- :mod:`pih.data.hdf5`: the HDF5 writer, the validating reader and the content hash.
- :mod:`pih.data.splits`: the deterministic 60/20/20 split of successful demos.
- :mod:`pih.data.demos`: ``collect`` (``pih collect``) and the public API in one place.
- :mod:`pih.data.noise`: DART noise injection into the executed actions of a collection.
- :mod:`pih.data.features`: the cached image features of a file (and of shifted copies, :mod:`pih.data.augment`).
- :mod:`pih.data.lerobot`: the demonstration file as a LeRobotDataset v3.0 and back
  (``pih export-dataset`` / ``pih import-dataset``).

Importing this package does nothing; import the module you need.
"""
