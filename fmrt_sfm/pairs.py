"""Image lists and pair selection: exhaustive, sequential, retrieval, pairs file, covisibility.

Pairs are lists of ``(name0, name1)`` with names relative to the image root ("/"-separated).
A pair and its reverse are the same pair (the first one given is kept); self-pairs are dropped.

Pair specs (the ``--pairs`` argument of ``fmrt-sfm match``), parsed by :func:`pairs_from_spec`:

=============================  =================================================================
``exhaustive``                 every unordered pair
``sequential:K[:P]``           each image with the next K (sorted names); with P, also every
                               P-th image with every other P-th image (loop-closure pairs)
``retrieval:K``                each image with its K most similar images by a global
                               descriptor (VLAD of RootSIFT, vocabulary learnt on the images
                               themselves: nothing is downloaded)
``file:PATH``                  an hloc/COLMAP pairs file, "name0 name1" per line
``covisibility:MODEL[:K]``     for each image of a COLMAP model (pycolmap Reconstruction
                               folder), the K (default 20) images sharing most 3D points
=============================  =================================================================
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np

from .log import logger
from .errors import UserError
from .image import IMAGE_EXTENSIONS, natural_key, walk_images
from .io.atomic import write_text_atomic
from .io.text import read_lines

Pair = Tuple[str, str]
# `reconstruct --pairs auto`: exhaustive up to this many images, else retrieval with this K
AUTO_EXHAUSTIVE_MAX = 40
AUTO_RETRIEVAL_K = 20
PathLike = Union[str, Path]



class PairsError(UserError, ValueError):
    """A pair spec, pairs file or image list that cannot be used as given."""


_natural_key = natural_key


def list_images(image_dir: PathLike, follow_links: bool = False, recursive: bool = True,
                allow_empty: bool = False) -> List[str]:
    """All image files under ``image_dir`` (:func:`fmrt_sfm.image.walk_images`: hidden files
    skipped, symlink loops cut, links leading outside ``image_dir`` skipped unless
    ``follow_links``; sub-folders too unless not ``recursive``), as relative POSIX names in natural
    order — the project's one image listing (callers that need paths join them to ``image_dir``).
    A missing folder is an error, and so is one without images unless ``allow_empty``."""
    root = Path(image_dir)
    if not root.is_dir():
        raise PairsError(f"{root}: image folder not found; pass the folder that holds the images")
    names, skipped = walk_images(root, recursive=recursive, follow_links=follow_links)
    loops = [n for n, why in skipped if why == "loop"]
    outside = [n for n, why in skipped if why == "outside"]
    if loops:
        logger.warning("%s: skipped %d symlinked folder(s) that lead back into folders already listed: %s",
                       root, len(loops), _some(loops))
    if outside:
        logger.warning("%s: skipped %d symbolic link(s) that lead outside the image folder: %s (pass "
                       "--follow-links to follow them)", root, len(outside), _some(outside))
    if not names and not allow_empty:
        raise PairsError(f"{root}: no images found (looked for {', '.join(IMAGE_EXTENSIONS)} in it"
                         f"{' and its sub-folders' if recursive else ''}"
                         f"{'; links leading outside it were skipped' if outside else ''}); point "
                         f"--images at the image root")
    return names


def _some(names: Sequence[str], k: int = 5) -> str:
    return ", ".join(names[:k]) + (" …" if len(names) > k else "")


def unique_pairs(pairs: Iterable[Pair]) -> List[Pair]:
    """Drop self-pairs and repeats (a pair and its reverse count once; first kept), keep order."""
    seen, out, n_self = set(), [], 0
    for a, b in pairs:
        if a == b:
            n_self += 1
            continue
        key = (a, b) if a < b else (b, a)
        if key in seen:
            continue
        seen.add(key)
        out.append((a, b))
    if n_self:
        logger.warning("dropped %d pair(s) of an image with itself", n_self)
    return out


def pairs_exhaustive(names: Sequence[str]) -> List[Pair]:
    """Every unordered pair, (i, j) with i < j in the given order."""
    return [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, len(names))]


def pairs_sequential(names: Sequence[str], window: int, loop_period: int = 0) -> List[Pair]:
    """Each image with the next ``window`` images (names in natural sort order). With
    ``loop_period`` P > 0, the images 0, P, 2P, ... are also paired with each other, so that a
    trajectory returning to its start gets loop-closure pairs."""
    if window < 1:
        raise PairsError(f"sequential window must be ≥ 1, got {window}")
    if loop_period < 0:
        raise PairsError(f"sequential loop period must be ≥ 0, got {loop_period}")
    names = sorted(names, key=_natural_key)
    pairs = [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, min(i + 1 + window, len(names)))]
    if loop_period:
        keys = names[::loop_period]
        pairs += pairs_exhaustive(keys)
    return unique_pairs(pairs)


_TRAILING_NUMBER = re.compile(r"^(.*?)(\d+)(\D*)$")


def is_sequence(names: Sequence[str], max_gap: int = 3) -> bool:
    """Whether the names number the frames of one capture: in every folder, the stems share one
    prefix and suffix around a number that rises in steps of at most ``max_gap`` (video frames,
    ``IMG_0412.JPG, IMG_0413.JPG, …``, a numbered walk). Consecutive names are then neighbours."""
    groups: Dict[Tuple[str, str, str], List[int]] = {}
    for n in names:
        folder, _, base = n.rpartition("/")
        m = _TRAILING_NUMBER.match(base.rsplit(".", 1)[0])
        if m is None:
            return False
        groups.setdefault((folder, m.group(1), m.group(3)), []).append(int(m.group(2)))
    if not names or len(groups) > max(1, len({n.rpartition("/")[0] for n in names})):
        return False  # several naming patterns in one folder: not one capture
    for nums in groups.values():
        nums = sorted(nums)
        if len(nums) >= 2 and max(b - a for a, b in zip(nums, nums[1:])) > max_gap:
            return False
    return True


# `--pairs auto` for a matcher whose cost is per pair (detector-free: the network runs on every pair):
# a budget of pairs per photo instead of every pair (docs/design.md, "Pairs for a per-pair matcher")
AUTO_PER_PAIR_EXHAUSTIVE_MAX = 10  # up to this many photos every pair is matched (≤ 45 pairs)
AUTO_SEQUENTIAL = 5  # a sequence: each frame with the next K ...
AUTO_SEQUENCE_RETRIEVAL = 5  # ... and its R most similar frames (loop closures, crossings)
AUTO_COLLECTION_RETRIEVAL = 10  # an unordered collection: each photo with its K most similar


def auto_spec(names: Sequence[str], per_pair: bool, exhaustive_max: int = AUTO_EXHAUSTIVE_MAX) -> str:
    """The pair spec ``--pairs auto`` stands for. A per-image matcher (SIFT: pairs are nearly
    free): every pair up to ``exhaustive_max`` photos, else retrieval:20. A per-pair matcher:
    every pair up to :data:`AUTO_PER_PAIR_EXHAUSTIVE_MAX` photos; a sequence (:func:`is_sequence`)
    its neighbours plus retrieval; otherwise retrieval."""
    n = len(names)
    if not per_pair:
        return "exhaustive" if n <= exhaustive_max else f"retrieval:{AUTO_RETRIEVAL_K}"
    if n <= AUTO_PER_PAIR_EXHAUSTIVE_MAX:
        return "exhaustive"
    if is_sequence(names):
        return f"sequential:{AUTO_SEQUENTIAL}+retrieval:{AUTO_SEQUENCE_RETRIEVAL}"
    return f"retrieval:{AUTO_COLLECTION_RETRIEVAL}"


def read_pairs_file(path: PathLike) -> List[Pair]:
    """An hloc/COLMAP pairs file: "name0 name1" per line; blank lines and '#' comments skipped.
    Extra columns are not allowed, so a name with a space is reported, not split silently."""
    path = Path(path)
    if not path.is_file():
        raise PairsError(f"{path}: pairs file not found")
    pairs = []
    try:
        lines = read_lines(path, "pairs file")
    except UserError as e:
        raise PairsError(str(e)) from None
    for i, line in enumerate(lines, 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 2:
            raise PairsError(f"{path}:{i}: expected 'name0 name1' (two names separated by one space), got "
                             f"{len(parts)} fields in {s!r}; image names with spaces are not supported in "
                             f"pairs files: rename those images")
        pairs.append((parts[0], parts[1]))
    if not pairs:
        raise PairsError(f"{path}: no pairs in file")
    return unique_pairs(pairs)


def write_pairs_file(path: PathLike, pairs: Iterable[Pair]) -> Path:
    """Write "name0 name1" lines atomically."""
    return write_text_atomic(path, "".join(f"{a} {b}\n" for a, b in pairs))


def pairs_from_covisibility(model: Union[PathLike, "pycolmap.Reconstruction"], num_matched: int = 20, min_shared: int = 1
                            ) -> List[Pair]:
    """For each registered image of a COLMAP model, the ``num_matched`` images that observe most of
    the same 3D points (at least ``min_shared``), hloc's ``pairs_from_covisibility``."""
    from .io.colmap_model import read_model

    if isinstance(model, (str, Path)):
        p = Path(model)
        if not p.is_dir():
            raise PairsError(f"{p}: COLMAP model folder not found (expected cameras/images/points3D .bin or .txt)")
        rec = read_model(p, PairsError)  # every file checked before pycolmap trusts its counts
    else:
        rec = model
    point_images: Dict[int, List[int]] = {}
    for pid, pt in rec.points3D.items():
        point_images[pid] = sorted({el.image_id for el in pt.track.elements})
    names = {iid: im.name for iid, im in rec.images.items()}
    pairs = []
    for iid in sorted(rec.images, key=lambda i: _natural_key(names[i])):
        im = rec.images[iid]
        counts: Dict[int, int] = {}
        for p2d in im.points2D:
            if p2d.has_point3D():
                for other in point_images.get(p2d.point3D_id, ()):
                    if other != iid:
                        counts[other] = counts.get(other, 0) + 1
        ranked = sorted(((c, names[o]) for o, c in counts.items() if c >= min_shared), key=lambda t: (-t[0], t[1]))
        pairs += [(names[iid], n) for _, n in ranked[:num_matched]]
    if not pairs:
        raise PairsError("covisibility: the model has no images sharing 3D points")
    return unique_pairs(pairs)


# -- retrieval ---------------------------------------------------------------------------------
def _kmeans(x: np.ndarray, k: int, iters: int = 20, seed: int = 0) -> np.ndarray:
    """Deterministic k-means++ / Lloyd on rows of x (float32)."""
    rng = np.random.default_rng(seed)
    n = len(x)
    k = min(k, n)
    centres = [x[rng.integers(n)]]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else np.full(n, 1 / n)
        centres.append(x[rng.choice(n, p=p)])
        d2 = np.minimum(d2, ((x - centres[-1]) ** 2).sum(1))
    c = np.stack(centres).astype(np.float32)
    for _ in range(iters):
        assign = (x @ c.T * -2 + (c ** 2).sum(1)[None]).argmin(1)
        for j in range(k):
            m = assign == j
            if m.any():
                c[j] = x[m].mean(0)
    return c


def _rootsift(image_path: Path, resize_max: int, max_features: int) -> np.ndarray:
    from .image import read_image

    img = read_image(image_path, grayscale=True)
    h, w = img.shape
    if max(h, w) > resize_max:
        s = resize_max / max(h, w)
        img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    sift = cv2.SIFT_create(nfeatures=max_features)
    _, desc = sift.detectAndCompute(img, None)
    if desc is None:
        return np.zeros((0, 128), np.float32)
    desc = desc / np.maximum(desc.sum(1, keepdims=True), 1e-8)  # RootSIFT: L1, then sqrt
    desc = np.sqrt(desc).astype(np.float32)
    # OpenCV's multi-threaded detector may list keypoints in any order: sort, so that the
    # vocabulary (sampled from the pooled descriptors) is the same on every run
    return desc[np.lexsort(desc.T[::-1])]


def vlad_descriptors(image_dir: PathLike, names: Sequence[str], num_words: int = 64, resize_max: int = 640,
                     max_features: int = 1500, seed: int = 0, progress=None) -> np.ndarray:
    """Global descriptors (len(names) × num_words·128, unit L2): VLAD of RootSIFT with
    intra-normalisation and signed square root (Arandjelović & Zisserman 2013). The vocabulary
    is k-means on descriptors of the images themselves, so nothing is downloaded."""
    root = Path(image_dir)
    it = progress(names, desc="retrieval descriptors") if progress else names
    local = [_rootsift(root / n, resize_max, max_features) for n in it]
    pool = np.concatenate([d for d in local if len(d)] or [np.zeros((0, 128), np.float32)])
    if len(pool) < num_words:
        raise PairsError(f"{root}: too few SIFT features ({len(pool)}) for retrieval; use exhaustive or sequential pairs")
    rng = np.random.default_rng(seed)
    sample = pool[rng.choice(len(pool), size=min(len(pool), 100_000), replace=False)]
    words = _kmeans(sample, num_words, seed=seed)
    out = np.zeros((len(names), num_words * 128), np.float32)
    for i, d in enumerate(local):
        if not len(d):
            continue
        assign = (d @ words.T * -2 + (words ** 2).sum(1)[None]).argmin(1)
        v = np.zeros((num_words, 128), np.float32)
        np.add.at(v, assign, d - words[assign])
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)  # intra-normalisation
        v = np.sign(v) * np.sqrt(np.abs(v))
        v = v.reshape(-1)
        out[i] = v / max(np.linalg.norm(v), 1e-12)
    return out


def pairs_from_retrieval(image_dir: PathLike, names: Sequence[str], num_matched: int,
                         query_names: Optional[Sequence[str]] = None, descriptors: Optional[np.ndarray] = None,
                         progress=None, **vlad_options) -> List[Pair]:
    """Each query (default: every image) with its ``num_matched`` most similar other images.

    ``names`` is the database; queries must be among ``names``. ``descriptors`` (one row per
    name) may be given to skip computing them.
    """
    if num_matched < 1:
        raise PairsError(f"retrieval: K must be ≥ 1, got {num_matched}")
    names = list(names)
    desc = descriptors if descriptors is not None else vlad_descriptors(image_dir, names, progress=progress,
                                                                        **vlad_options)
    sim = desc @ desc.T
    np.fill_diagonal(sim, -np.inf)
    index = {n: i for i, n in enumerate(names)}
    queries = list(query_names) if query_names is not None else names
    pairs = []
    for q in queries:
        if q not in index:
            raise PairsError(f"retrieval: query {q!r} is not among the images")
        row = sim[index[q]]
        order = np.argsort(-row, kind="stable")[:num_matched]
        pairs += [(q, names[j]) for j in order if np.isfinite(row[j])]
    return unique_pairs(pairs)


# -- specs -------------------------------------------------------------------------------------
SPEC_HELP = ("exhaustive | sequential:K[:P] (next K images, plus loop-closure pairs among every P-th) | "
             "retrieval:K (K most similar images by a VLAD-of-RootSIFT global descriptor) | "
             "file:PATH (hloc pairs file) | covisibility:MODEL_DIR[:K] (COLMAP model, K most covisible, default 20) "
             "| SPEC+SPEC (the union, e.g. sequential:5+retrieval:5)")


def _int(s: str, spec: str) -> int:
    try:
        return int(s)
    except ValueError:
        raise PairsError(f"--pairs {spec!r}: {s!r} is not an integer ({SPEC_HELP})") from None


def kind_of(spec: str) -> str:
    """The kind of a pair spec: exhaustive, sequential, retrieval, file (also a plain existing
    path) or covisibility; "" when it is none of them."""
    kind = spec.partition(":")[0]
    if kind in ("exhaustive", "sequential", "retrieval", "file", "covisibility"):
        return kind
    return "file" if Path(spec).is_file() else ""


def pairs_from_spec(spec: str, image_dir: PathLike, names: Optional[Sequence[str]] = None, progress=None
                    ) -> List[Pair]:
    """Pairs for a spec string (see the module docstring) over the images of ``image_dir``. A plain
    path to an existing file is read as a pairs file (hloc's habit: ``--pairs pairs.txt``). Specs
    joined by ``+`` give the union of their pairs (``sequential:5+retrieval:5``)."""
    if "+" in spec and not Path(spec).is_file():
        parts = spec.split("+")
        if all(kind_of(p) in ("exhaustive", "sequential", "retrieval", "covisibility") for p in parts):
            if names is None:
                names = list_images(image_dir)
            return unique_pairs(p for part in parts for p in pairs_from_spec(part, image_dir, names, progress))
    if kind_of(spec) == "file" and not spec.startswith("file:"):
        return read_pairs_file(spec)
    kind, _, arg = spec.partition(":")
    if kind in ("exhaustive", "sequential", "retrieval") and names is None:
        names = list_images(image_dir)
    if kind == "exhaustive" and not arg:
        return pairs_exhaustive(list(names))
    if kind == "sequential" and arg:
        parts = arg.split(":")
        if len(parts) > 2:
            raise PairsError(f"--pairs {spec!r}: expected sequential:K or sequential:K:P")
        return pairs_sequential(list(names), _int(parts[0], spec), _int(parts[1], spec) if len(parts) > 1 else 0)
    if kind == "retrieval" and arg:
        return pairs_from_retrieval(image_dir, list(names), _int(arg, spec), progress=progress)
    if kind == "file" and arg:
        return read_pairs_file(arg)
    if kind == "covisibility" and arg:
        path, k = arg, 20
        m = re.match(r"^(.*):(\d+)$", arg)
        if m and not Path(arg).exists():
            path, k = m.group(1), int(m.group(2))
        return pairs_from_covisibility(path, k)
    raise PairsError(f"--pairs {spec!r}: unknown pair spec; use {SPEC_HELP}")


def check_pairs(pairs: Sequence[Pair], image_dir: PathLike, names: Optional[Iterable[str]] = None,
                source: str = "pairs", follow_links: bool = False, link_roots: Sequence[PathLike] = ()) -> None:
    """Every name must be an image under ``image_dir`` and free of whitespace (pairs files cannot
    hold it); raises one PairsError naming the first offender. Unless ``follow_links``, a name
    whose file lies outside ``image_dir`` (and ``link_roots``) once its links are resolved is
    refused too."""
    from .image import resolves_inside

    known = set(names) if names is not None else None
    root = Path(image_dir)
    inside = [root, *link_roots]
    missing: List[str] = []
    for n in sorted({n for pair in pairs for n in pair}):
        if re.search(r"\s", n):
            raise PairsError(f"{root / n}: image names with spaces are not supported (hloc/COLMAP pairs files "
                             f"split on spaces); rename the image")
        parts = n.split("/")
        if n.startswith("/") or "\\" in n or any(p in ("", ".", "..") for p in parts):
            raise PairsError(f"{source}: image name {n!r} is not a path relative to the image root with '/' "
                             f"separators; fix the pairs")
        if (known is not None and n not in known) or (known is None and not (root / n).is_file()):
            missing.append(n)
        elif not follow_links and not resolves_inside(root / n, inside):
            raise PairsError(f"{root / n}: leads outside {root} through a symbolic link; pass --follow-links to "
                             f"match it anyway, or copy the image into the folder")
    if missing:
        uniq = sorted(set(missing))
        raise PairsError(f"{source} names {len(uniq)} image(s) not found under {root}, e.g. {uniq[0]!r}; "
                         f"fix the pairs or point --images at the right image root")
    if not pairs:
        raise PairsError(f"{source}: no pairs to match (need at least two images)")
    from .io.h5 import pair_key

    keys: Dict[str, Pair] = {}
    for a, b in pairs:
        k = pair_key(a, b)
        if k in keys and keys[k] != (a, b):
            raise PairsError(f"{source}: pairs {keys[k]} and {(a, b)} have the same matches.h5 key {k!r} "
                             f"(hloc replaces '/' by '-' in names); rename one of the images")
        keys[k] = (a, b)
