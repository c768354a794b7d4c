"""Demonstration datasets: the Zarr store, collection, windowed training samples (Sec. II-G; ``docs/datasets.md``).

Heavy imports (zarr, torch, gymnasium) happen in the submodules:
:mod:`~dsafe_agents.data.layout` (array names, dtypes, format version, errors),
:mod:`~dsafe_agents.data.store` (:func:`open_store`, :class:`DemoWriter`),
:mod:`~dsafe_agents.data.integrity` (per-episode checksums, checked on reading),
:mod:`~dsafe_agents.data.convert` (Zarr v2 / v3 copies, ``dsafe convert``),
:mod:`~dsafe_agents.data.rollout` (one episode with a driver),
:mod:`~dsafe_agents.data.collect` (``dsafe collect``),
:mod:`~dsafe_agents.data.windows` (:class:`WindowDataset`, :func:`split_episodes`).
"""
