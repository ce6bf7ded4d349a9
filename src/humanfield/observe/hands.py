"""Hands in a photo: mediapipe's hand landmarker (21 landmarks per hand; its model ships in the
mediapipe wheel) run on a crop around each wrist the body detector found.

In a full-body photo a hand covers a few dozen pixels, too few for mediapipe's palm detector on
the whole image; a square crop centred on the pose's wrist, index and pinky landmarks (0.36 of
the person's size across, then 0.24, each also mirrored) finds most visible hands. A hand is kept
when its wrist lies within 5 % of the person's size of the pose's wrist, so a hand of someone
else, or the other hand held close, is not taken for this one.
"""

from __future__ import annotations

import dataclasses

import numpy as np

CROP_SIZES = (0.18, 0.12)  # crop half-widths, in units of the person's size
CROP_PIXELS = 256


@dataclasses.dataclass
class HandObservation:
    """One detected hand, in the photo's pixels.

    Attributes:
        side: "left" or "right" (the person's own side).
        keypoints: (21, 2) pixels (u, v), mediapipe's order (``humanfield.body.hands.HAND21_NAMES``).
        world: (21, 3) metric landmarks (metres, centred on the hand, camera-aligned axes: x
            right, y down, z away from the camera), or None.
        score: the landmarker's hand presence score in [0, 1].
        box: (u0, v0, u1, v1) of the crop it was found in.
    """

    side: str
    keypoints: np.ndarray
    world: np.ndarray | None
    score: float
    box: tuple[float, float, float, float]

    @property
    def size_px(self) -> float:
        """The hand's extent in pixels (the larger side of its landmarks' box)."""
        span = self.keypoints.max(0) - self.keypoints.min(0)
        return float(max(span.max(), 4.0))

    def report(self) -> dict:
        return {"score": round(self.score, 3), "size_px": round(self.size_px, 1), "box": [round(x, 1) for x in self.box]}


class MediapipeHands:
    """mediapipe 0.10.21's hand landmarker ("full" model), one hand per image."""

    name = "mediapipe-hands-full"

    def __init__(self, min_confidence: float = 0.3) -> None:
        self.min_confidence = min_confidence
        self._hands = None

    def detect(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, float] | None:
        """(H, W, 3) uint8 -> ((21, 2) pixels, (21, 3) world metres or None, score), or None."""
        from humanfield.console import native_quiet, quiet_native_logs

        if self._hands is None:
            quiet_native_logs()
            import mediapipe as mp

            with native_quiet():
                self._hands = mp.solutions.hands.Hands(
                    static_image_mode=True, max_num_hands=1, model_complexity=1, min_detection_confidence=self.min_confidence
                )
        h, w = rgb.shape[:2]
        with native_quiet():
            res = self._hands.process(np.ascontiguousarray(rgb))
        if not res.multi_hand_landmarks:
            return None
        lm = res.multi_hand_landmarks[0].landmark
        kp = np.array([[p.x * w - 0.5, p.y * h - 0.5] for p in lm], dtype=np.float64)
        world = None
        if res.multi_hand_world_landmarks:
            world = np.array([[p.x, p.y, p.z] for p in res.multi_hand_world_landmarks[0].landmark], dtype=np.float64)
        score = float(res.multi_handedness[0].classification[0].score) if res.multi_handedness else 1.0
        return kp, world, score

    def close(self) -> None:
        if self._hands is not None:
            self._hands.close()
            self._hands = None


def _crop(rgb: np.ndarray, centre: np.ndarray, half: float) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """A (CROP_PIXELS, CROP_PIXELS) square of ``rgb`` around ``centre`` (black outside)."""
    from PIL import Image

    h, w = rgb.shape[:2]
    a0, b0 = int(np.floor(centre[0] - half)), int(np.floor(centre[1] - half))
    side = max(2, int(np.ceil(2 * half)))
    pad = np.zeros((side, side, 3), np.uint8)
    sa0, sb0, sa1, sb1 = max(0, a0), max(0, b0), min(w, a0 + side), min(h, b0 + side)
    if sa1 > sa0 and sb1 > sb0:
        pad[sb0 - b0 : sb1 - b0, sa0 - a0 : sa1 - a0] = rgb[sb0:sb1, sa0:sa1]
    crop = np.asarray(Image.fromarray(pad).resize((CROP_PIXELS, CROP_PIXELS), Image.BILINEAR))
    return crop, (float(a0), float(b0), float(a0 + side), float(b0 + side))


def observe_hands(rgb: np.ndarray, obs, detector: MediapipeHands | None = None, max_offset: float = 0.05) -> dict[str, HandObservation]:
    """The person's hands found near the wrists of ``obs`` (an Observation2D of ``rgb``), by side.

    Hands not found (out of the picture, hidden, too small) are simply absent."""
    names = list(obs.names)
    u0, v0, u1, v1 = obs.bbox
    size = max(u1 - u0, v1 - v0, 8.0)
    detector = detector or MediapipeHands()
    found: dict[str, HandObservation] = {}
    for side in ("left", "right"):
        try:
            idx = [names.index(f"{side}_{k}") for k in ("wrist", "index", "pinky")]
        except ValueError:
            return {}
        wrist = obs.keypoints[idx[0]]
        centre = obs.keypoints[idx].mean(0)
        for s in CROP_SIZES:
            hit = None
            for mirrored in (False, True):
                crop, box = _crop(rgb, centre, s * size)
                if mirrored:
                    crop = np.ascontiguousarray(crop[:, ::-1])
                r = detector.detect(crop)
                if r is None:
                    continue
                kp, world, score = r
                if mirrored:
                    kp = kp.copy()
                    kp[:, 0] = (CROP_PIXELS - 1) - kp[:, 0]
                    if world is not None:
                        world = world * np.array([-1.0, 1.0, 1.0])
                scale = (box[2] - box[0]) / CROP_PIXELS
                kp = (kp + 0.5) * scale - 0.5 + np.array(box[:2])
                if np.linalg.norm(kp[0] - wrist) <= max_offset * size:
                    hit = HandObservation(side, kp, world, score, box)
                    break
            if hit is not None:
                found[side] = hit
                break
    if len(found) == 2:
        # Both crops may hold one hand (hands together): it belongs to the nearer pose wrist.
        l, r = found["left"], found["right"]
        if np.median(np.linalg.norm(l.keypoints - r.keypoints, axis=1)) < 0.1 * l.size_px:
            wl, wr = (obs.keypoints[names.index(f"{s}_wrist")] for s in ("left", "right"))
            keep = "left" if np.linalg.norm(l.keypoints[0] - wl) <= np.linalg.norm(r.keypoints[0] - wr) else "right"
            found = {keep: found[keep]}
    return found
