"""Where a photo's person mask may be clothes and hair, and where it is skin.

A person mask is the outline of the clothes, not of the body: the clothing-aware photo fit
(:mod:`humanfield.fit.photo`) keeps the body inside the mask and lets it fill the mask only
as much as the garments usually allowed there leave room for. Two pieces of evidence, both
from the photo alone:

* **skin** (:func:`skin_probability`): the face's own colour, read from pixels around the nose
  and below the eyes, then looked for across the mask in chroma (Cr, Cb of YCbCr: shading
  moves luminance far more than chroma). Bare forearms, hands, legs and the face bind tightly.
* **body regions** (:func:`region_weights`): every mask pixel takes the region of the nearest
  bone of the detector's 2D skeleton (torso, upper arm, forearm, hand, thigh, shin, foot,
  head), and each region a weight by how loose clothes and hair usually are there
  (:data:`FILL_WEIGHTS`): a jacket, a skirt's span between the legs and long hair cover the
  torso, the thighs and the head; sleeves and trousers follow the forearms and shins closer.

Both are plain numpy, no gradient.
"""

from __future__ import annotations

import numpy as np

from humanfield.body.keypoints import BLAZEPOSE33_NAMES

_I = {n: i for i, n in enumerate(BLAZEPOSE33_NAMES)}

# The weight of a mask pixel that the body leaves uncovered, by region, where it is not skin
# (skin: 1): how much a garment or hair can stand off the body there.
FILL_WEIGHTS = {"torso": 0.03, "head": 0.05, "upperarm": 0.1, "forearm": 0.3, "hand": 0.5, "thigh": 0.05, "shin": 0.15, "foot": 0.3}
_SEGMENTS = [
    ("torso", "left_shoulder", "right_shoulder"), ("torso", "left_hip", "right_hip"), ("torso", "left_shoulder", "left_hip"),
    ("torso", "right_shoulder", "right_hip"), ("torso", "left_shoulder", "right_hip"), ("torso", "right_shoulder", "left_hip"),
    ("head", "left_ear", "right_ear"), ("head", "nose", "left_ear"), ("head", "nose", "right_ear"),
    ("upperarm", "left_shoulder", "left_elbow"), ("upperarm", "right_shoulder", "right_elbow"),
    ("forearm", "left_elbow", "left_wrist"), ("forearm", "right_elbow", "right_wrist"),
    ("hand", "left_wrist", "left_index"), ("hand", "right_wrist", "right_index"),
    ("thigh", "left_hip", "left_knee"), ("thigh", "right_hip", "right_knee"),
    ("shin", "left_knee", "left_ankle"), ("shin", "right_knee", "right_ankle"),
    ("foot", "left_ankle", "left_foot_index"), ("foot", "right_ankle", "right_foot_index"),
]  # fmt: skip


def _chroma(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8/float RGB -> (..., 2) Cr, Cb (ITU-R BT.601, 0..255)."""
    x = np.asarray(rgb, np.float32)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([0.5 * r - 0.4187 * g - 0.0813 * b + 128.0, -0.1687 * r - 0.3313 * g + 0.5 * b + 128.0], -1)


def face_patch(keypoints: np.ndarray, confidence: np.ndarray, min_confidence: float = 0.5) -> tuple[np.ndarray, float] | None:
    """The centre (2,) pixels and radius of a patch of face skin (below the eyes, around the
    nose), or None when the face is not seen from the front or side (nose and an eye needed)."""
    kp, c = np.asarray(keypoints, np.float64), np.asarray(confidence, np.float64)
    nose = _I["nose"]
    eyes = [_I["left_eye"], _I["right_eye"]]
    if c[nose] < min_confidence or max(c[e] for e in eyes) < min_confidence:
        return None
    seen = [e for e in eyes if c[e] >= min_confidence]
    eye = kp[seen].mean(0)
    span = max(float(np.linalg.norm(kp[_I["left_eye"]] - kp[_I["right_eye"]])) if len(seen) == 2 else 0.0,
               float(np.linalg.norm(kp[nose] - eye)) * 1.5, 2.0)  # fmt: skip
    centre = kp[nose] + 0.3 * (kp[nose] - eye)  # the cheeks' height: below the eyes, clear of brows and hair
    return centre, 0.45 * span


def skin_probability(rgb: np.ndarray, mask: np.ndarray, keypoints: np.ndarray, confidence: np.ndarray,
                     tolerance: float = 2.5, min_pixels: int = 12) -> np.ndarray | None:  # fmt: skip
    """(H, W) float32 probability that each mask pixel (mask >= 0.5) shows skin, from the face's
    chroma (robust centre and spread, floored at 3 units), or None without a usable face
    patch (face unseen, or fewer than ``min_pixels`` of its pixels inside the mask)."""
    patch = face_patch(keypoints, confidence)
    if patch is None:
        return None
    (cu, cv), r = patch
    H, W = mask.shape
    u0, u1 = int(max(0, np.floor(cu - r))), int(min(W, np.ceil(cu + r) + 1))
    v0, v1 = int(max(0, np.floor(cv - r))), int(min(H, np.ceil(cv + r) + 1))
    if u1 <= u0 or v1 <= v0:
        return None
    vv, uu = np.mgrid[v0:v1, u0:u1]
    inside = ((uu - cu) ** 2 + (vv - cv) ** 2 <= r * r) & (mask[v0:v1, u0:u1] >= 0.5)
    if inside.sum() < min_pixels:
        return None
    face = _chroma(rgb[v0:v1, u0:u1][inside])
    centre = np.median(face, 0)
    spread = np.maximum(1.4826 * np.median(np.abs(face - centre), 0), 3.0)
    on = mask >= 0.5
    d2 = (((_chroma(rgb[on]) - centre) / spread) ** 2).sum(-1)
    p = np.zeros((H, W), np.float32)
    p[on] = np.exp(-0.5 * d2 / tolerance**2)
    return p


def region_labels(keypoints: np.ndarray, confidence: np.ndarray, width: int, height: int, scale: float = 1.0,
                  min_confidence: float = 0.3) -> tuple[np.ndarray, list[str]] | None:  # fmt: skip
    """(height, width) int region index per pixel (the nearest bone of the 2D skeleton, bones
    with both ends confident only) and the region names, or None when no bone is seen.
    ``scale``: pixels of this grid per photo pixel."""
    kp, c = np.asarray(keypoints, np.float64) * scale, np.asarray(confidence, np.float64)
    segs = [(name, kp[_I[a]], kp[_I[b]]) for name, a, b in _SEGMENTS if c[_I[a]] >= min_confidence and c[_I[b]] >= min_confidence]
    if not segs:
        return None
    names = sorted({s[0] for s in segs})
    vv, uu = np.mgrid[0:height, 0:width]
    p = np.stack([uu.ravel() + 0.5, vv.ravel() + 0.5], 1).astype(np.float64)  # pixel centres
    a = np.stack([s[1] for s in segs])
    d = np.stack([s[2] for s in segs]) - a
    t = np.clip(((p[:, None] - a[None]) * d[None]).sum(-1) / np.maximum((d * d).sum(-1), 1e-9)[None], 0.0, 1.0)
    dist = np.linalg.norm(p[:, None] - (a[None] + t[..., None] * d[None]), axis=-1)
    nearest = dist.argmin(1)
    seg_region = np.array([names.index(s[0]) for s in segs])
    return seg_region[nearest].reshape(height, width), names


def region_weights(keypoints: np.ndarray, confidence: np.ndarray, width: int, height: int, scale: float = 1.0,
                   weights: dict[str, float] | None = None, default: float = 0.05) -> np.ndarray:  # fmt: skip
    """(height, width) float32 fill weight per pixel from :func:`region_labels` and
    ``weights`` (default :data:`FILL_WEIGHTS`); ``default`` everywhere when no bone is seen."""
    weights = FILL_WEIGHTS if weights is None else weights
    lab = region_labels(keypoints, confidence, width, height, scale)
    if lab is None:
        return np.full((height, width), default, np.float32)
    labels, names = lab
    table = np.array([weights.get(n, default) for n in names], np.float32)
    return table[labels]


def fill_weights(skin: np.ndarray | None, keypoints: np.ndarray, confidence: np.ndarray, width: int, height: int, scale: float,
                 weights: dict[str, float] | None = None) -> np.ndarray:  # fmt: skip
    """(height, width) weights of mask pixels the body leaves uncovered, on a grid ``scale``
    times the photo's: the region's weight, raised towards 1 where the pixel is skin
    (``skin``: :func:`skin_probability` at the photo's resolution, area-resampled; None: no
    skin found)."""
    w = region_weights(keypoints, confidence, width, height, scale, weights)
    if skin is None:
        return w
    from PIL import Image

    s = np.asarray(Image.fromarray(np.asarray(skin, np.float32), mode="F").resize((width, height), Image.BOX), np.float32)
    return (w + (1.0 - w) * np.clip(s, 0.0, 1.0)).astype(np.float32)
