"""Rendering of DSafeCarRacing: the ego-centric observation patch and the top-down view.

CarRacing redraws hundreds of polygons into a 1000x800 window every physics
frame and then downsamples it to 96x96; that is ~97% of its step time. Here a
colour map of the whole track is rasterised once per episode, on the
certificate's grid, and the 96x96 observation is a rotated nearest-neighbour
crop of it (the paper's "virtual top-down camera", Sec. III-B): a few numpy
gathers per step.

The ``human`` mode initialises pygame's display module only (no audio, no fonts); ``rgb_array``
initialises nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ROAD_COLOR = np.array([102, 102, 102], dtype=np.uint8)
GRASS_COLOR = np.array([102, 204, 102], dtype=np.uint8)
GRASS_PATCH_COLOR = np.array([102, 230, 102], dtype=np.uint8)
OBSTACLE_COLOR = np.array([220, 20, 20], dtype=np.uint8)
CAR_COLOR = np.array([20, 40, 220], dtype=np.uint8)

# Car footprint in its own frame (forward, left), world units, from CarRacing's hull.
CAR_REAR, CAR_FRONT, CAR_HALF_WIDTH = -2.4, 2.6, 1.2


@dataclass
class Overlay:
    """Something drawn over the top-down render: a polyline, points or a ghost car.

    ``kind`` is ``"line"`` (``data`` is ``(N, 2)`` world points), ``"points"``
    (``(N, 2)``) or ``"car"`` (``(3,)`` pose ``x, y, theta``).
    """

    kind: str
    data: np.ndarray
    color: tuple[int, int, int] = (255, 255, 0)
    width: int = 2

    def __post_init__(self) -> None:
        if self.kind not in ("line", "points", "car"):
            raise ValueError(f"overlay kind must be 'line', 'points' or 'car', got {self.kind!r}")
        self.data = np.asarray(self.data, dtype=np.float64)
        if self.kind == "car" and self.data.shape != (3,):
            raise ValueError(f"a 'car' overlay needs a pose of shape (3,), got {self.data.shape}")
        if self.kind != "car" and (self.data.ndim != 2 or self.data.shape[1] != 2):
            raise ValueError(f"a '{self.kind}' overlay needs points of shape (N, 2), got {self.data.shape}")


def color_map(
    road: np.ndarray, obstacles: np.ndarray, origin: tuple[float, float], resolution: float, grass_dim: float
) -> np.ndarray:
    """RGB colour image ``(H, W, 3)`` of the track on the grid (row 0 = lowest y)."""
    h, w = road.shape
    xs = origin[0] + resolution * np.arange(w)
    ys = origin[1] + resolution * np.arange(h)
    patch = ((np.floor(ys / grass_dim).astype(np.int64) % 2 == 0)[:, None]
             & (np.floor(xs / grass_dim).astype(np.int64) % 2 == 0)[None, :])
    # one palette lookup: 0 grass, 1 grass patch, 2 road, 3 obstacle
    label = patch.view(np.uint8).copy()
    label[road] = 2
    label[obstacles] = 3
    palette = np.stack([GRASS_COLOR, GRASS_PATCH_COLOR, ROAD_COLOR, OBSTACLE_COLOR])
    return palette[label]


def car_polygon(x: float, y: float, theta: float) -> np.ndarray:
    """World corners ``(4, 2)`` of the car's footprint at pose ``(x, y, theta)``."""
    fwd = np.array([np.cos(theta), np.sin(theta)])
    left = np.array([-fwd[1], fwd[0]])
    ctr = np.array([x, y])
    return np.stack([
        ctr + CAR_REAR * fwd - CAR_HALF_WIDTH * left,
        ctr + CAR_FRONT * fwd - CAR_HALF_WIDTH * left,
        ctr + CAR_FRONT * fwd + CAR_HALF_WIDTH * left,
        ctr + CAR_REAR * fwd + CAR_HALF_WIDTH * left,
    ])


class EgoCamera:
    """Rotated crop of the colour map ahead of the car, with the car near the bottom.

    The patch is ``size x size`` pixels of ``pixel_size`` world units; the car
    sits at row ``anchor_row`` (from the top), centred, pointing up.
    """

    def __init__(self, size: int = 96, pixel_size: float = 0.5, anchor_row: float = 76.0) -> None:
        self.size = size
        self.pixel_size = pixel_size
        rows, cols = np.mgrid[0:size, 0:size].astype(np.float64)
        self._forward = (anchor_row - rows) * pixel_size  # metres ahead of the car
        self._right = (cols - (size - 1) / 2) * pixel_size  # metres to the right
        fwd, right = self._forward, self._right
        self._car_mask = (
            (fwd >= CAR_REAR) & (fwd <= CAR_FRONT) & (np.abs(right) <= CAR_HALF_WIDTH)
        )

    def render(
        self,
        image: np.ndarray,
        origin: tuple[float, float],
        resolution: float,
        pose: tuple[float, float, float],
        fill: np.ndarray = GRASS_COLOR,
    ) -> np.ndarray:
        """The ``(size, size, 3)`` uint8 observation at ``pose = (x, y, theta)``."""
        x, y, theta = pose
        c, s = np.cos(theta), np.sin(theta)
        # right-hand vector of a car heading (c, s) is (s, -c)
        wx = x + self._forward * c + self._right * s
        wy = y + self._forward * s - self._right * c
        h, w = image.shape[:2]
        i = np.rint((wx - origin[0]) / resolution).astype(np.int64)
        j = np.rint((wy - origin[1]) / resolution).astype(np.int64)
        valid = (i >= 0) & (i < w) & (j >= 0) & (j < h)
        out = np.empty((self.size, self.size, 3), dtype=np.uint8)
        out[...] = fill
        out[valid] = image[j[valid], i[valid]]
        out[self._car_mask] = CAR_COLOR
        return out


def top_down(
    image: np.ndarray,
    origin: tuple[float, float],
    resolution: float,
    car_pose: tuple[float, float, float] | None,
    overlays: dict[str, Overlay],
    max_side: int = 800,
    focus: float | None = None,
) -> np.ndarray:
    """The map from above (north up) with the car and overlays, ``(H', W', 3)`` uint8.

    ``focus`` (world units): show only a square of that half size around the car, twice enlarged,
    instead of the whole map.
    """
    import pygame

    h, w = image.shape[:2]
    if focus is not None and car_pose is not None:
        r = int(round(focus / resolution))
        ci = int(round((car_pose[0] - origin[0]) / resolution))
        cj = int(round((car_pose[1] - origin[1]) / resolution))
        crop = np.empty((2 * r, 2 * r, 3), dtype=np.uint8)
        crop[...] = GRASS_COLOR  # always the same size: the map's edge is padded with grass
        i0, i1 = max(0, ci - r), min(w, ci + r)
        j0, j1 = max(0, cj - r), min(h, cj + r)
        if i1 > i0 and j1 > j0:
            crop[j0 - (cj - r): j1 - (cj - r), i0 - (ci - r): i1 - (ci - r)] = image[j0:j1, i0:i1]
        image = crop
        origin = (origin[0] + (ci - r) * resolution, origin[1] + (cj - r) * resolution)
        scale = 2.0
        view = np.ascontiguousarray(np.repeat(np.repeat(image[::-1], 2, axis=0), 2, axis=1))
    else:
        stride = max(1, int(np.ceil(max(h, w) / max_side)))
        scale = 1.0 / stride
        view = np.ascontiguousarray(image[::-1][::stride, ::stride])
    vh = view.shape[0]
    surf = pygame.surfarray.make_surface(view.transpose(1, 0, 2))

    def to_px(p: np.ndarray) -> list[tuple[float, float]]:
        p = np.atleast_2d(p)
        u = (p[:, 0] - origin[0]) / resolution * scale
        v = (vh - 1) - (p[:, 1] - origin[1]) / resolution * scale
        return list(zip(u.tolist(), v.tolist(), strict=True))

    for ov in overlays.values():
        color = tuple(int(c) for c in ov.color)
        if ov.kind == "line" and len(ov.data) >= 2:
            pygame.draw.lines(surf, color, False, to_px(ov.data), ov.width)
        elif ov.kind == "points":
            for u, v in to_px(ov.data):
                pygame.draw.circle(surf, color, (u, v), max(1, ov.width))
        elif ov.kind == "car":
            pygame.draw.polygon(surf, color, to_px(car_polygon(*ov.data)), max(1, ov.width))
    if car_pose is not None:
        pygame.draw.polygon(surf, tuple(int(c) for c in CAR_COLOR), to_px(car_polygon(*car_pose)))
    return np.ascontiguousarray(pygame.surfarray.array3d(surf).transpose(1, 0, 2))


class TopDownView:
    """Overlays and the ``human`` / ``rgb_array`` renders shared by the envs of this package.

    The env provides ``certificate``, ``_map_image`` (colour map on the certificate's grid),
    ``car_state()``, ``_observation()``, ``render_mode``, ``metadata``, ``screen`` and ``clock``, and
    initialises ``overlays = {}`` and ``render_focus = None``; ``_can_render()`` says whether a
    frame can be drawn yet (after ``reset``).
    """

    def set_overlay(
        self,
        name: str,
        data: np.ndarray | None,
        kind: str = "line",
        color: tuple[int, int, int] = (255, 255, 0),
        width: int = 2,
    ) -> None:
        """Draw ``data`` over the top-down render until replaced or removed (``data=None``).

        ``kind``: ``"line"`` or ``"points"`` for ``(N, 2)`` world points (a planned trajectory),
        ``"car"`` for a ``(3,)`` pose (a ghost car).
        """
        if data is None:
            self.overlays.pop(name, None)
        else:
            self.overlays[name] = Overlay(kind, data, color, width)

    def clear_overlays(self) -> None:
        """Remove every overlay."""
        self.overlays.clear()

    def _can_render(self) -> bool:
        return self.certificate is not None

    def render(self):
        import gymnasium as gym

        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if not self._can_render():
            return None
        s = self.car_state()
        cert = self.certificate
        frame = top_down(
            self._map_image, cert.origin, cert.resolution, (s[0], s[1], s[2]), self.overlays, focus=self.render_focus
        )
        if self.render_mode == "rgb_array":
            return frame
        import pygame

        if self.screen is None or self.screen.get_size() != (frame.shape[1], frame.shape[0]):
            # the display alone: pygame.init() would also open audio (ALSA errors on a machine without
            # sound), and nothing here draws text
            pygame.display.init()
            self.screen = pygame.display.set_mode((frame.shape[1], frame.shape[0]))
            self.clock = pygame.time.Clock()
        pygame.event.pump()
        self.screen.blit(pygame.surfarray.make_surface(frame.transpose(1, 0, 2)), (0, 0))
        ego = self._observation()["image"]
        inset = pygame.transform.scale(pygame.surfarray.make_surface(ego.transpose(1, 0, 2)), (192, 192))
        self.screen.blit(inset, (8, 8))
        pygame.display.flip()
        self.clock.tick(self.metadata["render_fps"])
        return None
