"""Rotated ego patches from the global top-down photograph (paper Sec. III-B, Fig. 7 middle).

The paper's "virtual top-down camera": the motion-capture pose is projected
into the photograph through the homography, and a ``60 x 60`` pixel patch
centred there and rotated by the heading is cropped, giving a
simulation-style observation without an onboard camera. Here the crop and
the resize to the models' input size (``96 x 96``) are one bilinear
resampling of the photo.

Orientation is that of :class:`~dsafe_env.rendering.EgoCamera`: the car's
heading points up the patch and the car's right is the patch's right, also
when the photograph is mirrored with respect to the world (image rows go down
while world ``y`` goes up, the usual case). The local directions come from
the homography's Jacobian at the pose, so a tilted photo is handled too.

The simulator's :class:`~dsafe_env.rendering.EgoCamera` samples a colour map
on the certificate's world grid with nearest-neighbour lookups; this class
samples a photograph in pixel space, bilinearly, because a 60 px patch is
upsampled to 96 px. The two share the convention, not the code: they sample
different spaces with different filters.
"""

from __future__ import annotations

import numpy as np

from dsafe_env.real.homography import Homography


class PatchCropper:
    """Crop rotated patches of a photograph at world poses (module docstring).

    Args:
        image: the global photograph, ``(H, W, 3)`` uint8 (row 0 at the top).
        homography: world-to-pixel map of the photograph.
        patch_size: side of the cropped square in photo pixels (paper: 60).
        output_size: side of the returned patch (the models' 96).
        anchor_row: row of the returned patch (from the top, in output pixels)
            where the pose sits; default the centre (the paper's crop). Use
            ``76`` for the simulator's layout (car near the bottom).
        interpolation: ``"bilinear"`` or ``"nearest"``.
        fill: RGB of the parts of a patch that fall off the photograph.
    """

    def __init__(
        self,
        image: np.ndarray,
        homography: Homography,
        patch_size: int = 60,
        output_size: int = 96,
        anchor_row: float | None = None,
        interpolation: str = "bilinear",
        fill: tuple[int, int, int] = (0, 0, 0),
    ) -> None:
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"image must be an (H, W, 3) uint8 array, got shape {img.shape} dtype {img.dtype}")
        if not isinstance(homography, Homography):
            raise ValueError(f"homography must be a Homography, got {type(homography).__name__}")
        for name, v in (("patch_size", patch_size), ("output_size", output_size)):
            if isinstance(v, bool) or int(v) != v or v < 2:
                raise ValueError(f"{name} must be an integer >= 2, got {v!r}")
        if interpolation not in ("bilinear", "nearest"):
            raise ValueError(f"interpolation must be 'bilinear' or 'nearest', got {interpolation!r}")
        fill_arr = np.asarray(fill)
        if fill_arr.shape != (3,) or not np.all((fill_arr >= 0) & (fill_arr <= 255)):
            raise ValueError(f"fill must be an RGB triple in [0, 255], got {fill!r}")
        out = int(output_size)
        anchor = (out - 1) / 2 if anchor_row is None else float(anchor_row)
        if not (np.isfinite(anchor) and 0 <= anchor <= out - 1):
            raise ValueError(f"anchor_row must be in [0, {out - 1}], got {anchor_row!r}")
        self.image = np.ascontiguousarray(img)
        self.homography = homography
        self.patch_size = int(patch_size)
        self.output_size = out
        self.anchor_row = anchor
        self.interpolation = interpolation
        self.fill = fill_arr.astype(np.uint8)
        # a one-pixel border of the fill colour: samples off the photo clip onto it (no masking per crop)
        padded = np.empty((img.shape[0] + 2, img.shape[1] + 2, 3), dtype=np.uint8)
        padded[...] = self.fill
        padded[1:-1, 1:-1] = img
        self._flat = padded.reshape(-1, 3).astype(np.float32 if interpolation == "bilinear" else np.uint8)
        # offsets (photo pixels) of each output pixel from the pose: forward and to the right
        step = self.patch_size / out
        rows, cols = np.mgrid[0:out, 0:out].astype(np.float32)
        self._fwd = ((anchor - rows) * step).ravel()
        self._right = ((cols - (out - 1) / 2) * step).ravel()

    @classmethod
    def like_ego_camera(
        cls, image: np.ndarray, homography: Homography, at: np.ndarray, pixel_size: float = 0.5,
        output_size: int = 96, anchor_row: float = 76.0, **kwargs,
    ) -> PatchCropper:
        """A cropper with the simulator's field of view (:class:`~dsafe_env.rendering.EgoCamera`'s defaults).

        The patch covers ``output_size * pixel_size`` world units (48) with the
        pose at row 76, at the photo's scale near the world point ``at``: what a
        model trained on ``DSafeCarRacing-v0`` images expects, if the world is
        in CarRacing-sized units. (The paper's 60 px is its photo's scale.)
        """
        jac = homography.jacobian(np.asarray(at, dtype=np.float64))
        px_per_unit = float(np.sqrt(abs(np.linalg.det(jac))))
        patch = max(2, int(round(output_size * pixel_size * px_per_unit)))
        return cls(image, homography, patch_size=patch, output_size=output_size, anchor_row=anchor_row, **kwargs)

    def pixel_frame(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel centre ``(u, v)`` of a pose ``(x, y, theta)`` and unit forward / right vectors in the photo."""
        pose = np.asarray(pose, dtype=np.float64).reshape(-1)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"pose must be a finite (x, y, theta), got {pose.tolist()}")
        x, y, th = pose
        centre = self.homography.world_to_pixel(np.array([x, y]))
        h, w = self.image.shape[:2]
        if not (-0.5 <= centre[0] <= w - 0.5 and -0.5 <= centre[1] <= h - 0.5):
            raise ValueError(f"pose ({x:.3f}, {y:.3f}) maps to pixel ({centre[0]:.1f}, {centre[1]:.1f}), "
                             f"outside the {w}x{h} photograph")
        jac = self.homography.jacobian(np.array([x, y]))
        c, s = np.cos(th), np.sin(th)
        fwd = jac @ np.array([c, s])
        fwd /= np.linalg.norm(fwd)
        right = jac @ np.array([s, -c])
        right -= (right @ fwd) * fwd  # a rigid (possibly mirrored) frame in pixel space
        right /= np.linalg.norm(right)
        return centre, fwd, right

    def crop(self, pose: np.ndarray) -> np.ndarray:
        """The ``(output_size, output_size, 3)`` uint8 patch at world pose ``(x, y, theta)``."""
        centre, fwd, right = self.pixel_frame(pose)
        f32 = np.float32
        u = f32(centre[0]) + self._fwd * f32(fwd[0]) + self._right * f32(right[0])
        v = f32(centre[1]) + self._fwd * f32(fwd[1]) + self._right * f32(right[1])
        h, w = self.image.shape[:2]
        n = self.output_size
        stride = w + 2
        # padded coordinates: the photo spans [1, w] x [1, h], the fill border 0 and w + 1
        us = np.clip(u + f32(1), 0, w + 1)
        vs = np.clip(v + f32(1), 0, h + 1)
        if self.interpolation == "nearest":
            idx = np.rint(vs).astype(np.int64) * stride + np.rint(us).astype(np.int64)
            return np.take(self._flat, idx, axis=0).reshape(n, n, 3)
        u0 = np.minimum(np.floor(us), f32(w))
        v0 = np.minimum(np.floor(vs), f32(h))
        tu = (us - u0)[:, None]
        tv = (vs - v0)[:, None]
        idx = v0.astype(np.int64) * stride + u0.astype(np.int64)
        f = self._flat
        # np.take: several times faster than fancy indexing for row gathers
        a, b = np.take(f, idx, axis=0), np.take(f, idx + 1, axis=0)
        c, d = np.take(f, idx + stride, axis=0), np.take(f, idx + stride + 1, axis=0)
        top = a + tu * (b - a)
        out = c + tu * (d - c)
        out -= top
        out *= tv
        out += top
        return np.rint(out, out=out).astype(np.uint8).reshape(n, n, 3)

    __call__ = crop
