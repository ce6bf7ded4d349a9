"""Evidence from a photo: the image itself, then 2D keypoints and a person mask from a detector.

* :func:`load_photo` reads any common image (EXIF orientation applied; RGBA composited onto
  black, greyscale, palette, CMYK and 16-bit or float images turned into 8-bit RGB) and the
  EXIF focal length when the camera wrote one.
* A :class:`Detector` finds people in an RGB array; :class:`MediapipeDetector` wraps
  mediapipe's pose solution (BlazePose: 33 landmarks with visibility, metric "world"
  landmarks and a person mask; its models ship in the wheel, so it runs offline on a CPU).
* :func:`observe_photo` runs a detector at a workable resolution (large photos are scaled down
  for detection, tiny ones up; results come back at the photo's own resolution), finds every
  person it can (one pass per person, earlier people blanked out), and keeps the most
  prominent one, or the one inside a given box, as an :class:`Observation2D`.

Pixel coordinates follow the project's convention: (u, v) from the top-left corner with pixel
centres at integers.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import time
from typing import Protocol, Sequence

import numpy as np

from humanfield.body.keypoints import BLAZEPOSE33_NAMES

MIN_SIZE = 16  # pixels; anything smaller holds no person
MAX_PIXELS = 100_000_000  # larger than any camera's photo (a 100 MP medium format); refused before decoding
DETECT_MAX = 1024  # long side used for detection (mediapipe works at 256 internally)
DETECT_MIN = 256


# Index of each BlazePose landmark's mirror image (left <-> right).
_MIRROR = [
    BLAZEPOSE33_NAMES.index(n.replace("left", "@").replace("right", "left").replace("@", "right")) for n in BLAZEPOSE33_NAMES
]


class NoPersonError(ValueError):
    """The detector found nobody in the photo."""


@dataclasses.dataclass
class Photo:
    """An image ready for detection.

    Attributes:
        rgb: (H, W, 3) uint8, EXIF orientation applied.
        path: where it came from (None for arrays).
        focal_35mm: the EXIF 35 mm-equivalent focal length (mm), or None.
        focal_mm: the EXIF focal length (mm), or None (without the sensor size it says little).
        source_mode: the PIL mode of the file ("RGBA", "I;16", ...).
    """

    rgb: np.ndarray
    path: str | None = None
    focal_35mm: float | None = None
    focal_mm: float | None = None
    source_mode: str = "RGB"

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    def focal_pixels(self) -> float | None:
        """Focal length in pixels from the 35 mm equivalent (defined on the 43.27 mm diagonal
        of a 36 x 24 mm frame), or None when the file does not say."""
        if self.focal_35mm is None or self.focal_35mm <= 0:
            return None
        return float(self.focal_35mm) * float(np.hypot(self.width, self.height)) / float(np.hypot(36.0, 24.0))


def _to_rgb8(im) -> np.ndarray:
    """Any PIL image -> (H, W, 3) uint8 RGB."""
    from PIL import Image

    mode = im.mode
    if mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        a = np.asarray(im, dtype=np.float64)
        hi = 65535.0 if mode.startswith("I;16") or a.max() > 255 else 255.0
        if mode == "F" and a.max() <= 1.0:
            hi = 1.0
        a = np.clip(a / hi * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.repeat(a[..., None], 3, axis=2)
    if mode in ("RGBA", "LA", "PA") or (mode == "P" and "transparency" in im.info):
        im = im.convert("RGBA")
        back = Image.new("RGBA", im.size, (0, 0, 0, 255))
        im = Image.alpha_composite(back, im)
    if mode == "RGB" and im.getextrema()[0][1] > 255:  # pragma: no cover - PIL never gives this
        pass
    arr = np.asarray(im.convert("RGB"))
    return np.ascontiguousarray(arr)


def load_photo(path: str | os.PathLike) -> Photo:
    """Read a photo (PNG, JPEG, WebP, BMP, TIFF; 8- or 16-bit; any channel layout).

    Raises FileNotFoundError, or ValueError for unreadable or too small images.
    """
    from PIL import Image, ImageOps, UnidentifiedImageError

    import warnings

    path = pathlib.Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: a folder, not a photo")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with warnings.catch_warnings():  # Pillow's bomb warning: the size is checked below, before decoding
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(path)
    except Image.DecompressionBombError:
        raise ValueError(f"{path}: the image declares more than {MAX_PIXELS // 10**6} megapixels (a decompression bomb?)") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ValueError(f"{path}: not a readable image ({exc})") from None
    if im.width * im.height > MAX_PIXELS:
        im.close()
        raise ValueError(f"{path}: {im.width}x{im.height} pixels is over the {MAX_PIXELS // 10**6}-megapixel limit (a decompression bomb?)")
    try:
        with im:
            mode = im.mode
            exif = im.getexif()
            im = ImageOps.exif_transpose(im)
            rgb = _to_rgb8(im)
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ValueError(f"{path}: not a readable image ({exc})") from None
    f35 = fmm = None
    try:
        sub = exif.get_ifd(0x8769)  # the Exif sub-IFD holds the focal lengths
        f35 = sub.get(0xA405) or None
        fmm = sub.get(0x920A) or None
        f35 = float(f35) if f35 else None
        fmm = float(fmm) if fmm else None
    except Exception:  # malformed EXIF is common; it only costs the focal-length hint
        f35 = fmm = None
    photo = Photo(rgb=rgb, path=str(path), focal_35mm=f35, focal_mm=fmm, source_mode=mode)
    check_photo(photo)
    return photo


def check_photo(photo: Photo) -> None:
    """Raise ValueError when an image cannot hold a person (too small, empty, not RGB)."""
    a = photo.rgb
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 image, got {a.dtype} {a.shape}")
    if min(a.shape[:2]) < MIN_SIZE:
        raise ValueError(f"image is {a.shape[1]}x{a.shape[0]} pixels; at least {MIN_SIZE} on each side is needed")


@dataclasses.dataclass
class Detection:
    """One person found by a detector, in the pixels of the image it was given.

    Attributes:
        keypoints: (K, 2) float64 pixel positions (u, v), pixel centres at integers.
        confidence: (K,) in [0, 1] (mediapipe: landmark visibility).
        names: the K keypoint names (BlazePose-33 for mediapipe).
        mask: (H, W) float32 person probability, or None.
        world: (K, 3) metric landmarks (metres, hip-centred, camera-aligned axes: x right,
            y down, z away from the camera), or None.
        score: detection confidence.
    """

    keypoints: np.ndarray
    confidence: np.ndarray
    names: list[str]
    mask: np.ndarray | None = None
    world: np.ndarray | None = None
    score: float = 1.0

    def bbox(self, min_confidence: float = 0.5, mask_threshold: float = 0.5) -> tuple[float, float, float, float]:
        """(u0, v0, u1, v1) around the confident keypoints, grown to the mask pixels near them."""
        ok = self.confidence >= min_confidence
        kp = self.keypoints[ok] if ok.sum() >= 2 else self.keypoints
        u0, v0 = kp.min(0)
        u1, v1 = kp.max(0)
        if self.mask is not None:
            h, w = self.mask.shape
            pad = 0.25 * max(u1 - u0, v1 - v0, 1.0)
            a0, b0 = int(max(0, np.floor(u0 - pad))), int(max(0, np.floor(v0 - pad)))
            a1, b1 = int(min(w, np.ceil(u1 + pad) + 1)), int(min(h, np.ceil(v1 + pad) + 1))
            sub = self.mask[b0:b1, a0:a1] >= mask_threshold
            if sub.any():
                rows, cols = np.nonzero(sub.any(1))[0], np.nonzero(sub.any(0))[0]
                u0, u1 = min(u0, a0 + cols[0]), max(u1, a0 + cols[-1])
                v0, v1 = min(v0, b0 + rows[0]), max(v1, b0 + rows[-1])
        return float(u0), float(v0), float(u1), float(v1)


class Detector(Protocol):
    """Finds people in an image. ``detect`` returns at most one person per call (the most
    prominent); :func:`observe_photo` finds more by blanking out the ones found."""

    name: str

    def detect(self, rgb: np.ndarray) -> Detection | None:
        """(H, W, 3) uint8 RGB -> one person, or None."""


class MediapipeDetector:
    """mediapipe 0.10.21's pose solution (BlazePose GHUM 3D, "full" model, with segmentation).

    Only ``model_complexity`` 1 ("full") ships in the wheel; 0 ("lite") and 2 ("heavy") are
    downloaded on first use (checked: mediapipe tries to fetch pose_landmark_lite.tflite),
    which an offline machine cannot do, so they are refused.
    """

    name = "mediapipe-pose-full"

    def __init__(self, model_complexity: int = 1, min_confidence: float = 0.5, flip: bool = True, parallel: bool = True) -> None:
        if model_complexity != 1:
            raise ValueError("model_complexity must be 1 (full): mediapipe's wheel ships no lite (0) or heavy (2) pose model, it downloads them on first use")
        self.model_complexity = model_complexity
        self.min_confidence = min_confidence
        self.flip = flip
        # With flip: the mirrored image on a second graph in a helper thread, at the same time
        # as the direct one (a graph must not be shared between threads; both are stateless
        # in static-image mode, so the results are a serial run's: tested).
        self.parallel = parallel
        self._pose = None
        self._mirror = None
        self._pool = None

    def _mirror_detector(self) -> "MediapipeDetector":
        if self._mirror is None:
            self._mirror = MediapipeDetector(self.model_complexity, self.min_confidence, flip=False)
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="humanfield-mirror")
        return self._mirror

    def _solution(self):
        if self._pose is None:
            from humanfield.console import native_quiet, quiet_native_logs

            quiet_native_logs()
            try:
                import mediapipe as mp
            except ImportError as exc:  # pragma: no cover - a dependency of the package
                raise RuntimeError(
                    "photo reconstruction needs mediapipe==0.10.21 (pip install 'mediapipe==0.10.21'; Python 3.9-3.12)"
                ) from exc
            if not hasattr(mp, "solutions"):  # pragma: no cover - mediapipe >= 0.10.30 removed it
                raise RuntimeError(f"mediapipe {mp.__version__} has no pose solution; install mediapipe==0.10.21")
            with native_quiet():  # TensorFlow Lite's "Created delegate" and absl's W0000 lines
                self._pose = mp.solutions.pose.Pose(
                    static_image_mode=True,
                    model_complexity=self.model_complexity,
                    enable_segmentation=True,
                    min_detection_confidence=self.min_confidence,
                )
        return self._pose

    def detect(self, rgb: np.ndarray) -> Detection | None:
        """One person; with ``flip`` (default) the mirrored image is detected too and the two
        averaged (left and right swapped back), which steadies the metric landmarks."""
        if self.flip and self.parallel:
            other = self._mirror_detector()
            future = self._pool.submit(other._detect_once, np.ascontiguousarray(rgb[:, ::-1]))
            det = self._detect_once(rgb)
            mir = future.result()
        else:
            det = self._detect_once(rgb)
            mir = None if det is None or not self.flip else self._detect_once(np.ascontiguousarray(rgb[:, ::-1]))
        if det is None or mir is None:
            return det
        h, w = rgb.shape[:2]
        kp = mir.keypoints[_MIRROR].copy()
        kp[:, 0] = (w - 1) - kp[:, 0]
        u0, v0, u1, v1 = det.bbox()
        if np.median(np.linalg.norm(kp - det.keypoints, axis=1)) > 0.1 * max(u1 - u0, v1 - v0, 1.0):
            return det  # another person, or a different reading: keep the direct one
        cm, cd = mir.confidence[_MIRROR], det.confidence
        wsum = np.maximum(cm + cd, 1e-6)[:, None]
        det.keypoints = (det.keypoints * cd[:, None] + kp * cm[:, None]) / wsum
        det.confidence = 0.5 * (cd + cm)
        if det.world is not None and mir.world is not None:
            wm = mir.world[_MIRROR].copy()
            wm[:, 0] = -wm[:, 0]
            det.world = 0.5 * (det.world + wm)
        if det.mask is not None and mir.mask is not None:
            det.mask = 0.5 * (det.mask + mir.mask[:, ::-1])
        return det

    def _detect_once(self, rgb: np.ndarray) -> Detection | None:
        h, w = rgb.shape[:2]
        from humanfield.console import native_quiet

        pose = self._solution()
        with native_quiet():
            res = pose.process(np.ascontiguousarray(rgb))
        if res.pose_landmarks is None:
            return None
        lm = res.pose_landmarks.landmark
        # mediapipe's normalised coordinates put 0 and 1 at the image edges; pixel centres at
        # integers put the left edge at -0.5.
        kp = np.array([[p.x * w - 0.5, p.y * h - 0.5] for p in lm], dtype=np.float64)
        conf = np.array([p.visibility for p in lm], dtype=np.float64)
        world = None
        if res.pose_world_landmarks is not None:
            world = np.array([[p.x, p.y, p.z] for p in res.pose_world_landmarks.landmark], dtype=np.float64)
        mask = None if res.segmentation_mask is None else np.asarray(res.segmentation_mask, dtype=np.float32)
        return Detection(keypoints=kp, confidence=conf, names=list(BLAZEPOSE33_NAMES), mask=mask, world=world, score=float(conf.mean()))

    def close(self) -> None:
        if self._pose is not None:
            self._pose.close()
            self._pose = None
        if self._mirror is not None:
            self._pool.shutdown(wait=True)
            self._mirror.close()
            self._mirror, self._pool = None, None


@dataclasses.dataclass
class Observation2D:
    """2D evidence of one person in a photo, at the photo's resolution.

    Attributes:
        keypoints: (K, 2) pixels; confidence (K,); names (K,).
        mask: (H, W) float32 person probability (the detector's segmentation) or None.
        world: (K, 3) metric landmarks (metres, hip-centred, x right, y down, z away), or None.
        bbox: (u0, v0, u1, v1) of the chosen person.
        people: boxes of every person found; chosen: the index of the one kept.
        image_size: (width, height).
        detector: the detector's name; seconds: detection time.
        hands: the person's hands found so far ({"left"/"right": HandObservation}; filled by
            :func:`humanfield.observe.hands.observe_hands`).
        skin: (H, W) probability that a mask pixel shows skin
            (:func:`humanfield.observe.clothing.skin_probability`), or None.
    """

    keypoints: np.ndarray
    confidence: np.ndarray
    names: list[str]
    mask: np.ndarray | None
    world: np.ndarray | None
    bbox: tuple[float, float, float, float]
    people: list[tuple[float, float, float, float]]
    chosen: int
    image_size: tuple[int, int]
    detector: str
    seconds: float = 0.0
    chosen_by: str = "largest"
    hands: dict = dataclasses.field(default_factory=dict)  # side -> observe.hands.HandObservation
    skin: np.ndarray | None = None  # (H, W) float32 skin probability in the mask (observe.clothing), None: no face seen

    def report(self) -> dict:
        return {
            "hands": {s: h.report() for s, h in self.hands.items()},
            "detector": self.detector,
            "people_found": len(self.people),
            "chosen": self.chosen,
            "chosen_by": self.chosen_by,
            "people": [[round(x, 1) for x in b] for b in self.people],
            "bbox": [round(x, 1) for x in self.bbox],
            "seconds": round(self.seconds, 3),
        }


def _resize(rgb: np.ndarray, scale: float) -> np.ndarray:
    from PIL import Image

    h, w = rgb.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return np.asarray(Image.fromarray(rgb).resize(size, Image.BILINEAR if scale > 1 else Image.LANCZOS))


def _resize_mask(mask: np.ndarray, width: int, height: int) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(mask.astype(np.float32), mode="F").resize((width, height), Image.BILINEAR), dtype=np.float32)


def _iou_box(a, b) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _detect_scaled(detector: Detector, rgb: np.ndarray) -> Detection | None:
    """Detect at a workable resolution; keypoints and mask come back in ``rgb``'s pixels."""
    h, w = rgb.shape[:2]
    long = max(h, w)
    scale = 1.0
    if long > DETECT_MAX:
        scale = DETECT_MAX / long
    elif long < DETECT_MIN:
        scale = DETECT_MIN / long
    small = _resize(rgb, scale) if scale != 1.0 else rgb
    det = detector.detect(small)
    if det is None or scale == 1.0:
        return det
    sh, sw = small.shape[:2]
    sx, sy = w / sw, h / sh
    det.keypoints = (det.keypoints + 0.5) * np.array([sx, sy]) - 0.5
    if det.mask is not None:
        det.mask = _resize_mask(det.mask, w, h)
    return det


def observe_photos(
    photos: Sequence[Photo],
    make_detector,
    workers: int | None = None,
    max_people: int = 4,
) -> list:
    """:func:`observe_photo` of many photos on ``workers`` threads (default: the CPU count,
    at most 8), each thread with its own detector from ``make_detector()`` (a mediapipe graph
    must not be shared between threads; with one per thread the results equal a serial run's,
    tested). Returns, in the photos' order, an :class:`Observation2D` or the
    :class:`NoPersonError` raised for that photo. mediapipe runs one photo on one core, so two
    threads detect about twice as fast on two cores."""
    import concurrent.futures
    import threading

    workers = max(1, min(workers or os.cpu_count() or 1, 8, len(photos)))
    local = threading.local()

    def one(photo: Photo):
        if not hasattr(local, "detector"):
            local.detector = make_detector()
        try:
            return observe_photo(photo, local.detector, max_people=max_people)
        except NoPersonError as exc:
            return exc

    if workers == 1:
        return [one(p) for p in photos]
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        return list(pool.map(one, photos))


def observe_photo(
    photo: Photo,
    detector: Detector | None = None,
    bbox: Sequence[float] | None = None,
    max_people: int = 4,
) -> Observation2D:
    """Detect the people in ``photo`` and keep one: inside ``bbox`` (u0, v0, u1, v1) when given,
    else the most prominent (largest box). Raises :class:`NoPersonError` when nobody is found.
    """
    detector = detector or MediapipeDetector()
    t0 = time.perf_counter()
    rgb = photo.rgb
    h, w = rgb.shape[:2]
    if bbox is not None:
        u0, v0, u1, v1 = (float(x) for x in bbox)
        if not (u1 > u0 and v1 > v0):
            raise ValueError(f"--bbox must be u0 v0 u1 v1 with u1 > u0 and v1 > v0, got {list(bbox)}")
        # The box grown by 20 % (people's limbs leave hand-drawn boxes), clipped to the image.
        gu, gv = 0.2 * (u1 - u0), 0.2 * (v1 - v0)
        a0, b0 = int(max(0, u0 - gu)), int(max(0, v0 - gv))
        a1, b1 = int(min(w, u1 + gu + 1)), int(min(h, v1 + gv + 1))
        if a1 - a0 < MIN_SIZE or b1 - b0 < MIN_SIZE:
            raise ValueError(f"--bbox {list(bbox)} leaves less than {MIN_SIZE} pixels inside the {w}x{h} image")
        det = _detect_scaled(detector, np.ascontiguousarray(rgb[b0:b1, a0:a1]))
        if det is None:
            raise NoPersonError(f"no person found inside the box {list(bbox)}")
        det.keypoints = det.keypoints + np.array([a0, b0])
        if det.mask is not None:
            full = np.zeros((h, w), np.float32)
            full[b0:b1, a0:a1] = det.mask
            det.mask = full
        people = [det]
        chosen, chosen_by = 0, "bbox"
    else:
        people = []
        work = rgb.copy()
        for _ in range(max_people):
            det = _detect_scaled(detector, work)
            if det is None:
                break
            box = det.bbox()
            if any(_iou_box(box, p.bbox()) > 0.3 for p in people):
                break  # the same person again: blanking did not hide them
            people.append(det)
            # Blank this person out (mask grown by a few pixels, or their box) for the next pass.
            if det.mask is not None and (det.mask > 0.5).any():
                from scipy.ndimage import binary_dilation

                hide = binary_dilation(det.mask > 0.3, iterations=max(2, int(0.02 * max(h, w))))
            else:
                hide = np.zeros((h, w), bool)
                hide[int(max(0, box[1])) : int(box[3]) + 1, int(max(0, box[0])) : int(box[2]) + 1] = True
            work[hide] = 127
        if not people:
            raise NoPersonError("no person found in the photo")
        areas = [(b[2] - b[0]) * (b[3] - b[1]) for b in (p.bbox() for p in people)]
        chosen, chosen_by = int(np.argmax(areas)), "largest"
    det = people[chosen]
    mask = det.mask
    if mask is not None and (len(people) > 1 or chosen_by == "bbox"):
        # The segmentation may cover everyone: keep the chosen person's connected part.
        mask = _person_mask(mask, det)
    skin = None
    if mask is not None:
        from humanfield.observe.clothing import skin_probability

        skin = skin_probability(rgb, mask, det.keypoints, det.confidence)
    return Observation2D(
        keypoints=det.keypoints,
        confidence=det.confidence,
        names=det.names,
        mask=mask,
        world=det.world,
        bbox=det.bbox(),
        people=[p.bbox() for p in people],
        chosen=chosen,
        image_size=(w, h),
        detector=getattr(detector, "name", type(detector).__name__),
        seconds=time.perf_counter() - t0,
        chosen_by=chosen_by,
        skin=skin,
    )


def _person_mask(mask: np.ndarray, det: Detection) -> np.ndarray:
    """The mask's connected components that hold the person's confident keypoints."""
    from scipy.ndimage import label

    lab, n = label(mask > 0.5)
    if n <= 1:
        return mask
    h, w = mask.shape
    keep = set()
    for (u, v), c in zip(det.keypoints, det.confidence):
        if c >= 0.5 and 0 <= round(v) < h and 0 <= round(u) < w and lab[round(v), round(u)] > 0:
            keep.add(int(lab[round(v), round(u)]))
    if not keep:
        return mask
    return np.where(np.isin(lab, list(keep)), mask, np.minimum(mask, 0.0)).astype(np.float32)
