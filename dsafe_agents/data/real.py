"""Real-track recordings into the demonstration store (paper Sec. III-C: "the same Zarr as Sec. II-G").

Glue between :mod:`dsafe_env.real` (synchronised tuples from motion capture
and a joystick, on a photo-derived :class:`~dsafe_env.real.track_map.TrackMap`)
and :class:`~dsafe_agents.data.store.DemoWriter`: a real episode becomes an
:class:`~dsafe_agents.data.rollout.Episode` with the same rows as a simulated
one, appended crash-safe like any other. The store's ``env_id`` is
``"real-track"`` and its ``env_kwargs`` name the map and the collision margin,
so recordings of different tracks never mix in one store. The
synchroniser's message counts of each episode are kept in the root attribute
``real_sync_stats`` (one entry per episode, in order).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dsafe_agents.data.rollout import Episode
from dsafe_agents.data.store import DemoWriter
from dsafe_env.real.sync import SyncedSample, SyncStats, recording_arrays

REAL_ENV_ID = "real-track"


def real_episode(
    samples: list[SyncedSample], track_map: Any, collision_margin: float, seed: int = 0, driver: str = "joystick"
) -> Episode:
    """An :class:`Episode` (recorded rows and outcome counts) from synchronised samples on ``track_map``."""
    data = recording_arrays(samples, track_map, collision_margin)
    speed = np.hypot(data["state"][:, 3], data["state"][:, 4])
    return Episode(
        seed=int(seed),
        driver=driver,
        steps=len(data["action"]),
        collision_steps=int(data["collision"].sum()),
        off_road_steps=int((~data["on_road"]).sum()),
        lap_complete=False,  # a real run's lap is not judged here
        progress=0.0,
        mean_speed=float(speed.mean()),
        data=data,
    )


def write_real_episode(
    path: str | Path,
    samples: list[SyncedSample],
    track_map: Any,
    map_name: str,
    *,
    collision_margin: float = 0.0,
    seed: int = 0,
    driver: str = "joystick",
    driver_params: dict | None = None,
    stats: SyncStats | None = None,
) -> int:
    """Append one real episode to the store at ``path`` (created if absent); returns its episode index.

    Raises ``StoreError`` (nothing changed) if the store holds another map's or the simulator's episodes.
    """
    episode = real_episode(samples, track_map, collision_margin, seed=seed, driver=driver)
    writer = DemoWriter.open(path, REAL_ENV_ID, {"map": map_name, "collision_margin": float(collision_margin)})
    index = writer.n_episodes
    driver_idx = writer.driver_index(driver, driver_params or {})
    # one "collection" per (map, driver): recorded sessions of a lab, counted like dsafe collect's
    segment = writer.collection_index({"source": REAL_ENV_ID, "map": map_name, "driver": driver})
    writer.append(episode, driver=driver_idx, segment=segment)
    writer.set_attempts(segment, writer.attempts(segment) + 1)
    log = list(writer.root.attrs.get("real_sync_stats", []))
    log.append({"episode": index, **(stats.as_dict() if stats is not None else {})})
    writer.root.attrs["real_sync_stats"] = log
    return index
