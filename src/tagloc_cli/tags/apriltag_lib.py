"""The official AprilTag 3 library (through pupil-apriltags), the default detector backend.

It reports corners in the official order and pixel convention already (``tags.detect``), so
they are passed on unchanged. Its options, with tagloc's defaults (:data:`APRILTAG_DEFAULTS`):

- ``quad_decimate`` 1 (full resolution), not the library's 2: on real photos 2 lost 15 % of
  the tags (recall 0.85 against 0.99, the small ones) for 8 instead of 29 ms per 640x480 image
  (APRILTAG-FACTS); on the simulator's frames it loses the far tags the same way
  (benchmarks/detector_compare.py).
- ``refine_edges`` on: snaps the quad's edges to the image gradient; cheap, and the corners
  are worse without it.
- ``decode_sharpening`` 0.25, the library's (and apriltag_ros') default.
- ``nthreads`` 1: tagloc's batch and experiment commands run one replay per core already.
- ``min_decision_margin`` (applied after detection, :class:`~tagloc_cli.tags.detect.TagDetector`).
"""

from __future__ import annotations

import atexit
import contextlib
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import ParamError
from tagloc_cli.tags.detect import TagDetector, as_gray
from tagloc_cli.tags.detection import Detection

# Families the official library (as packaged by pupil-apriltags) knows.
APRILTAG_LIB_FAMILIES = ("tag36h11", "tag25h9", "tag16h5")

#: The official library's options that matter on real images, with tagloc's defaults.
APRILTAG_DEFAULTS: dict[str, Any] = {
    "quad_decimate": 1.0,
    "refine_edges": True,
    "decode_sharpening": 0.25,
    "nthreads": 1,
}

# One official-library detector per (family, options), alive for the whole process:
# pupil-apriltags can segfault when a Detector is destroyed (APRILTAG-FACTS).
_APRILTAG_CACHE: dict[tuple[Any, ...], Any] = {}


def _neutralise_apriltag_detectors() -> None:
    # At interpreter exit the cached detectors would be garbage-collected and their __del__
    # would call apriltag_detector_destroy, the call that crashes. The process is ending, so
    # leak them instead: a None pointer makes pupil-apriltags' __del__ do nothing.
    for det in _APRILTAG_CACHE.values():
        with contextlib.suppress(Exception):
            det.tag_detector_ptr = None


atexit.register(_neutralise_apriltag_detectors)


def _apriltag_lib_detector(family: str, options: dict[str, Any]) -> Any:
    key = (family, *sorted(options.items()))
    if key in _APRILTAG_CACHE:
        return _APRILTAG_CACHE[key]
    try:
        import pupil_apriltags
    except ImportError:
        raise ParamError("detector 'apriltag' needs pupil-apriltags, a dependency of tagloc that "
                         "is not installed: reinstall tagloc, or use --detector opencv") from None
    det = pupil_apriltags.Detector(
        families=family,
        nthreads=int(options["nthreads"]),
        quad_decimate=float(options["quad_decimate"]),
        quad_sigma=float(options["quad_sigma"]),
        refine_edges=int(bool(options["refine_edges"])),
        decode_sharpening=float(options["decode_sharpening"]),
    )
    # pupil-apriltags 1.0.4 stores decode_sharpening through int(), turning the library's
    # default 0.25 into 0; write the double field directly so the value given is the one used.
    det.tag_detector_ptr.contents.decode_sharpening = float(options["decode_sharpening"])
    _APRILTAG_CACHE[key] = det
    return det


class AprilTagLibDetector(TagDetector):
    """The official AprilTag 3 library through pupil-apriltags (see the module docstring)."""

    backend = "apriltag"

    def __init__(
        self,
        family: str = "tag36h11",
        quad_decimate: float = APRILTAG_DEFAULTS["quad_decimate"],
        quad_sigma: float = 0.0,
        refine_edges: bool = APRILTAG_DEFAULTS["refine_edges"],
        decode_sharpening: float = APRILTAG_DEFAULTS["decode_sharpening"],
        nthreads: int = APRILTAG_DEFAULTS["nthreads"],
        min_decision_margin: float = 0.0,
    ) -> None:
        super().__init__(family, min_decision_margin)
        if family not in APRILTAG_LIB_FAMILIES:
            raise ParamError(f"detector 'apriltag' has no family {family!r}; it knows "
                             f"{list(APRILTAG_LIB_FAMILIES)} (use --detector opencv)")
        if not (quad_decimate >= 1.0 and math.isfinite(quad_decimate)):
            raise ParamError(f"quad_decimate {quad_decimate!r}: expected a number >= 1")
        if not (0.0 <= decode_sharpening <= 10.0):
            raise ParamError(f"decode_sharpening {decode_sharpening!r}: expected a number in "
                             "[0, 10] (the library's default: 0.25)")
        if not (quad_sigma >= 0 and math.isfinite(quad_sigma)):
            raise ParamError(f"quad_sigma {quad_sigma!r}: expected a non-negative number")
        if int(nthreads) != nthreads or int(nthreads) < 1:
            raise ParamError(f"nthreads {nthreads!r}: expected an integer >= 1")
        self.options = {
            "quad_decimate": float(quad_decimate),
            "quad_sigma": float(quad_sigma),
            "refine_edges": bool(refine_edges),
            "decode_sharpening": float(decode_sharpening),
            "nthreads": int(nthreads),
        }
        self._detector = _apriltag_lib_detector(family, self.options)

    def settings(self) -> dict[str, Any]:
        return {**super().settings(), **self.options}

    def detect(self, gray: NDArray[np.uint8]) -> list[Detection]:
        img = as_gray(gray)
        out = [
            Detection(
                int(r.tag_id),
                np.asarray(r.corners, dtype=np.float64).reshape(4, 2),
                np.asarray(r.center, dtype=np.float64).reshape(2),
                float(r.decision_margin),
                int(r.hamming),
                self.family,
            )
            for r in self._detector.detect(img)
        ]
        out = self.keep_confident(out)
        out.sort(key=lambda d: d.id)
        return out
