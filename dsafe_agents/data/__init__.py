"""Demonstration datasets: the Zarr store, collection, windowed training samples (Sec. II-G).

Heavy imports (zarr, torch, gymnasium) happen in the submodules:
:mod:`~dsafe_agents.data.store` (layout, :func:`open_store`, :class:`DemoWriter`),
:mod:`~dsafe_agents.data.rollout` (one episode with a driver),
:mod:`~dsafe_agents.data.collect` (``dsafe collect``),
:mod:`~dsafe_agents.data.windows` (:class:`WindowDataset`, :func:`split_episodes`).
"""
