"""Synchronising 100 Hz motion-capture poses with 10 Hz joystick actions (paper Sec. III-A/C).

The paper's ``vel`` and ``sync`` nodes: every action is paired with the pose
at its timestamp, linearly interpolated between the two motion-capture poses
around it (heading along the shorter arc) or the nearest pose, and with a
finite-difference velocity, giving tuples ``(I_t, p_t, v_t, a_t)`` (the image
from a :class:`~dsafe_env.real.patch_cropper.PatchCropper` at the pose).

Middleware delivers messages late, twice or out of order; motion capture
drops frames. :class:`StreamSynchronizer` is online and explicit about it:

* a message up to ``reorder_window`` seconds older than the newest pose is
  inserted in time order (counted as reordered); an older one, a duplicate
  timestamp or a non-finite value is dropped and counted, never used;
* an action is emitted only once every pose that could change its tuple has
  been final for ``reorder_window``;
* an action whose poses are more than ``max_gap`` apart (dropped frames), or
  with no pose within ``max_offset`` in nearest mode, is dropped and counted
  (``actions_unmatched``) rather than paired with a far-away pose.

:func:`synchronize` runs the same object over whole recorded streams.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class SyncConfig:
    """Association rules (seconds).

    Attributes:
        mode: ``"interpolate"`` (pose at the action's time from its two neighbours) or ``"nearest"``.
        max_gap: two poses further apart than this are not interpolated across (> 0;
            100 Hz capture has 0.01 s gaps, so the default tolerates up to four dropped frames).
        max_offset: nearest mode: the nearest pose must be this close to the action (> 0).
        velocity_window: central difference ``(p(t + h) - p(t - h)) / 2h`` with this ``h`` (> 0).
        reorder_window: how late a message may arrive and still be used (>= 0); also the
            latency added before a tuple is emitted.
        max_action_latency: an action older than the newest pose by more than this is
            dropped (> 0); bounds the pose buffer.
    """

    mode: str = "interpolate"
    max_gap: float = 0.05
    max_offset: float = 0.02
    velocity_window: float = 0.03
    reorder_window: float = 0.05
    max_action_latency: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in ("interpolate", "nearest"):
            raise ValueError(f"SyncConfig.mode must be 'interpolate' or 'nearest', got {self.mode!r}")
        for name in ("max_gap", "max_offset", "velocity_window", "max_action_latency"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"SyncConfig.{name} must be a positive number of seconds, got {v!r}")
        if not (isinstance(self.reorder_window, (int, float)) and math.isfinite(self.reorder_window)
                and self.reorder_window >= 0):
            raise ValueError(f"SyncConfig.reorder_window must be >= 0 seconds, got {self.reorder_window!r}")


@dataclass
class SyncStats:
    """What happened to every message (each received message lands in exactly one outcome)."""

    poses_received: int = 0
    poses_reordered: int = 0  # arrived out of order, inserted in place (and kept)
    poses_dropped_late: int = 0
    poses_duplicate: int = 0
    poses_invalid: int = 0
    actions_received: int = 0
    actions_reordered: int = 0
    actions_dropped_late: int = 0
    actions_duplicate: int = 0
    actions_invalid: int = 0
    actions_unmatched: int = 0  # no pose close enough: dropped
    actions_off_map: int = 0  # the image function refused the pose (e.g. off the photo): dropped
    tuples_emitted: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass
class SyncedSample:
    """One synchronised tuple ``(I_t, p_t, v_t, a_t)`` (Sec. III-A)."""

    t: float
    pose: np.ndarray  # (3,) x, y, theta (theta in [-pi, pi))
    velocity: np.ndarray  # (3,) vx, vy (world frame), yaw rate
    action: np.ndarray  # (2,) a_s, a_v
    image: np.ndarray | None = None

    @property
    def state(self) -> np.ndarray:
        """``[x, y, theta, vx, vy]``: the simulator's observation state."""
        return np.concatenate([self.pose, self.velocity[:2]])


def interpolate_poses(pose_t: np.ndarray, poses: np.ndarray, t: np.ndarray, max_gap: float):
    """Poses ``(K, 3)`` at times ``t`` ``(K,)`` from sorted samples, and which are valid ``(K,)``.

    Linear in ``x, y``; ``theta`` along the shorter arc. A time is valid when
    it equals a sample's or lies between two samples at most ``max_gap`` apart.
    """
    t = np.asarray(t, dtype=np.float64)
    n = len(pose_t)
    out = np.zeros(t.shape + (3,))
    if n == 0:
        return out, np.zeros(t.shape, dtype=bool)
    i1 = np.searchsorted(pose_t, t, side="left")
    exact = (i1 < n) & (pose_t[np.minimum(i1, n - 1)] == t)
    i0 = np.clip(i1 - 1, 0, n - 1)
    i1c = np.clip(i1, 0, n - 1)
    gap = pose_t[i1c] - pose_t[i0]
    valid = exact | ((i1 > 0) & (i1 < n) & (gap <= max_gap))
    w = np.where(gap > 0, (t - pose_t[i0]) / np.where(gap > 0, gap, 1.0), 0.0)
    w = np.where(exact, 1.0, w)
    p0, p1 = poses[i0], poses[i1c]
    out[..., :2] = p0[..., :2] + w[..., None] * (p1[..., :2] - p0[..., :2])
    out[..., 2] = _wrap(p0[..., 2] + w * _wrap(p1[..., 2] - p0[..., 2]))
    return out, valid


def associate(pose_t: np.ndarray, poses: np.ndarray, t: np.ndarray, cfg: SyncConfig):
    """Pose ``(K, 3)``, velocity ``(K, 3)`` and validity ``(K,)`` of actions at times ``t`` (module docstring)."""
    t = np.asarray(t, dtype=np.float64)
    h = cfg.velocity_window
    if cfg.mode == "interpolate":
        pose, ok = interpolate_poses(pose_t, poses, t, cfg.max_gap)
    else:
        n = len(pose_t)
        i = np.clip(np.searchsorted(pose_t, t), 0, max(n - 1, 0))
        j = np.clip(i - 1, 0, max(n - 1, 0))
        if n:
            nearest = np.where(np.abs(pose_t[j] - t) <= np.abs(pose_t[i] - t), j, i)
            pose = poses[nearest].copy()
            ok = np.abs(pose_t[nearest] - t) <= cfg.max_offset
        else:
            pose, ok = np.zeros(t.shape + (3,)), np.zeros(t.shape, dtype=bool)
    ahead, ok_a = interpolate_poses(pose_t, poses, t + h, cfg.max_gap)
    behind, ok_b = interpolate_poses(pose_t, poses, t - h, cfg.max_gap)
    vel = np.empty(t.shape + (3,))
    vel[..., :2] = (ahead[..., :2] - behind[..., :2]) / (2 * h)
    vel[..., 2] = _wrap(ahead[..., 2] - behind[..., 2]) / (2 * h)
    return pose, vel, ok & ok_a & ok_b


@dataclass
class StreamSynchronizer:
    """Online pairing of pose and action messages (module docstring).

    Feed messages as they arrive with :meth:`add_pose` and :meth:`add_action`;
    each returns the tuples that became final. Call :meth:`flush` at the end
    of a recording. ``image_fn(pose) -> (96, 96, 3) uint8`` (e.g. a
    :class:`~dsafe_env.real.patch_cropper.PatchCropper`) adds the image; a
    ``ValueError`` from it (a pose off the photograph) drops the tuple and is
    counted in ``stats.actions_off_map``.
    """

    config: SyncConfig = field(default_factory=SyncConfig)
    image_fn: Callable[[np.ndarray], np.ndarray] | None = None
    stats: SyncStats = field(default_factory=SyncStats)

    def __post_init__(self) -> None:
        self._pose_t: list[float] = []
        self._poses: list[np.ndarray] = []
        self._act_t: list[float] = []
        self._acts: list[np.ndarray] = []
        self._newest_pose = -math.inf
        self._last_action = -math.inf  # time of the last action decided (emitted or unmatched)

    # ------------------------------------------------------------ messages
    def add_pose(self, t: float, pose: np.ndarray) -> list[SyncedSample]:
        """A motion-capture pose ``(x, y, theta)`` stamped ``t`` seconds."""
        p = np.asarray(pose, dtype=np.float64).reshape(-1)
        if p.shape != (3,):
            raise ValueError(f"pose must be (x, y, theta), got shape {np.shape(pose)}")
        s = self.stats
        s.poses_received += 1
        t = float(t)
        if not (math.isfinite(t) and np.all(np.isfinite(p))):
            s.poses_invalid += 1
            return []
        if t < self._newest_pose - self.config.reorder_window:
            s.poses_dropped_late += 1
            return []
        k = bisect.bisect_left(self._pose_t, t)
        if k < len(self._pose_t) and self._pose_t[k] == t:
            s.poses_duplicate += 1
            return []
        if k < len(self._pose_t):
            s.poses_reordered += 1
        self._pose_t.insert(k, t)
        self._poses.insert(k, p)
        self._newest_pose = max(self._newest_pose, t)
        return self._emit(final_time=self._newest_pose - self.config.reorder_window)

    def add_action(self, t: float, action: np.ndarray) -> list[SyncedSample]:
        """A joystick action ``(a_s, a_v)`` stamped ``t`` seconds."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,):
            raise ValueError(f"action must be (a_s, a_v), got shape {np.shape(action)}")
        s = self.stats
        s.actions_received += 1
        t = float(t)
        if not (math.isfinite(t) and np.all(np.isfinite(a))):
            s.actions_invalid += 1
            return []
        if t <= self._last_action or t < self._newest_pose - self.config.max_action_latency:
            s.actions_dropped_late += 1
            return []
        k = bisect.bisect_left(self._act_t, t)
        if k < len(self._act_t) and self._act_t[k] == t:
            s.actions_duplicate += 1
            return []
        if k < len(self._act_t):
            s.actions_reordered += 1
        self._act_t.insert(k, t)
        self._acts.insert(k, a)
        return self._emit(final_time=self._newest_pose - self.config.reorder_window)

    def flush(self) -> list[SyncedSample]:
        """Decide every pending action with the poses received so far (end of a recording)."""
        return self._emit(final_time=math.inf)

    @property
    def pending(self) -> int:
        """Actions received but not yet decided."""
        return len(self._act_t)

    @property
    def buffered_poses(self) -> int:
        """Poses held for future actions (bounded by ``max_action_latency``)."""
        return len(self._pose_t)

    # ------------------------------------------------------------ internals
    def _emit(self, final_time: float) -> list[SyncedSample]:
        cfg = self.config
        reach = cfg.velocity_window + (cfg.max_offset if cfg.mode == "nearest" else 0.0)
        n_ready = 0
        for t in self._act_t:
            need = t + reach
            if final_time < need + cfg.max_gap:
                # still ready if a final pose at or after `need` closes the last bracket
                k = bisect.bisect_left(self._pose_t, need)
                if k == len(self._pose_t) or self._pose_t[k] > final_time:
                    break
            n_ready += 1
        if n_ready == 0:
            self._trim()
            return []
        times = np.array(self._act_t[:n_ready])
        actions = np.array(self._acts[:n_ready])
        del self._act_t[:n_ready], self._acts[:n_ready]
        self._last_action = float(times[-1])
        pose_t = np.array(self._pose_t)
        poses = np.array(self._poses).reshape(-1, 3)
        pose, vel, ok = associate(pose_t, poses, times, cfg)
        out = []
        for k in range(n_ready):
            if not ok[k]:
                self.stats.actions_unmatched += 1
                continue
            image = None
            if self.image_fn is not None:
                try:
                    image = self.image_fn(pose[k])
                except ValueError:
                    self.stats.actions_off_map += 1
                    continue
            out.append(SyncedSample(float(times[k]), pose[k], vel[k], actions[k], image))
        self.stats.tuples_emitted += len(out)
        self._trim()
        return out

    def _trim(self) -> None:
        cfg = self.config
        keep_from = max(self._last_action, self._newest_pose - cfg.max_action_latency)
        if self._act_t:
            keep_from = min(keep_from, self._act_t[0])
        keep_from -= cfg.velocity_window + cfg.max_gap + cfg.max_offset
        k = bisect.bisect_left(self._pose_t, keep_from)
        if k > 1:
            del self._pose_t[:k - 1], self._poses[:k - 1]


def synchronize(
    pose_times: np.ndarray,
    poses: np.ndarray,
    action_times: np.ndarray,
    actions: np.ndarray,
    config: SyncConfig | None = None,
    image_fn: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[list[SyncedSample], SyncStats]:
    """Synchronise two recorded streams, messages in the given (arrival) order.

    Messages are merged by arrival: pose ``k`` and action ``m`` arrive in the
    order of their timestamps, except that each stream keeps its own order
    (so an out-of-order stream is replayed as it was received).
    """
    pose_times = np.asarray(pose_times, dtype=np.float64)
    action_times = np.asarray(action_times, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    actions = np.asarray(actions, dtype=np.float64).reshape(-1, 2)
    if len(pose_times) != len(poses) or len(action_times) != len(actions):
        raise ValueError(f"times and messages must have equal lengths, got poses {len(pose_times)} vs {len(poses)}, "
                         f"actions {len(action_times)} vs {len(actions)}")
    sync = StreamSynchronizer(config or SyncConfig(), image_fn)
    # arrival clock of each stream: the running maximum of its stamps
    pa = np.maximum.accumulate(np.nan_to_num(pose_times, nan=-np.inf)) if len(pose_times) else pose_times
    aa = np.maximum.accumulate(np.nan_to_num(action_times, nan=-np.inf)) if len(action_times) else action_times
    out: list[SyncedSample] = []
    i = j = 0
    while i < len(pose_times) or j < len(action_times):
        if j >= len(action_times) or (i < len(pose_times) and pa[i] <= aa[j]):
            out += sync.add_pose(pose_times[i], poses[i])
            i += 1
        else:
            out += sync.add_action(action_times[j], actions[j])
            j += 1
    out += sync.flush()
    return out, sync.stats


def stack_samples(samples: list[SyncedSample]) -> dict[str, np.ndarray]:
    """Arrays ``t (T,)``, ``pose (T, 3)``, ``velocity (T, 3)``, ``state (T, 5)`` float32, ``action (T, 2)``
    float32, and ``image (T, 96, 96, 3)`` uint8 when the samples have images."""
    t = np.array([s.t for s in samples], dtype=np.float64)
    out = {
        "t": t,
        "pose": np.array([s.pose for s in samples]).reshape(-1, 3),
        "velocity": np.array([s.velocity for s in samples]).reshape(-1, 3),
        "state": np.array([s.state for s in samples], dtype=np.float32).reshape(-1, 5),
        "action": np.array([s.action for s in samples], dtype=np.float32).reshape(-1, 2),
    }
    if samples and samples[0].image is not None:
        out["image"] = np.stack([s.image for s in samples]).astype(np.uint8)
    return out


def recording_arrays(samples: list[SyncedSample], track_map, collision_margin: float = 0.0) -> dict[str, np.ndarray]:
    """The rows of a demonstration dataset (Sec. II-G / III-C layout) from synchronised samples on a map.

    ``image`` ``(T, 96, 96, 3)`` uint8, ``state`` ``(T, 5)`` and ``action`` ``(T, 2)`` float32, and per row
    the certificate ``sdf`` at the pose, ``on_road`` and ``collision`` (the pose within
    ``collision_margin`` of an obstacle), as ``DSafeMapTrack-v0``'s info would report them.
    ``track_map`` is a :class:`~dsafe_env.real.track_map.TrackMap`.
    """
    if not samples:
        raise ValueError("no synchronised samples: nothing to record")
    if any(s.image is None for s in samples):
        raise ValueError("samples have no images: give the StreamSynchronizer an image_fn (a PatchCropper)")
    arr = stack_samples(samples)
    if arr["image"].shape[1:] != (96, 96, 3):
        raise ValueError(f"images must be 96x96x3 (the models' input), got {arr['image'].shape[1:]}")
    xy = arr["pose"][:, :2]
    cert = track_map.build_certificate(collision_margin)
    return {
        "image": arr["image"],
        "state": arr["state"],
        "action": arr["action"],
        "sdf": np.asarray(cert.value(xy), dtype=np.float32).reshape(-1),
        "on_road": np.array([track_map.on_road(p) for p in xy], dtype=bool),
        "collision": np.asarray(track_map.obstacle_clearance(xy) < collision_margin, dtype=bool).reshape(-1),
    }
