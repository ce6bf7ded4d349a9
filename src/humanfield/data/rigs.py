"""Which joint of a foreign skeleton is which: rig-independent humanoid recognition.

A motion clip (BVH, glTF, FBX) comes on whatever skeleton its tool uses: CMU/cgspeed, Mixamo
(with or without its ``mixamorig:`` prefix), Rokoko, the Unreal mannequin, Blender/Rigify, SMPL
and AMASS converters, 3ds Max Biped, or bones named ``joint_07``. :func:`identify` finds the
humanoid in it:

* **by name** (:func:`split_name`): namespaces and tool prefixes are dropped, the side marker
  (``Left``, ``L_``, ``.L``, ``_l``, ``Bip01 L ...``) is read, and the rest is matched against the
  words each convention uses for a role (``UpLeg``, ``thigh``, ``L_Hip``; ``LeftShoulder`` is a
  clavicle in Mixamo and an upper arm in SMPL, told apart by whether the rig also has a collar);
* **by structure** when the names say nothing: the hips are the first joint where the tree
  splits into a spine and two legs, the chest where the spine splits into two arms and a neck;
  along a leg the thigh and shin are the two longest consecutive bones, along an arm the hand is
  where the fingers branch (or the chain ends).

The spine and neck links are always the tree's paths between hips, chest and head, so a rig
with three, four or six spine links is spread over Anny's five. Twist bones, extra links and
fingers are absorbed (the world rotation of the next mapped joint already contains them);
joints the rig lacks stay at rest. :func:`skeleton_map` turns a :class:`Humanoid` into the
:class:`~humanfield.data.mocap.SkeletonMap` that :func:`~humanfield.data.mocap.retarget` uses,
and :func:`describe` measures what a user wants to know (units, height, rest pose).
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

from humanfield.data.bvh import END_SITE, BoneMap, BvhClip, BvhError, SkeletonMap, rest_positions

SIDES = ("L", "R")

# Anny's chains that the source's spine and neck links are spread over (parent first).
ANNY_SPINE = ("spine05", "spine04", "spine03", "spine02", "spine01")
ANNY_NECK = ("neck01", "neck02", "neck03")

# Tool prefixes dropped before a name is read (after any "namespace:" or "path|").
_PREFIX = re.compile(
    r"^(?:mixamorig\d*[_:]?|m_avg_|cc_base_|bip\d*[\s_]+|bip\d*$|(?:def|org|mch)[-_]|j_bip_(?:c_)?|valvebiped\.bip\d*_)",
    re.I,
)
_SIDE_SUFFIX = re.compile(r"(?:[._\-\s])(l|r|left|right)$", re.I)
_SIDE_PREFIX = re.compile(r"^(left|right|l|r)[._\-\s]+", re.I)
_SIDE_PREFIX_CAMEL = re.compile(r"^(Left|Right|L|R)(?=[A-Z0-9])")
_SIDE_SUFFIX_CAMEL = re.compile(r"(?<=[a-z0-9])(Left|Right)$")
_NUMBERED = re.compile(r"[._\-](\d{2,3})$")  # Rigify's "upper_arm.L.001": a second link

# Words (lower case, separators removed, trailing digits removed) per role.
_CENTRE = {
    "hips": {"hips", "hip", "pelvis"},
    "head": {"head"},
    "head_end": {"headtopend", "headtop", "headend", "headnub", "headtip", "headsite"},
}
_SIDED = {
    "hipbone": {"hipjoint", "pelvis", "hiproot"},
    "upleg": {"upleg", "upperleg", "thigh", "hip", "uleg"},
    "leg": {"leg", "lowerleg", "calf", "shin", "knee", "lleg"},
    "foot": {"foot", "ankle"},
    "toe": {"toebase", "toe", "toes", "ball"},
    "toe_end": {"toeend", "toebaseend", "toesend", "toenub", "toetip", "ballend"},
    "clavicle": {"clavicle", "collar", "shoulder"},
    "upperarm": {"arm", "upperarm", "uparm", "shoulder"},
    "forearm": {"forearm", "lowerarm", "elbow", "lowarm"},
    "hand": {"hand", "wrist"},
}
_IGNORED_WORDS = ("twist", "roll", "finger", "thumb", "index", "middle", "ring", "pinky", "little", "metacarpal",
                  "palm", "eye", "jaw", "tongue", "breast", "corrective", "ik", "pole", "prop", "weapon")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class NamePart:
    """A joint name read: ``side`` ("L", "R" or None), ``word`` (lower case, no separators, no
    trailing digits), ``link`` (Rigify's ``.001`` numbering: 0 for the first link)."""

    side: str | None
    word: str
    link: int


def split_name(name: str) -> NamePart:
    """Read a joint name (see the module doc): ``"mixamorig:LeftUpLeg"`` -> (L, "upleg", 0),
    ``"Bip01 R Calf"`` -> (R, "calf", 0), ``"DEF-upper_arm.L.001"`` -> (L, "upperarm", 1),
    ``"thigh_twist_01_l"`` -> (L, "thightwist", 0), ``"L_Knee"`` -> (L, "knee", 0)."""
    s = re.split(r"[:|]", name.strip())[-1]
    prev = None
    while prev != s:
        prev, s = s, _PREFIX.sub("", s)
    link = 0
    m = _NUMBERED.search(s)
    if m and (_SIDE_SUFFIX.search(s[: m.start()]) or "." in s[: m.start()] or s[: m.start()].lower().startswith("spine")):
        link, s = int(m.group(1)), s[: m.start()]
    side = None
    for pat in (_SIDE_SUFFIX, _SIDE_PREFIX, _SIDE_PREFIX_CAMEL, _SIDE_SUFFIX_CAMEL):
        m = pat.search(s)
        if m:
            side = "L" if m.group(1)[0] in "lL" else "R"
            s = s[: m.start()] + s[m.end() :]
            break
    if side is None:  # "upperarm_twist_01_l": a side marker before a number
        m = re.search(r"[._\-\s](l|r)[._\-\s]?\d+$", s, re.I)
        if m:
            side = "L" if m.group(1) in "lL" else "R"
            s = s[: m.start()]
    word = re.sub(r"[^a-z0-9]", "", s.lower())
    word = re.sub(r"\d+$", "", word)
    return NamePart(side, word, link)


@dataclasses.dataclass(frozen=True)
class Limbs:
    """One side's joints (source names; None where the rig has none)."""

    upleg: str
    leg: str
    foot: str
    upperarm: str
    forearm: str
    hand: str
    hipbone: str | None = None
    toe: str | None = None
    toe_end: str | None = None  # a joint, END_SITE or None
    clavicle: str | None = None


@dataclasses.dataclass(frozen=True)
class Humanoid:
    """The humanoid found in a skeleton.

    Attributes:
        hips: the root of the legs and spine (its world position is the clip's root path).
        spine: the links from the hips (exclusive) to the chest (inclusive), parent first.
        neck: the links between the chest and the head (both exclusive).
        head: the head joint; head_end: what gives its direction (a joint, END_SITE or None).
        limbs: per side ("L", "R") its :class:`Limbs`.
        axes: (3, 3) rotation taking the file's axes to Anny's (Z up, facing -Y, left +X).
        method: "names" or "structure" (how the joints were found).
        convention: the naming convention the names look like ("cmu", "mixamo", ...).
    """

    hips: str
    spine: tuple[str, ...]
    neck: tuple[str, ...]
    head: str
    head_end: str | None
    limbs: dict
    axes: np.ndarray
    method: str
    convention: str

    @property
    def chest(self) -> str:
        return self.spine[-1] if self.spine else self.hips

    def roles(self) -> dict[str, str]:
        """Role -> source joint (``"L.upleg"``, ``"spine.2"``, ``"hips"``...)."""
        out = {"hips": self.hips, "head": self.head}
        out.update({f"spine.{k + 1}": n for k, n in enumerate(self.spine)})
        out.update({f"neck.{k + 1}": n for k, n in enumerate(self.neck)})
        for s, limb in self.limbs.items():
            for f in dataclasses.fields(limb):
                v = getattr(limb, f.name)
                if v is not None and v != END_SITE:
                    out[f"{s}.{f.name}"] = v
        return out


# ------------------------------------------------------------------------ tree helpers
class _Tree:
    def __init__(self, clip: BvhClip):
        self.clip = clip
        self.names = list(clip.names)
        self.parents = [int(p) for p in clip.parents]
        self.children: list[list[int]] = [[] for _ in self.names]
        for j, p in enumerate(self.parents):
            if p >= 0:
                self.children[p].append(j)
        self.pos = rest_positions(clip)
        # Every joint's descendants' points (joints and End Sites), for reaches and sizes.
        self.size = [1] * len(self.names)
        self.reach = [0.0] * len(self.names)
        pts: list[list[np.ndarray]] = [[self.pos[j]] for j in range(len(self.names))]
        for j in range(len(self.names)):
            if j in clip.end_sites:
                pts[j].append(self.pos[j] + clip.end_sites[j])
        for j in reversed(range(len(self.names))):
            self.reach[j] = float(max(np.linalg.norm(q - self.pos[j]) for q in pts[j]))
            p = self.parents[j]
            if p >= 0:
                self.size[p] += self.size[j]
                pts[p].extend(pts[j])
        allp = np.concatenate([np.stack(v) for v in pts if v])
        self.extent = float(np.linalg.norm(allp.max(0) - allp.min(0)))

    def index(self, name: str) -> int:
        return self.names.index(name)

    def path(self, a: int, b: int) -> list[int]:
        """Joints strictly between ancestor a and descendant b, parent first; None-safe."""
        out = []
        j = self.parents[b]
        while j >= 0 and j != a:
            out.append(j)
            j = self.parents[j]
        if j != a:
            raise ValueError("not an ancestor")
        return out[::-1]

    def is_ancestor(self, a: int, b: int) -> bool:
        j = b
        while j >= 0:
            if j == a:
                return True
            j = self.parents[j]
        return False

    def lca(self, a: int, b: int) -> int:
        anc = set()
        j = a
        while j >= 0:
            anc.add(j)
            j = self.parents[j]
        j = b
        while j not in anc:
            j = self.parents[j]
        return j

    def branches(self, j: int) -> list[int]:
        """Children of j, less the twist-like leaves (a leaf lying on the segment to a sibling)."""
        kids = self.children[j]
        out = []
        for c in kids:
            if not self.children[c] and len(kids) > 1:
                on_segment = False
                for o in kids:
                    if o == c:
                        continue
                    seg = self.pos[o] - self.pos[j]
                    L = float(np.linalg.norm(seg))
                    if L < 1e-9:
                        continue
                    t = float((self.pos[c] - self.pos[j]) @ seg) / L**2
                    off = np.linalg.norm(self.pos[c] - self.pos[j] - t * seg)
                    if -0.05 < t < 1.05 and off < 0.1 * L:
                        on_segment = True
                if on_segment:
                    continue
            out.append(c)
        return out

    def main_child(self, j: int) -> int | None:
        kids = self.branches(j)
        return max(kids, key=lambda c: (self.size[c], self.reach[c] + np.linalg.norm(self.pos[c] - self.pos[j]))) if kids else None

    def chain(self, j: int) -> list[int]:
        out = [j]
        while (c := self.main_child(out[-1])) is not None:
            out.append(c)
        return out

    def seg_after(self, j: int, nxt: int | None) -> float:
        if nxt is not None:
            return float(np.linalg.norm(self.pos[nxt] - self.pos[j]))
        e = self.clip.end_sites.get(j)
        return float(np.linalg.norm(e)) if e is not None else 0.0


# ------------------------------------------------------------------------ by names
def _read_names(tree: _Tree) -> dict:
    """Role -> joint index from the names (``"hips"``, ``("L", "upleg")``...), the root-most
    joint winning where two claim a role (``upperarm01``/``upperarm02``)."""
    parts = [split_name(n) for n in tree.names]
    words_by_side: dict[str | None, set[str]] = {}
    for p in parts:
        words_by_side.setdefault(p.side, set()).add(p.word)
    found: dict = {}
    rigify = any(p.word == "spine" and p.link > 0 for p in parts)
    for j, p in enumerate(parts):
        if p.link > 0 or any(w in p.word for w in _IGNORED_WORDS):
            continue
        w = p.word
        role = None
        if p.side is None:
            if rigify and w == "spine":
                role = "hips"
            else:
                for r, words in _CENTRE.items():
                    if w in words:
                        role = r
        else:
            side_words = words_by_side.get(p.side, set())
            if w == "shoulder":
                role = "upperarm" if ({"collar", "clavicle"} & side_words) else "clavicle"
            elif w == "foot" and "ankle" in side_words:
                role = "toe"
            elif w == "hand" and "wrist" in side_words:
                role = None  # SMPL's hand end: the wrist drives the hand
            elif w == "pelvis" and "hipjoint" in side_words:
                role = None
            else:
                for r, words in _SIDED.items():
                    if w in words:
                        role = r
                        break
            role = (p.side, role) if role else None
        if role is None:
            continue
        if role not in found or tree.is_ancestor(j, found[role]):
            found[role] = j
    if rigify and "head" not in found:  # Rigify's head is the last spine link (spine.006)
        links = [(p.link, j) for j, p in enumerate(parts) if p.word == "spine" and p.side is None]
        if len(links) >= 5:
            found["head"] = max(links)[1]
    return found


def _by_names(tree: _Tree) -> dict | None:
    f = _read_names(tree)
    need = ["hips", "head"] + [(s, r) for s in SIDES for r in ("upleg", "leg", "foot", "upperarm", "forearm", "hand")]
    if any(k not in f for k in need):
        return None
    hips = f["hips"]
    for s in SIDES:
        for r in ("upleg", "upperarm"):
            if not tree.is_ancestor(hips, f[(s, r)]):
                return None
    if not tree.is_ancestor(hips, f["head"]):
        return None
    chest = tree.lca(f[("L", "upperarm")], f[("R", "upperarm")])
    if not tree.is_ancestor(chest, f["head"]):
        return None
    out = {"hips": hips, "chest": chest, "head": f["head"], "head_end": f.get("head_end")}
    for s in SIDES:
        out[s] = {r: f.get((s, r)) for r in _SIDED}
    return out


# ------------------------------------------------------------------------ by structure
def _by_structure(tree: _Tree) -> dict:
    """The humanoid from the tree's shape alone (see the module doc). Raises BvhError when the
    tree is not a humanoid."""
    label = "not a humanoid skeleton"
    hips = next((j for j in range(len(tree.names)) if len(tree.branches(j)) >= 3), None)
    if hips is None:
        raise BvhError(f"{label}: no joint where a spine and two legs meet")
    kids = sorted(tree.branches(hips), key=lambda c: -tree.size[c])
    spine_root, others = kids[0], kids[1:]
    legs = sorted(others, key=lambda c: -(tree.reach[c] + np.linalg.norm(tree.pos[c] - tree.pos[hips])))[:2]
    if len(legs) < 2:
        raise BvhError(f"{label}: no legs (fewer than two chains leave the hips)")
    chest = None
    j = spine_root
    while j is not None:
        if len(tree.branches(j)) >= 3:
            chest = j
            break
        j = tree.main_child(j)
    if chest is None:
        raise BvhError(f"{label}: no chest (the spine does not split into two arms and a neck)")
    ckids = tree.branches(chest)
    # The neck reaches highest above the hips along the hips-to-chest direction.
    up = tree.pos[chest] - tree.pos[hips]
    if np.linalg.norm(up) < 1e-9:
        raise BvhError(f"{label}: the chest sits on the hips")
    up = up / np.linalg.norm(up)

    def top(c):
        sub = [k for k in range(len(tree.names)) if tree.is_ancestor(c, k)]
        return max(float((tree.pos[k] - tree.pos[chest]) @ up) for k in sub)

    neck_root = max(ckids, key=top)
    arms = sorted([c for c in ckids if c != neck_root], key=lambda c: -(tree.reach[c] + np.linalg.norm(tree.pos[c] - tree.pos[chest])))[:2]
    if len(arms) < 2:
        raise BvhError(f"{label}: no arms (fewer than two chains leave the chest)")
    # Head: the last joint of the neck chain that is not a zero-length end marker.
    nchain = tree.chain(neck_root)
    while len(nchain) > 1 and not tree.children[nchain[-1]] and tree.seg_after(nchain[-1], None) < 0.01 * tree.extent:
        nchain = nchain[:-1]
    head = nchain[-1]

    def leg_roles(root: int) -> dict:
        ch = tree.chain(root)
        if len(ch) < 3:
            raise BvhError(f"{label}: a leg has fewer than three joints")
        segs = [tree.seg_after(ch[k], ch[k + 1] if k + 1 < len(ch) else None) for k in range(len(ch))]
        k = max(range(len(ch) - 2), key=lambda i: segs[i] + segs[i + 1])  # thigh + shin
        r = {"upleg": ch[k], "leg": ch[k + 1], "foot": ch[k + 2]}
        if k > 0:
            r["hipbone"] = ch[k - 1]
        if k + 3 < len(ch):
            r["toe"] = ch[k + 3]
        return r

    def arm_roles(root: int) -> dict:
        ch = tree.chain(root)
        # The hand: the first joint, from the third on, where fingers branch, else the last.
        h = next((k for k in range(2, len(ch)) if len(tree.branches(ch[k])) >= 2), len(ch) - 1)
        if h < 2:
            raise BvhError(f"{label}: an arm has fewer than three joints")
        r = {"hand": ch[h], "forearm": ch[h - 1], "upperarm": ch[h - 2]}
        if h >= 3:
            r["clavicle"] = ch[h - 3]
        return r

    out = {"hips": hips, "chest": chest, "head": head, "head_end": None}
    lroles = [leg_roles(c) for c in legs]
    aroles = [arm_roles(c) for c in arms]
    # Sides: left = up x forward, forward from the toes (else the file's usual facing).
    feet = [tree.pos[r["toe"]] - tree.pos[r["foot"]] for r in lroles if "toe" in r]
    fwd = np.mean(feet, 0) if feet else None
    if fwd is not None:
        fwd = fwd - (fwd @ up) * up
    if fwd is None or np.linalg.norm(fwd) < 1e-9:
        u = _snap(up)
        fwd = np.array([0.0, -1.0, 0.0]) if abs(u[2]) > 0.5 else np.array([0.0, 0.0, 1.0])
    left = np.cross(up, fwd)
    first_left = lambda rs, key: (tree.pos[rs[0][key]] - tree.pos[rs[1][key]]) @ left > 0  # noqa: E731
    if not first_left(lroles, "upleg"):
        lroles = lroles[::-1]
    if not first_left(aroles, "upperarm"):
        aroles = aroles[::-1]
    for s, lr, ar in zip(SIDES, lroles, aroles):
        out[s] = {**{r: None for r in _SIDED}, **lr, **ar}
    return out


def _snap(v: np.ndarray) -> np.ndarray:
    """The signed coordinate axis nearest to v."""
    k = int(np.argmax(np.abs(v)))
    out = np.zeros(3)
    out[k] = np.sign(v[k]) or 1.0
    return out


def _axes(tree: _Tree, found: dict, snap_sides: bool = True) -> np.ndarray:
    """File -> Anny rotation: up from the feet to the chest, left from the right to the left
    upper arm, both snapped to coordinate axes (files use axis-aligned conventions; with
    ``snap_sides`` False the left is kept as measured, horizontal)."""
    feet = (tree.pos[found["L"]["foot"]] + tree.pos[found["R"]["foot"]]) / 2
    up = _snap(tree.pos[found["chest"]] - feet)
    side = tree.pos[found["L"]["upperarm"]] - tree.pos[found["R"]["upperarm"]]
    side = side - (side @ up) * up
    if np.linalg.norm(side) < 1e-9:
        side = tree.pos[found["L"]["upleg"]] - tree.pos[found["R"]["upleg"]]
        side = side - (side @ up) * up
    if np.linalg.norm(side) < 1e-9:
        raise BvhError("not a humanoid skeleton: its left and right sides coincide")
    left = _snap(side) if snap_sides else side / np.linalg.norm(side)
    fwd = np.cross(left, up)
    return np.stack([left, -fwd, up])


def face_rest_forward(clip: BvhClip) -> BvhClip:
    """A clip whose rest is a frame of its motion (a file without a rest pose) faces anywhere
    at rest; turn the rest about the up axis to the file's nearest axis-aligned facing (the
    motion compensated, world positions unchanged), so that the rest alignment does not
    twist the limbs to make up for the heading. Unchanged when the rest already faces so."""
    from humanfield.data.rig_variants import rerest

    tree = _Tree(clip)
    found = _by_names(tree) or _by_structure(tree)
    snapped, measured = _axes(tree, found), _axes(tree, found, snap_sides=False)
    R = snapped.T @ measured  # file -> file: the measured facing onto the snapped one
    if np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) < 1e-3:
        return clip
    return rerest(clip, {j: R for j in range(len(clip.names))})


# ------------------------------------------------------------------------ conventions
_CONVENTIONS = (
    ("anny", lambda ns: {"upperarm01.L", "lowerleg01.L", "spine05"} <= set(ns)),
    ("cmu", lambda ns: {"LHipJoint", "LeftUpLeg", "LowerBack", "LeftFingerBase"} <= set(ns)),
    ("mixamo", lambda ns: any(n.lower().startswith("mixamorig") for n in ns)),
    ("biped", lambda ns: any(re.match(r"bip\d+", n, re.I) for n in ns)),
    ("rigify", lambda ns: any(re.search(r"spine\.00\d", n) for n in ns)),
    ("smpl", lambda ns: any(split_name(n).word == "collar" for n in ns) and any(split_name(n).word == "knee" for n in ns)),
    ("unreal", lambda ns: any(re.search(r"(?:thigh|calf|upperarm)_[lr]$", n, re.I) for n in ns)),
    ("rokoko", lambda ns: any(split_name(n).word == "shin" for n in ns) and any(split_name(n).word == "thigh" for n in ns)),
    ("mixamo", lambda ns: any(split_name(n).word == "upleg" for n in ns) and any(split_name(n).word == "forearm" for n in ns)),
)


def convention(names: list[str]) -> str:
    """The naming convention the joint names look like (informational), or "unknown"."""
    return next((c for c, test in _CONVENTIONS if test(names)), "unknown")


def identify(clip: BvhClip) -> Humanoid:
    """Find the humanoid in a clip's skeleton: by name, else by structure (module doc).

    Raises :class:`~humanfield.data.mocap.BvhError` (one line) for a tree that is not a
    humanoid: no legs, no arms, no spine.
    """
    tree = _Tree(clip)
    found = _by_names(tree)
    method = "names"
    if found is None:
        found = _by_structure(tree)
        method = "structure"
    axes = _axes(tree, found)
    hips, chest, head = found["hips"], found["chest"], found["head"]
    spine = tree.path(hips, chest) + [chest] if chest != hips else []
    neck = tree.path(chest, head)
    limbs = {}
    on_spine = set(spine) | {hips}
    for s in SIDES:
        r = found[s]
        for k in ("upleg", "leg", "foot", "upperarm", "forearm", "hand"):
            if r.get(k) is None:
                raise BvhError(f"not a humanoid skeleton: no {'left' if s == 'L' else 'right'} {k}")
        hipbone = r.get("hipbone")
        if hipbone is None:  # an unnamed link between hips and thigh (CMU's LHipJoint)
            between = [j for j in tree.path(hips, r["upleg"]) if j not in on_spine]
            hipbone = between[-1] if between else None
        elif hipbone in on_spine or not (tree.is_ancestor(hips, hipbone) and tree.is_ancestor(hipbone, r["upleg"])):
            hipbone = None
        clav = r.get("clavicle")
        if clav is None or not tree.is_ancestor(chest, clav) or not tree.is_ancestor(clav, r["upperarm"]) or clav == chest:
            between = tree.path(chest, r["upperarm"]) if tree.is_ancestor(chest, r["upperarm"]) else []
            clav = between[-1] if between else None
        toe = r.get("toe")
        if toe is not None and not tree.is_ancestor(r["foot"], toe):
            toe = None
        if toe is None:
            c = tree.main_child(r["foot"])
            toe = c
        toe_end = r.get("toe_end")
        if toe is not None and (toe_end is None or not tree.is_ancestor(toe, toe_end)):
            c = tree.main_child(toe)
            toe_end = c if c is not None else (END_SITE if toe in clip.end_sites else None)
        limbs[s] = Limbs(
            upleg=tree.names[r["upleg"]], leg=tree.names[r["leg"]], foot=tree.names[r["foot"]],
            upperarm=tree.names[r["upperarm"]], forearm=tree.names[r["forearm"]], hand=tree.names[r["hand"]],
            hipbone=None if hipbone is None else tree.names[hipbone], toe=None if toe is None else tree.names[toe],
            toe_end=toe_end if toe_end in (None, END_SITE) else tree.names[toe_end],
            clavicle=None if clav is None else tree.names[clav],
        )  # fmt: skip
    head_end = found.get("head_end")
    if head_end is not None and not tree.is_ancestor(head, head_end):
        head_end = None
    if head_end is None:
        c = tree.main_child(head)
        head_end_name = tree.names[c] if c is not None else (END_SITE if head in clip.end_sites else None)
    else:
        head_end_name = tree.names[head_end]
    return Humanoid(
        hips=tree.names[hips], spine=tuple(tree.names[j] for j in spine), neck=tuple(tree.names[j] for j in neck),
        head=tree.names[head], head_end=head_end_name, limbs=limbs, axes=axes, method=method,
        convention=convention(tree.names),
    )  # fmt: skip


# ------------------------------------------------------------------------ to a SkeletonMap
def _groups(n_src: int, anny: tuple[str, ...], remainder_first: bool) -> list[tuple[int, tuple[str, ...]]]:
    """Spread Anny's bones over the source links: (source link index, Anny bones) per group.
    More links than bones: evenly chosen links (the last always), the others absorbed."""
    if n_src == 0:
        return []
    if n_src > len(anny):
        pick = [int(round(x)) for x in np.linspace(0, n_src - 1, len(anny))]
        return [(k, (b,)) for k, b in zip(pick, anny)]
    base, extra = divmod(len(anny), n_src)
    sizes = [base + (1 if (k < extra if remainder_first else k >= n_src - extra) else 0) for k in range(n_src)]
    out, i = [], 0
    for k, sz in enumerate(sizes):
        out.append((k, anny[i : i + sz]))
        i += sz
    return out


def skeleton_map(h: Humanoid) -> SkeletonMap:
    """The :class:`~humanfield.data.mocap.SkeletonMap` that drives Anny from a humanoid.

    Each chain takes its source joint's world rotation, aligned at rest from Anny's bone
    direction to the source bone's (towards the next mapped joint); the spine and neck links
    are spread over Anny's five spine and three neck bones (split evenly within a group).
    For the CMU/cgspeed skeleton this is :data:`~humanfield.data.mocap.CMU_SKELETON`."""
    bones: list[BoneMap] = []
    after_spine = h.neck[0] if h.neck else h.head
    spine_groups = _groups(len(h.spine), ANNY_SPINE, remainder_first=True)
    for g, (k, anny) in enumerate(spine_groups):
        nxt_src = h.spine[spine_groups[g + 1][0]] if g + 1 < len(spine_groups) else after_spine
        nxt_anny = spine_groups[g + 1][1][0] if g + 1 < len(spine_groups) else "neck01"
        bones.append(BoneMap(anny, h.spine[k], nxt_src, nxt_anny, split=len(anny) > 1))
    neck_groups = _groups(len(h.neck), ANNY_NECK, remainder_first=False)
    for g, (k, anny) in enumerate(neck_groups):
        nxt_src = h.neck[neck_groups[g + 1][0]] if g + 1 < len(neck_groups) else h.head
        nxt_anny = neck_groups[g + 1][1][0] if g + 1 < len(neck_groups) else "head"
        bones.append(BoneMap(anny, h.neck[k], nxt_src, nxt_anny, split=len(anny) > 1))
    # Anny's rest head looks straight ahead: the head takes its own alignment to the vertical.
    bones.append(BoneMap(("head",), h.head, h.head_end, anny_dir=(0.0, 0.0, 1.0) if h.head_end else None))
    for s, limb in h.limbs.items():
        if limb.hipbone:
            bones.append(BoneMap((f"pelvis.{s}",), limb.hipbone))
        bones.append(BoneMap((f"upperleg01.{s}",), limb.upleg, limb.leg, f"lowerleg01.{s}"))
        bones.append(BoneMap((f"lowerleg01.{s}",), limb.leg, limb.foot, f"foot.{s}"))
        bones.append(BoneMap((f"foot.{s}",), limb.foot, limb.toe, f"toe3-1.{s}" if limb.toe else None))
        if limb.toe:
            bones += [BoneMap((f"toe{k}-1.{s}",), limb.toe) for k in range(1, 6)]
        if limb.clavicle:
            bones.append(BoneMap((f"clavicle.{s}", f"shoulder01.{s}"), limb.clavicle, limb.upperarm, f"upperarm01.{s}"))
        bones.append(BoneMap((f"upperarm01.{s}",), limb.upperarm, limb.forearm, f"lowerarm01.{s}"))
        bones.append(BoneMap((f"lowerarm01.{s}",), limb.forearm, limb.hand, f"wrist.{s}"))
        bones.append(BoneMap((f"wrist.{s}",), limb.hand))
    return SkeletonMap(root=h.hips, bones=tuple(bones), leg=(h.limbs["L"].upleg, h.limbs["L"].foot), axes=h.axes.copy())


# ------------------------------------------------------------------------ what was found
UNITS = (("metres", 1.0), ("centimetres", 0.01), ("millimetres", 0.001), ("inches", 0.0254),
         ("CMU units (0.0564 m)", 0.0564444))  # fmt: skip
TYPICAL_JOINT_HEIGHT_M = 1.45  # toe to head joint-top of an adult skeleton (no soles, no skull)


@dataclasses.dataclass
class RigReport:
    """What :func:`describe` found (``lines()`` for ``mocap import --report``).

    Attributes:
        convention, method: see :class:`Humanoid`.
        mapping: (source joint, Anny bones) per driven chain.
        absorbed: source joints that drive nothing (twist bones, fingers, extra links).
        units, metres_per_unit: the unit guessed from the skeleton's height.
        height_m: the rest skeleton's height in that unit (toes to head end), metres.
        arm_angles: (left, right) upper arms' angle below the horizontal at rest, degrees.
        rest: "T-pose", "A-pose" or a description of the arm angle.
        up, forward: the file's up and facing axes ("+Y", "+Z", ...).
        rest_source: where the rest pose came from (the clip's ``rest_source``).
    """

    convention: str
    method: str
    mapping: list
    absorbed: list
    units: str
    metres_per_unit: float
    height_m: float
    arm_angles: tuple[float, float]
    rest: str
    up: str
    forward: str
    rest_source: str = ""

    def lines(self) -> list[str]:
        out = [f"skeleton: {self.convention} names" + (" (joints found by name)" if self.method == "names" else " (joints found by the tree's structure)"),
               f"units: {self.units} (a skeleton {self.height_m:.2f} m tall), up {self.up}, facing {self.forward}",
               f"rest pose: {self.rest} (arms {self.arm_angles[0]:.0f} and {self.arm_angles[1]:.0f} deg below horizontal), from {self.rest_source}"]  # fmt: skip
        out += [f"  {src:<28s} -> {', '.join(bones)}" for src, bones in self.mapping]
        if self.absorbed:
            out.append(f"  absorbed (drive nothing): {', '.join(self.absorbed)}")
        return out

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _axis_name(v: np.ndarray) -> str:
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] > 0 else "-") + "XYZ"[k]


def describe(clip: BvhClip, h: Humanoid, skeleton: SkeletonMap | None = None) -> RigReport:
    """Units, height, rest pose and the joint mapping of a clip's humanoid."""
    skeleton = skeleton or skeleton_map(h)
    tree = _Tree(clip)
    up_file = h.axes[2]
    pts = [tree.pos] + [tree.pos[[j]] + e for j, e in clip.end_sites.items()]
    heights = np.concatenate(pts) @ up_file
    height = float(heights.max() - heights.min())
    units, mpu = min(UNITS, key=lambda u: abs(np.log(max(height * u[1], 1e-12) / TYPICAL_JOINT_HEIGHT_M)))
    angles = []
    for s in SIDES:
        limb = h.limbs[s]
        d = tree.pos[tree.index(limb.forearm)] - tree.pos[tree.index(limb.upperarm)]
        angles.append(0.0 + float(np.degrees(np.arcsin(np.clip(-(d @ up_file) / max(np.linalg.norm(d), 1e-12), -1, 1)))))
    a = float(np.mean(angles))
    rest = "T-pose" if abs(a) < 15 else "A-pose" if a < 60 else "arms down" if a >= 60 else "arms raised"
    used = {m.source for m in skeleton.bones} | {skeleton.root}
    grouped: dict[str, list[str]] = {}
    for m in skeleton.bones:
        grouped.setdefault(m.source, []).extend(m.bones)
    mapping = [(src, bones) for src, bones in grouped.items()]
    absorbed = [n for n in clip.names if n not in used]
    return RigReport(convention=h.convention, method=h.method, mapping=mapping, absorbed=absorbed, units=units,
                     metres_per_unit=mpu, height_m=height * mpu, arm_angles=(angles[0], angles[1]), rest=rest,
                     up=_axis_name(up_file), forward=_axis_name(-h.axes[1]), rest_source=clip.rest_source)  # fmt: skip


def plan(clip: BvhClip, model) -> tuple[SkeletonMap, RigReport]:
    """The skeleton map for a clip (as :func:`~humanfield.data.mocap.detect_skeleton`) and the
    report of what was found."""
    from humanfield.data.bvh import anny_skeleton_map

    if {"root", *model.joint_names} <= set(clip.names):
        sk = anny_skeleton_map(model)
        tree = _Tree(clip)
        found = {"chest": tree.index("spine01"), "L": {"foot": tree.index("foot.L"), "upperarm": tree.index("upperarm01.L"),
                 "upleg": tree.index("upperleg01.L")}, "R": {"foot": tree.index("foot.R"), "upperarm": tree.index("upperarm01.R"),
                 "upleg": tree.index("upperleg01.R")}}  # fmt: skip
        limbs = {s: Limbs(upleg=f"upperleg01.{s}", leg=f"lowerleg01.{s}", foot=f"foot.{s}", upperarm=f"upperarm01.{s}",
                          forearm=f"lowerarm01.{s}", hand=f"wrist.{s}") for s in SIDES}  # fmt: skip
        h = Humanoid(hips="root", spine=ANNY_SPINE, neck=ANNY_NECK, head="head", head_end=None, limbs=limbs,
                     axes=_axes(tree, found), method="names", convention="anny")  # fmt: skip
        return sk, describe(clip, h, sk)
    h = identify(clip)
    sk = skeleton_map(h)
    return sk, describe(clip, h, sk)
