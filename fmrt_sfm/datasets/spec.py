"""Machine-readable dataset specs (datasets_spec/<format>.json) and the check that validates a root.

A spec describes one on-disk format: its layouts (alternatives, each with ``detect`` globs), the
files and folders each layout needs (``entries``, nested for per-scene / per-sequence folders),
each file's content format (``format`` + ``params``, validated by a function of
:data:`VALIDATORS`), units and conventions as prose, reader options, and cross-file ``rules``
(implemented by the reader module's ``RULES`` dict, e.g. "every image named in a pairs file
exists"). See datasets_spec/README.md for the schema.

:func:`check` returns the list of :class:`Problem` (file + what is wrong); empty means valid.
"""
from __future__ import annotations

import importlib
import json
import os
import sys
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import cv2
import numpy as np

from ..log import logger
from .common import DatasetError, Problem, as_str_list, check_homography, check_rigid, read_matrix_text

DEFAULT_MAX_DECODE = 50  # per entry: how many heavy files (images, depth, .mat) are decoded by default


def spec_dir() -> Path:
    """Folder holding the <format>.json specs: $FMRT_DATASETS_SPEC, the source tree's datasets_spec/
    (editable installs), or <prefix>/share/fmrt-sfm/datasets_spec (where a wheel install puts it)."""
    env = os.environ.get("FMRT_DATASETS_SPEC")
    cands = [Path(env)] if env else []
    cands += [Path(__file__).resolve().parents[2] / "datasets_spec",
              Path(sys.prefix) / "share" / "fmrt-sfm" / "datasets_spec"]
    for c in cands:
        if (c / "README.md").is_file():
            return c
    raise DatasetError(f"{cands[0]}: dataset spec folder not found; set FMRT_DATASETS_SPEC to the "
                       "datasets_spec/ folder of the fmrt-sfm source tree")


def list_formats() -> List[str]:
    return sorted(p.stem for p in spec_dir().glob("*.json"))


def load_spec(fmt: str) -> Dict[str, Any]:
    path = spec_dir() / f"{fmt}.json"
    if not path.is_file():
        raise DatasetError(f"{path}: no spec for dataset format {fmt!r}; known formats: {', '.join(list_formats())}")
    try:
        spec = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: invalid JSON ({e})") from e
    if spec.get("format") != fmt:
        raise DatasetError(f"{path}: 'format' field is {spec.get('format')!r}, expected {fmt!r}")
    return spec


# --------------------------------------------------------------------------- content validators
# fn(path: Path, params: dict) -> None, raising DatasetError(f"{path}: ...") when malformed.

def _v_image(path: Path, p: Dict[str, Any]) -> None:
    from .common import load_image

    img = load_image(path)
    if "size" in p and [img.shape[1], img.shape[0]] != list(p["size"]):
        raise DatasetError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, spec requires {p['size'][0]}x{p['size'][1]}")


def _v_matrix_text(path: Path, p: Dict[str, Any]) -> None:
    lines = p.get("lines")
    M = read_matrix_text(path, tuple(p.get("shape", (3, 3))), lines=range(lines[0], lines[1] + 1) if lines else None,
                         what=p.get("what", "matrix"))
    if p.get("homography"):
        check_homography(M, str(path))
    if p.get("rigid"):
        check_rigid(M, str(path))
    if p.get("intrinsics"):
        from .common import check_K

        check_K(M, str(path))


def _v_png16(path: Path, p: Dict[str, Any]) -> None:
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise DatasetError(f"{path}: cannot decode depth PNG; replace the file")
    if d.dtype != np.uint16 or d.ndim != 2:
        raise DatasetError(f"{path}: depth PNG must be single-channel 16-bit, got {d.dtype} with shape {d.shape}")
    if "size" in p and [d.shape[1], d.shape[0]] != list(p["size"]):
        raise DatasetError(f"{path}: depth is {d.shape[1]}x{d.shape[0]}, spec requires {p['size'][0]}x{p['size'][1]}")


def _v_h5(path: Path, p: Dict[str, Any]) -> None:
    from .megadepth import read_depth_h5

    read_depth_h5(path, p.get("dataset", "depth"))


def _v_npz(path: Path, p: Dict[str, Any]) -> None:
    from .safe_pickle import load_npz_or_pickle

    d = load_npz_or_pickle(path)
    missing = [k for k in p.get("keys", []) if k not in d]
    if missing:
        raise DatasetError(f"{path}: missing keys {missing} (has {sorted(d)})")
    for k, rule in p.get("arrays", {}).items():
        if k not in d:
            continue
        a = np.asarray(d[k])
        if "ndim" in rule and a.ndim != rule["ndim"]:
            raise DatasetError(f"{path}: array {k!r} must be {rule['ndim']}-D, got shape {a.shape}")
        if "last_dim" in rule and (a.ndim == 0 or a.shape[-1] != rule["last_dim"]):
            raise DatasetError(f"{path}: array {k!r} must have last dimension {rule['last_dim']}, got shape {a.shape}")
        if rule.get("kind") and a.dtype.kind not in rule["kind"]:
            raise DatasetError(f"{path}: array {k!r} must have dtype kind {rule['kind']!r}, got {a.dtype}")


def _v_text_table(path: Path, p: Dict[str, Any]) -> None:
    """Whitespace tables: ``tokens`` (exact count per row) or ``min_tokens``, ``numeric_from`` (index
    from which tokens must be finite numbers), ``comment`` prefix, ``skip_header`` lines, ``min_rows``."""
    try:
        lines = path.read_text().splitlines()
    except (UnicodeDecodeError, OSError) as e:
        raise DatasetError(f"{path}: cannot read as text ({e})") from e
    rows = 0
    comment = p.get("comment", "#")
    for n, line in enumerate(lines[p.get("skip_header", 0):], 1 + p.get("skip_header", 0)):
        s = line.strip()
        if not s or (comment and s.startswith(comment)):
            continue
        tok = s.split()
        want = p.get("tokens")
        if want is not None and len(tok) not in as_int_list(want):
            raise DatasetError(f"{path}:{n}: expected {want} fields, found {len(tok)}")
        if len(tok) < p.get("min_tokens", 0):
            raise DatasetError(f"{path}:{n}: expected at least {p['min_tokens']} fields, found {len(tok)}")
        k0 = p.get("numeric_from")
        if k0 is not None:
            k1 = p.get("numeric_to", len(tok))
            try:
                vals = np.array([float(t) for t in tok[k0:k1]])
            except ValueError:
                raise DatasetError(f"{path}:{n}: fields {k0 + 1}.. must be numbers, got {' '.join(tok[k0:k1])[:80]!r}")
            if not np.all(np.isfinite(vals)):
                raise DatasetError(f"{path}:{n}: NaN or infinite value")
        rows += 1
    if rows < p.get("min_rows", 1):
        raise DatasetError(f"{path}: expected at least {p.get('min_rows', 1)} data line(s), found {rows}")


def as_int_list(x) -> List[int]:
    return [x] if isinstance(x, int) else list(x)


def _v_mat(path: Path, p: Dict[str, Any]) -> None:
    from .matfile import loadmat

    rules = p.get("variables", {})
    m = loadmat(path, list(rules))
    for name, rule in rules.items():
        a = m[name]
        if not isinstance(a, np.ndarray):
            raise DatasetError(f"{path}: variable {name!r} must be a numeric array")
        if "ndim" in rule and a.ndim != rule["ndim"]:
            raise DatasetError(f"{path}: variable {name!r} must be {rule['ndim']}-D, got shape {a.shape}")
        if "last_dim" in rule and a.shape[-1] != rule["last_dim"]:
            raise DatasetError(f"{path}: variable {name!r} must be H×W×{rule['last_dim']}, got shape {a.shape}")


def _v_colmap_model(path: Path, p: Dict[str, Any]) -> None:
    from .colmap import read_model

    read_model(path)


def _v_any(path: Path, p: Dict[str, Any]) -> None:
    return None


# name → (validator, heavy): heavy ones are decoded at most max_decode times per entry unless full
VALIDATORS: Dict[str, tuple] = {
    "image": (_v_image, True),
    "matrix_text": (_v_matrix_text, False),
    "depth_png16": (_v_png16, True),
    "depth_h5": (_v_h5, True),
    "npz": (_v_npz, False),
    "text_table": (_v_text_table, False),
    "mat": (_v_mat, True),
    "colmap_model": (_v_colmap_model, False),
    "any": (_v_any, False),
}


# --------------------------------------------------------------------------- engine

@dataclass
class CheckReport:
    format: str
    root: str
    layout: Optional[str]
    problems: List[Problem] = field(default_factory=list)
    counts: Dict[str, int] = field(default_factory=dict)  # entry id → files/dirs found
    decoded: Dict[str, int] = field(default_factory=dict)  # entry id → files whose content was validated
    pairs: Optional[int] = None  # pairs the reader yields (when the rules got that far)

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        found = ", ".join(f"{k}={v}" for k, v in self.counts.items())
        head = f"{self.format} at {self.root} (layout {self.layout}): "
        tail = f"; {self.pairs} pairs" if self.pairs is not None else ""
        if self.ok:
            return head + f"OK ({found}{tail})"
        return head + f"{len(self.problems)} problem(s) ({found}{tail})"


def _matches(base: Path, entry: Dict[str, Any]) -> List[Path]:
    out = set()
    for pat in as_str_list(entry["path"]):
        for m in base.glob(pat):
            out.add(m)
    typ = entry.get("type", "file")
    res = [m for m in out if (m.is_dir() if typ == "dir" else m.is_file())]
    if entry.get("regex"):
        rx = re.compile(entry["regex"])
        res = [m for m in res if rx.fullmatch(m.name)]
    return sorted(res)


def _check_entries(base: Path, entries: List[Dict[str, Any]], rep: CheckReport, max_decode: Optional[int]):
    for e in entries:
        eid = e.get("id", as_str_list(e["path"])[0])
        found = _matches(base, e)
        rep.counts[eid] = rep.counts.get(eid, 0) + len(found)
        need = e.get("min_count", 1 if e.get("required", True) else 0)
        if len(found) < need:
            pats = " or ".join(as_str_list(e["path"]))
            what = "folder" if e.get("type") == "dir" else "file"
            have = f" (found {len(found)})" if need > 1 else ""
            desc = e.get("description", eid)
            rep.problems.append(Problem(str(base / as_str_list(e["path"])[0]),
                                        f"missing {what}{have}: {desc} (expected {pats})"))
        fmt = e.get("format")
        if fmt:
            if fmt not in VALIDATORS:
                raise DatasetError(f"spec entry {eid!r}: unknown content format {fmt!r}")
            fn, heavy = VALIDATORS[fmt]
            for m in found:
                if heavy and max_decode is not None and rep.decoded.get(eid, 0) >= max_decode:
                    break
                rep.decoded[eid] = rep.decoded.get(eid, 0) + 1
                try:
                    fn(m, e.get("params", {}))
                except DatasetError as err:
                    rep.problems.append(_as_problem(err, m))
        if e.get("type") == "dir" and e.get("entries"):
            for m in found:
                _check_entries(m, e["entries"], rep, max_decode)


def _as_problem(err: Exception, path: Path) -> Problem:
    msg = str(err)
    p = str(path)
    if msg.startswith(p):
        rest = msg[len(p):]
        if rest.startswith(":"):
            # keep 'file:line' locations
            m = re.match(r":(\d+):\s*(.*)", rest, re.S)
            if m:
                return Problem(f"{p}:{m.group(1)}", m.group(2))
            return Problem(p, rest[1:].strip())
    parts = msg.split(": ", 1)
    if len(parts) == 2 and ("/" in parts[0] or "\\" in parts[0]):
        return Problem(parts[0], parts[1])
    return Problem(p, msg)


def _rule_reader_loads(root: Path, rep: CheckReport, max_decode: Optional[int] = None, **opts) -> List[Problem]:
    """Built-in rule: the format's reader opens the root and loads its pairs (up to max_decode)."""
    from .registry import open_dataset

    ds = open_dataset(rep.format, root, **opts)
    rep.pairs = len(ds)
    if len(ds) == 0:
        return [Problem(str(root), "the reader finds no pairs in this root")]
    out = []
    n = len(ds) if max_decode is None else min(len(ds), max_decode)
    for i in range(n):
        try:
            ds[i]
        except DatasetError as err:
            out.append(_as_problem(err, root))
    rep.decoded["pairs"] = n
    return out


def detect_layout(spec: Dict[str, Any], root: Path) -> Optional[Dict[str, Any]]:
    for lay in spec["layouts"]:
        for pat in as_str_list(lay.get("detect", [])):
            if any(True for _ in root.glob(pat)):
                return lay
    return None


def check_report(fmt: str, root, max_decode: Optional[int] = DEFAULT_MAX_DECODE, **opts) -> CheckReport:
    """Validate ``root`` against the spec of ``fmt``: layout, every file's content (heavy files up
    to ``max_decode`` per entry, all when None) and the cross-file rules. Options are the reader's
    (see the spec's ``options``)."""
    spec = load_spec(fmt)
    root = Path(root)
    rep = CheckReport(fmt, str(root), None)
    if not root.is_dir():
        rep.problems.append(Problem(str(root), "dataset root is not a directory"))
        return rep
    unknown = set(opts) - set(spec.get("options", {}))
    if unknown:
        raise DatasetError(f"{fmt}: unknown option(s) {sorted(unknown)}; known: {sorted(spec.get('options', {}))}")
    lay = detect_layout(spec, root)
    if lay is None:
        lay = spec["layouts"][0]
        if len(spec["layouts"]) > 1:
            alts = "; ".join(f"{lay_['name']}: {' or '.join(as_str_list(lay_['detect']))}" for lay_ in spec["layouts"])
            rep.problems.append(Problem(str(root), f"no {fmt} layout recognised (expected one of: {alts}); "
                                                   f"listing what the {lay['name']!r} layout needs"))
    rep.layout = lay["name"]
    _check_entries(root, lay.get("entries", []), rep, max_decode)
    rules = lay.get("rules", spec.get("rules", []))
    if rules:
        mod = importlib.import_module(spec["reader"].split(":")[0])
        impl: Dict[str, Callable] = {"reader_loads": _rule_reader_loads, **getattr(mod, "RULES", {})}
        for r in rules:
            rid = r["id"] if isinstance(r, dict) else r
            need = r.get("requires_option") if isinstance(r, dict) else None
            if need and opts.get(need) is None:
                continue
            if rid not in impl:
                raise DatasetError(f"spec {fmt}: rule {rid!r} is not implemented by {mod.__name__}.RULES")
            try:
                out = impl[rid](root, rep, max_decode=max_decode, **opts)
            except DatasetError as err:
                rep.problems.append(_as_problem(err, root))
                continue
            rep.problems.extend(out or [])
    # de-duplicate, keep order
    seen, uniq = set(), []
    for p in rep.problems:
        if (p.path, p.message) not in seen:
            seen.add((p.path, p.message))
            uniq.append(p)
    rep.problems = uniq
    logger.debug("datasets check %s", rep.summary())
    return rep


def check(fmt: str, root, max_decode: Optional[int] = DEFAULT_MAX_DECODE, **opts) -> List[Problem]:
    """List what is missing or malformed in ``root`` for format ``fmt`` (empty list: valid)."""
    return check_report(fmt, root, max_decode=max_decode, **opts).problems


def assert_valid(fmt: str, root, max_decode: Optional[int] = DEFAULT_MAX_DECODE, **opts) -> CheckReport:
    """Like :func:`check_report` but raises one :class:`DatasetError` listing every problem."""
    rep = check_report(fmt, root, max_decode=max_decode, **opts)
    if not rep.ok:
        lines = "\n  ".join(map(str, rep.problems))
        raise DatasetError(f"{root}: not a valid {fmt} dataset root ({len(rep.problems)} problem(s)):\n  {lines}")
    return rep
