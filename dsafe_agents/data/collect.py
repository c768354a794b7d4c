"""Collect demonstrations into a store: seeds, round-robin drivers, curation, resume.

:func:`collect_dataset` runs one collection described by a :class:`CollectConfig` (``dsafe collect``
is its command line); :func:`collect` takes the same settings as arguments.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Iterator
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dsafe_agents.data.rollout import Episode, run_episode
from dsafe_agents.data.store import DemoWriter, check_zarr_format

STARTS = (None, "off_nominal")  # where a collection's episodes start: the start line, or off-nominal poses


def _check_int(name: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


def _check_counts(*, episodes: Any, seed: Any, max_attempts: Any, max_steps: Any) -> None:
    """ValueError naming the first of a collection's counts that is not an integer in its range."""
    _check_int("episodes", episodes, 1)
    _check_int("seed", seed, 0)
    for name, value in (("max_attempts", max_attempts), ("max_steps", max_steps)):
        if value is not None:
            _check_int(name, value, 1)


def check_out_path(out: str | Path) -> Path:
    """``out`` as a Path, if a store can be created or opened there (the folder may not exist yet).

    Raises:
        ValueError: ``out`` is a file, or lies under a file or a folder that cannot be written.
    """
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise ValueError(f"--out {p} is a file, not a .zarr store folder")
    parent = p.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"--out {p} lies under {parent}, which is a file")
    if not p.exists() and not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"--out {p}: cannot create it, {parent} is not writable")
    return p


def make_env(env_id: str, env_kwargs: dict | None) -> Any:
    """``gym.make(env_id, **env_kwargs)``, with the env's refusal of an id or argument as a ValueError naming both."""
    import gymnasium as gym

    import dsafe_env  # noqa: F401  (registers the env)

    if not isinstance(env_kwargs, (dict, type(None))):
        raise ValueError(f"env_kwargs must be a dict, got {env_kwargs!r}")
    try:
        return gym.make(env_id, **(env_kwargs or {}))
    except (gym.error.Error, TypeError, ValueError) as e:
        raise ValueError(f"cannot make env {env_id!r} with kwargs {env_kwargs or {}!r}: {e}") from e


def _built_drivers(drivers: list[Any]) -> tuple[list[Any], list[str]]:
    """The driver objects of ``drivers`` (names or objects) and the name each is recorded under."""
    from dsafe_agents.drivers import as_driver, driver_name, make_driver

    if not drivers:
        raise ValueError("at least one driver is needed")
    built = [make_driver(d) if isinstance(d, str) else as_driver(d) for d in drivers]
    return built, [d if isinstance(d, str) else driver_name(b) for d, b in zip(drivers, built, strict=True)]


def collect(
    out: str | Path,
    drivers: list[Any],
    episodes: int,
    *,
    seed: int = 0,
    only_safe: bool = False,
    env_id: str = "DSafeCarRacing-v0",
    env_kwargs: dict | None = None,
    max_attempts: int | None = None,
    progress: bool = True,
    on_episode: Any = None,
    zarr_format: int | None = None,
    executor: Any = "local",
    starts: str | None = None,
    max_steps: int | None = None,
) -> dict:
    """Drive episodes and append them to the store at ``out`` until it holds ``episodes`` of this collection.

    Attempt ``k`` (0, 1, ...) drives seed ``seed + k`` with ``drivers[k % len(drivers)]``
    (a mixed dataset when several are given); a driver is a name for
    :func:`~dsafe_agents.drivers.make_driver` or a driver object. With ``only_safe`` an episode
    with a collision or an off-road step is dropped (D_copilot, Sec. II-G).
    Run again with the same arguments, it resumes where it stopped: every
    finished episode is already in the store. ``zarr_format`` (2 or 3) is that
    of a new store (default 3; see :class:`~dsafe_agents.data.store.DemoWriter`).

    ``starts="off_nominal"`` starts attempt ``k`` at a standstill off-nominal pose on its seed
    (:func:`~dsafe_agents.data.starts.off_nominal_starts`, the kinds in turn) instead of on the start line: the
    recoveries a copilot needs after a takeover. ``max_steps`` ends every episode after that many steps.

    ``executor`` (a backend name or an :class:`~dsafe_agents.executors.Executor`) drives the attempts:
    ``"local"`` one after another in this process, ``processes`` or ``ray`` several at once. They are
    written in attempt order whatever the backend, so the store is the same on every backend; at most
    one attempt per worker is driven past the last one kept, and dropped.

    Every argument, the drivers and the env (``gym.make(env_id, **env_kwargs)``)
    are checked before anything is written: a bad one leaves the disk as it was.

    Returns a summary: ``kept``, ``dropped``, ``attempts``, ``episodes`` (in this collection), ``steps``.

    Raises:
        ValueError: bad arguments; StoreError (a ValueError) for a store that cannot be appended to.
    """
    from tqdm import tqdm

    from dsafe_agents.drivers import driver_name

    _check_counts(episodes=episodes, seed=seed, max_attempts=max_attempts, max_steps=max_steps)
    check_zarr_format(zarr_format)
    if starts not in STARTS:
        raise ValueError(f"starts must be one of {STARTS}, got {starts!r}")
    out = check_out_path(out)
    built, specs = _built_drivers(drivers)  # before touching the store
    if max_attempts is None:
        max_attempts = 20 * episodes
    executor = _checked_executor(executor, built)
    env = make_env(env_id, env_kwargs)
    try:
        writer = DemoWriter.open(out, env_id, env_kwargs, zarr_format=zarr_format)
    except BaseException:
        env.close()
        raise
    driver_ids = [writer.driver_index(driver_name(d), d.params() if hasattr(d, "params") else {}) for d in built]
    about = {"drivers": specs, "seed": int(seed), "only_safe": bool(only_safe)}
    if starts is not None:
        about.update(starts=starts, max_steps=max_steps)
    segment = writer.collection_index(about)
    attempts, have = _resume_point(writer, segment, seed)
    bar = tqdm(total=episodes, initial=min(have, episodes), disable=not progress, unit="ep", desc=str(out))
    todo = range(attempts, max_attempts) if have < episodes else range(0)
    tally = _Tally(attempts=attempts, have=have)
    try:
        episode = EpisodePlan(starts, max_steps)
        with closing(_driven(built, seed, todo, env=env, env_id=env_id, env_kwargs=env_kwargs,
                             executor=executor, episode=episode)) as driven:  # closing stops the workers once
            _write_kept(driven, writer, tally, segment=segment, driver_ids=driver_ids, only_safe=only_safe,
                        episodes=episodes, bar=bar, on_episode=on_episode)  # enough are kept
        if tally.have < episodes:
            raise RuntimeError(f"gave up after {tally.attempts} attempts with {tally.have}/{episodes} episodes kept "
                               f"(--only-safe={only_safe}); raise --max-attempts or use a safer driver")
    finally:
        bar.close()
        env.close()
    return {"kept": tally.kept, "dropped": tally.dropped, "attempts": tally.attempts, "episodes": tally.have,
            "steps": tally.steps, "store_episodes": writer.n_episodes, "store_steps": writer.n_steps}


@dataclass
class _Tally:
    """What a collection has done so far: attempts driven, episodes in its segment, kept and dropped now."""

    attempts: int
    have: int
    kept: int = 0
    dropped: int = 0
    steps: int = 0


def _write_kept(driven: Any, writer: DemoWriter, tally: _Tally, *, segment: int, driver_ids: list[int],
                only_safe: bool, episodes: int, bar: Any, on_episode: Any) -> None:
    """Append each driven episode that is kept, recording the attempts made after each, until ``episodes``."""
    for attempt, ep in driven:
        keep = ep.safe or not only_safe
        if keep:
            writer.append(ep, driver=driver_ids[attempt % len(driver_ids)], segment=segment)
            tally.have += 1
            tally.kept += 1
            tally.steps += ep.steps
            bar.update(1)
        else:
            tally.dropped += 1
        tally.attempts = attempt + 1
        writer.set_attempts(segment, tally.attempts)
        bar.set_postfix(dropped=tally.dropped, steps=writer.n_steps)
        if on_episode is not None:
            on_episode(ep, keep)
        if tally.have >= episodes:
            break


def _resume_point(writer: DemoWriter, segment: int, seed: int) -> tuple[int, int]:
    """Where a collection resumes: the attempts made so far and the episodes kept in ``segment``."""
    seeds = writer.root["meta/episode_seeds"][:]
    mine = seeds[writer.root["meta/episode_segment"][:] == segment]
    attempts = writer.attempts(segment)
    if len(mine):  # the attempts counter is written after the episode: trust the store if it is ahead
        attempts = max(attempts, int(mine.max()) - seed + 1)
    return attempts, writer.segment_episodes(segment)


@dataclass(frozen=True)
class EpisodePlan:
    """How every attempt of a collection starts and ends: ``starts`` (None: the start line; ``"off_nominal"``) and
    ``max_steps`` (None: when the env ends the episode)."""

    starts: str | None = None
    max_steps: int | None = None

    def drive(self, env: Any, driver: Any, seed: int, attempt: int) -> Episode:
        """Attempt ``attempt`` on track seed ``seed``, recorded."""
        options = None
        if self.starts == "off_nominal":
            from dsafe_agents.data.starts import off_nominal_starts

            options = {"start_pose": off_nominal_starts(env, seed, 1, kind_offset=attempt)[0]["pose"]}
        return run_episode(env, driver, seed, record=True, max_steps=self.max_steps, options=options)


def _drive_attempt(job: tuple[int, int, int], shared: tuple[list[Any], str, dict | None, EpisodePlan]) -> Episode:
    """One attempt on a worker (a job of :func:`~dsafe_agents.executors.run_jobs`): ``job`` is (seed, driver index,
    attempt)."""
    episode_seed, k, attempt = job
    drivers, env_id, env_kwargs, episode = shared
    env = make_env(env_id, env_kwargs)
    try:
        return episode.drive(env, drivers[k], episode_seed, attempt)
    finally:
        env.close()


def _checked_executor(executor: Any, drivers: list[Any]) -> Any:
    """``executor`` as an Executor, if the drivers can be sent to its workers (ValueError naming one that cannot)."""
    from dsafe_agents.executors import as_executor

    executor = as_executor(executor)
    if executor.name != "local":
        for d in drivers:
            try:
                pickle.dumps(d)
            except Exception as e:
                raise ValueError(f"driver {d!r} cannot be sent to {executor.name} workers ({e}); "
                                 "collect it in this process (--workers 1)") from e
    return executor


def _driven(drivers: list[Any], seed: int, attempts: range, *, env: Any, env_id: str, env_kwargs: dict | None,
            executor: Any, episode: EpisodePlan) -> Iterator[tuple[int, Episode]]:
    """``(attempt, episode)`` for each attempt in order: in this process on ``env``, or on ``executor``'s workers."""
    from dsafe_agents.executors import run_jobs

    if executor.name == "local":
        for a in attempts:
            yield a, episode.drive(env, drivers[a % len(drivers)], seed + a, a)
        return
    jobs = [(a, (seed + a, a % len(drivers), a)) for a in attempts]
    yield from run_jobs(_drive_attempt, jobs, executor=executor, shared=(drivers, env_id, env_kwargs, episode),
                        ordered=True, fail_fast=True, progress=False)


@dataclass(frozen=True)
class CollectConfig:
    """One collection into a store (the arguments of :func:`collect`).

    Attributes:
        out: the ``.zarr`` store (created or appended to).
        drivers: driver names (``dsafe_agents.drivers.driver_specs()``, ``sb3:PATH.zip``) or driver objects;
            attempt ``k`` drives with ``drivers[k % len(drivers)]``.
        episodes: episodes this collection keeps in the store.
        seed: seed of the first attempt (attempt ``k`` drives seed ``seed + k``).
        only_safe: drop episodes with a collision or an off-road step (the curated D_copilot).
        env_id / env_kwargs: the env, ``gym.make(env_id, **env_kwargs)``.
        max_attempts: stop after this many attempts (None: 20 x episodes).
        zarr_format: Zarr format of a new store (None: 3); an existing store keeps its own.
        progress: show a progress bar.
        executor: where the attempts are driven: a backend name (``"local"``, ``"processes"``, ``"ray"``) or an
            :class:`~dsafe_agents.executors.Executor` (e.g. ``make_executor("processes", workers=2)``).
        starts: where each episode starts: None (the start line) or ``"off_nominal"`` (:func:`collect`).
        max_steps: steps after which every episode ends (None: when the env ends it).
    """

    out: Path
    drivers: tuple[Any, ...] = ("expert",)
    episodes: int = 200
    seed: int = 0
    only_safe: bool = False
    env_id: str = "DSafeCarRacing-v0"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    max_attempts: int | None = None
    zarr_format: int | None = None
    progress: bool = True
    executor: Any = "local"
    starts: str | None = None
    max_steps: int | None = None


def collect_dataset(config: CollectConfig, *, on_episode: Any = None) -> dict:
    """Run the collection of ``config`` (:func:`collect`, which checks everything before it writes)."""
    return collect(config.out, list(config.drivers), config.episodes, seed=config.seed, only_safe=config.only_safe,
                   env_id=config.env_id, env_kwargs=config.env_kwargs, max_attempts=config.max_attempts,
                   progress=config.progress, on_episode=on_episode, zarr_format=config.zarr_format,
                   executor=config.executor, starts=config.starts, max_steps=config.max_steps)
