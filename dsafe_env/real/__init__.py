"""The real-track pipeline of the paper (Sec. III) as plain Python, with no robot middleware.

* :class:`Homography`: world plane <-> photo pixels from four or more point pairs (Sec. III-B);
* :class:`TrackMap`: drivable map and safety certificate from a top-down photo of a taped track (Fig. 3);
* :class:`PatchCropper`: rotated ego patches of the photo at motion-capture poses (Sec. III-B);
* :class:`StreamSynchronizer`: 100 Hz poses x 10 Hz actions -> ``(I_t, p_t, v_t, a_t)`` tuples (Sec. III-C);
* :func:`synthetic_track_photo`: synthetic photos with exact ground truth, for tests and examples.

``DSafeMapTrack-v0`` (:mod:`dsafe_env.map_track`) is an environment on such a map.
"""

from dsafe_env.real.homography import Homography
from dsafe_env.real.patch_cropper import PatchCropper
from dsafe_env.real.sync import StreamSynchronizer, SyncConfig, SyncedSample, SyncStats, synchronize
from dsafe_env.real.synthetic import SyntheticTrackConfig, synthetic_track_photo
from dsafe_env.real.track_map import SegmentationConfig, TrackMap

__all__ = [
    "Homography",
    "PatchCropper",
    "SegmentationConfig",
    "StreamSynchronizer",
    "SyncConfig",
    "SyncStats",
    "SyncedSample",
    "SyntheticTrackConfig",
    "TrackMap",
    "synchronize",
    "synthetic_track_photo",
]
