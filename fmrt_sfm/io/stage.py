"""One output-folder protocol for every stage (match, reconstruct, localize, evaluate).

A stage writes into one folder ``OUT`` and records there, in a JSON state file, what its outputs
depend on (a *fingerprint*: inputs, options, versions) and which paths it wrote. The rules:

1. **Lock first.** ``OUT/.<stage>.lock`` is taken (``flock``, non-blocking) before anything is
   read or decided, and held until the stage returns. A second run on the same folder is refused
   with one line naming the folder and the holder's pid: one writer per output folder.
2. **Decide under the lock.** The state is read after the lock is held:

   - no state and none of the stage's output names present → a fresh run;
   - our state with the same fingerprint → resume (or, if it says ``done``, the caller verifies
     the outputs and either reports "up to date" or redoes what is damaged); with ``overwrite``
     the run starts over instead (e.g. to re-measure after upgrading fmrt-sfm, which the
     fingerprint does not see);
   - our state with another fingerprint, a damaged state, or output names present without a
     state → refused unless ``overwrite``. A state of a run that stopped before it wrote any
     output (it failed on its input) is replaced silently.
3. **Overwrite removes only what the stage wrote**: the paths the state lists (inside the stage's
   own output names) plus those names — never other files in ``OUT``, never an input. An ``OUT``
   that is an input folder, lies inside one, or would have an input inside one of its outputs is
   refused.
5. **No links are followed inside OUT.** Before anything is decided, the stage's output names
   are walked without following links: a symbolic link (other than the ones the stage itself
   makes, ``own_links``), a FIFO, socket or device file there is refused with one line naming
   it — nothing is written, read, locked or deleted through it. The lock is opened with
   ``O_NOFOLLOW`` and must be a regular file with one name; removal unlinks regular files and
   the stage's own links and removes empty folders, never a link's target.
4. **Write the state once the inputs are accepted** (:meth:`StageRun.begin`). If the stage then
   fails before any output exists, the state (and a folder this run created) is removed, so the
   corrected command is not refused as "other inputs".

Stages use it as::

    with open_stage(out, "match", STATE_FORMAT, fingerprint, outputs=[...], inputs=[image_dir],
                    overwrite=overwrite) as run:
        ...validate inputs...
        run.begin(images=signatures)       # state: running
        ...work, resumable...
        run.finish()                       # state: done
"""
from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import stat
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Union

from ..log import logger
from ..errors import UserError
from .atomic import read_json_or_none, write_json_atomic

PathLike = Union[str, Path]


class OutputExistsError(UserError, FileExistsError):
    """The output folder holds results this run would replace (pass overwrite / --overwrite)."""


class StageBusyError(UserError):
    """Another run holds the output folder's lock."""


def canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def fingerprint_sha(fingerprint: Mapping[str, Any]) -> str:
    return hashlib.sha256(canonical(fingerprint).encode()).hexdigest()


def fingerprint_diff(old: Mapping[str, Any], new: Mapping[str, Any]) -> str:
    """Comma-separated top-level keys whose values differ (``format`` when none do)."""
    keys = [k for k in sorted(set(old) | set(new)) if canonical(old.get(k)) != canonical(new.get(k))]
    return ", ".join(keys) or "format"


SIGNATURE_SPAN = 64 * 1024  # bytes hashed at each end of a file by file_signature


def file_signature(path: PathLike) -> List[Any]:
    """[size, mtime_ns, sha256 of the first and last 64 KiB (16 hex digits)] of a file: what tells
    a re-run that an input or output changed — also when its bytes changed and its size and
    mtime were put back. Reads at most 128 KiB."""
    with open(path, "rb") as f:
        st = os.fstat(f.fileno())
        h = hashlib.sha256(f.read(SIGNATURE_SPAN))
        if st.st_size > SIGNATURE_SPAN:
            f.seek(max(SIGNATURE_SPAN, st.st_size - SIGNATURE_SPAN))
            h.update(f.read(SIGNATURE_SPAN))
    return [int(st.st_size), int(st.st_mtime_ns), h.hexdigest()[:16]]


def _within(p: Path, parent: Path) -> bool:
    return p == parent or parent in p.parents


def check_out_against_inputs(out: Path, inputs: Sequence[PathLike], outputs: Sequence[str], what: str = "--out"
                             ) -> None:
    """Refuse an output folder that is an input folder or inside one (outputs would be read back
    as inputs, and --overwrite could delete them), or one of whose outputs holds an input."""
    o = Path(out).resolve()
    for inp in inputs:
        i = Path(inp).resolve()
        if _within(o, i):
            raise UserError(f"{what} {out} is {'the' if o == i else 'inside the'} input folder {inp}: outputs "
                            f"would mix with the inputs; choose an {what} outside it (its parent is fine)")
        for name in outputs:
            if _within(i, o / name):
                raise UserError(f"{what} {out}: the input folder {inp} lies inside {o / name}, which this stage "
                                f"writes; choose another {what}")


class ForeignLinkError(UserError):
    """A symbolic link or special file inside the stage's outputs (never followed, never removed)."""


def _foreign_entry(out: Path, rel: str, own_links: Sequence[str]) -> Optional[str]:
    """Why ``out/rel`` (or anything under it) may not be written or removed by the stage, or None.
    Walks with lstat only: nothing is followed."""
    own = {Path(n).as_posix() for n in own_links}
    stack = [Path(rel)]
    while stack:
        r = stack.pop()
        p = out / r
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            continue
        except OSError as e:
            return f"{p}: cannot be inspected ({e.strerror})"
        if stat.S_ISLNK(st.st_mode):
            if r.as_posix() in own:
                continue
            return (f"{p}: is a symbolic link, which fmrt-sfm never writes, reads or deletes through inside its "
                    f"output folder; remove the link yourself (its target is not touched) or use another --out")
        if stat.S_ISDIR(st.st_mode):
            try:
                stack.extend(r / e.name for e in os.scandir(p))
            except OSError as e:
                return f"{p}: cannot be listed ({e.strerror})"
        elif not stat.S_ISREG(st.st_mode):
            return f"{p}: is not a regular file (a FIFO, socket or device); remove it or use another --out"
    return None


def check_no_links(out: Path, names: Sequence[str], own_links: Sequence[str] = ()) -> None:
    """Refuse (one line) a link or special file at or below any of ``names`` in ``out``."""
    for n in names:
        why = _foreign_entry(out, n, own_links)
        if why:
            raise ForeignLinkError(why)


def _remove(path: Path, protected: Sequence[Path], out: Path, own_links: Sequence[str] = ()) -> None:
    """Remove one output (a file, or a folder bottom-up) without following any link: regular files
    and the stage's own links are unlinked, folders removed once empty; a foreign link or special
    file stops the removal before anything is deleted."""
    rel = path.relative_to(out).as_posix()
    why = _foreign_entry(out, rel, own_links)
    if why:
        raise ForeignLinkError(why)
    real_out = out.resolve()
    if not _within(path.parent.resolve(), real_out):
        raise UserError(f"{path}: lies outside {out} once its folders are resolved; not removed")
    r = path.parent.resolve() / path.name
    for p in protected:
        if _within(p, r):
            raise UserError(f"{path}: not removed because it holds the input {p}; remove it yourself")
    st = os.lstat(path)
    if not stat.S_ISDIR(st.st_mode):
        os.unlink(path)
        return
    for root, dirs, files in os.walk(path, topdown=False, followlinks=False):
        for f in files:
            os.unlink(os.path.join(root, f))
        for d in dirs:
            q = os.path.join(root, d)
            if os.path.islink(q):
                os.unlink(q)  # one of the stage's own links (others were refused above)
            else:
                os.rmdir(q)
    os.rmdir(path)


class StageRun:
    """The open output folder of one run (see the module doc); ``state`` is the previous state."""

    def __init__(self, out: Path, stage: str, state_format: str, fingerprint: Dict[str, Any], state_file: str,
                 outputs: Sequence[str], previous: Optional[Dict[str, Any]]):
        self.out = out
        self.stage = stage
        self.state_format = state_format
        self.fingerprint = fingerprint
        self.sha = fingerprint_sha(fingerprint)
        self.state_path = out / state_file
        self.outputs = list(outputs)
        self.previous = previous  # the state found (same fingerprint), or None for a fresh run
        self.state: Dict[str, Any] = {}
        self.begun = False

    @property
    def resumed(self) -> bool:
        return self.previous is not None

    @property
    def previously_done(self) -> bool:
        return self.previous is not None and self.previous.get("status") == "done"

    def _write(self) -> None:
        write_json_atomic(self.state_path, self.state, indent=2, sort_keys=True, default=str)

    def begin(self, **extra: Any) -> Dict[str, Any]:
        """Write the state (status ``running``) now that the inputs are accepted. Keys of the
        previous state (same fingerprint) are kept unless ``extra`` replaces them."""
        self.state = {**(self.previous or {}), **extra, "format": self.state_format, "status": "running",
                      "fingerprint": self.fingerprint, "fingerprint_sha256": self.sha,
                      "outputs": sorted(set(self.outputs) | set((self.previous or {}).get("outputs", [])))}
        self.out.mkdir(parents=True, exist_ok=True)
        self._write()
        self.begun = True
        return self.state

    def save(self, **fields: Any) -> None:
        """Update fields of the state and write it (atomically)."""
        if not self.begun:
            self.begin()
        self.state.update(fields)
        self._write()

    def finish(self, **fields: Any) -> None:
        self.save(**fields, status="done")

    def wrote_anything(self) -> bool:
        return any((self.out / n).exists() for n in self.outputs if (self.out / n) != self.state_path)


def _read_lock_holder(fd: int) -> str:
    try:
        pid = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        return ""
    return f" (pid {pid})" if pid.isdigit() else ""


@contextmanager
def open_stage(out: PathLike, stage: str, state_format: str, fingerprint: Dict[str, Any], *,
               outputs: Sequence[str], overwrite: bool = False, inputs: Sequence[PathLike] = (),
               state_file: Optional[str] = None, what: str = "--out",
               own_links: Sequence[str] = ()) -> Iterator[StageRun]:
    """Open ``out`` for one run of ``stage`` under the rules of the module doc.

    ``outputs``: names (relative to ``out``) of the files and folders this stage writes, the state
    file included; ``inputs``: folders the stage reads (never removed, ``out`` may not be inside
    them). A state of another ``state_format`` (an older release's) is not ours: it is refused
    unless ``overwrite``. Raises :class:`StageBusyError`, :class:`OutputExistsError` or
    :class:`~fmrt_sfm.errors.UserError` with one line naming the folder and what to do.
    """
    out = Path(out)
    state_file = state_file or f"{stage}_state.json"
    outputs = sorted(set(outputs) | {state_file})
    if out.exists() and not out.is_dir():
        raise UserError(f"{what} {out}: exists and is not a folder; choose another {what}")
    check_out_against_inputs(out, inputs, outputs, what)
    created = []
    p = out
    while not p.exists():
        created.append(p)
        p = p.parent
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"{what} {out}: cannot create the folder ({e.strerror}); choose another {what}") from e
    lock_path = out / f".{stage}.lock"
    lock_existed = os.path.lexists(lock_path)
    lock = _open_lock(lock_path, created, what)
    run: Optional[StageRun] = None
    try:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
            raise StageBusyError(f"{out}: another fmrt-sfm {stage} run{_read_lock_holder(lock)} is writing "
                                 f"this folder; wait for it to finish or use another {what}") from None
        os.ftruncate(lock, 0)
        os.pwrite(lock, str(os.getpid()).encode(), 0)
        check_no_links(out, outputs, own_links)
        previous = _decide(out, stage, state_format, fingerprint, state_file, outputs, overwrite, inputs, what,
                           own_links)
        run = StageRun(out, stage, state_format, fingerprint, state_file, outputs, previous)
        yield run
    except BaseException:
        # a run that failed before it wrote any output leaves nothing behind (not even its state)
        if run is None or not run.wrote_anything():
            state = out / state_file
            if run is not None and run.begun and state.is_file():
                state.unlink()
            if not isinstance(sys.exc_info()[1], StageBusyError):
                if not lock_existed and not created and _is_regular(lock_path):
                    lock_path.unlink()
                _cleanup(created, lock_path)
        raise
    finally:
        os.close(lock)


def _is_regular(p: Path) -> bool:
    try:
        return stat.S_ISREG(os.lstat(p).st_mode)
    except OSError:
        return False


def _open_lock(lock_path: Path, created: List[Path], what: str) -> int:
    """The lock file's descriptor: created with O_EXCL, or an existing one opened with O_NOFOLLOW
    that must be a regular file with one name (a link or a hard link to another file is refused)."""
    flags = os.O_RDWR | os.O_CLOEXEC | os.O_NOFOLLOW
    try:
        try:
            fd = os.open(lock_path, flags | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            fd = os.open(lock_path, flags)
    except OSError as e:
        _cleanup(created, None)
        if e.errno == errno.ELOOP:
            raise ForeignLinkError(f"{lock_path}: the lock file is a symbolic link, which fmrt-sfm never follows; "
                                   f"remove it (its target is not touched) or use another {what}") from None
        raise UserError(f"{what} {lock_path.parent}: cannot write into the folder ({e.strerror}); "
                        f"choose another {what}") from e
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
        os.close(fd)
        raise ForeignLinkError(f"{lock_path}: the lock file is not a regular file of this folder alone "
                               f"({'a hard link' if stat.S_ISREG(st.st_mode) else 'a special file'}); remove it "
                               f"or use another {what}")
    return fd


def _cleanup(created: List[Path], lock_path: Optional[Path]) -> None:
    if not created:
        return
    if lock_path is not None and _is_regular(lock_path):
        lock_path.unlink()
    for d in created:  # deepest first
        try:
            d.rmdir()
        except OSError:
            break


def _decide(out: Path, stage: str, state_format: str, fingerprint: Dict[str, Any], state_file: str,
            outputs: Sequence[str], overwrite: bool, inputs: Sequence[PathLike], what: str,
            own_links: Sequence[str] = ()) -> Optional[Dict[str, Any]]:
    """The previous state to resume from (same fingerprint), or None after clearing the way."""
    state_path = out / state_file
    state = read_json_or_none(state_path) if state_path.is_file() else None
    present = [n for n in outputs if os.path.lexists(out / n) and n != state_file]
    protected = [Path(i).resolve() for i in inputs]
    if state_path.is_file():
        ours = isinstance(state, dict) and state.get("format") == state_format
        if ours and state.get("fingerprint_sha256") == fingerprint_sha(fingerprint) and not overwrite:
            logger.info("%s: resuming a %s run with the same inputs (%s)", out, stage, state.get("status"))
            return state
        # a state lists only paths inside the stage's own output names; anything else is ignored
        tops = {Path(n).parts[0] for n in outputs}
        listed = [n for n in (state.get("outputs", []) if ours else []) if isinstance(n, str) and n
                  and not Path(n).is_absolute() and ".." not in Path(n).parts and Path(n).parts[0] in tops]
        stale = ours and state.get("status") != "done" and not present
        if not (overwrite or stale):
            if not ours:
                raise OutputExistsError(f"{state_path}: unreadable or foreign {stage} state (damaged, or not written "
                                        f"by this fmrt-sfm); pass --overwrite to start again, or use another {what}")
            diff = fingerprint_diff(state.get("fingerprint", {}), fingerprint)
            raise OutputExistsError(f"{out}: holds results of a {stage} run with other inputs or options (differs in "
                                    f"{diff}); pass --overwrite to replace them, or use another {what}")
        if overwrite:
            logger.info("--overwrite: removing the previous %s outputs in %s", stage, out)
        for n in sorted(set(outputs) | set(listed)):
            target = out / n
            if os.path.lexists(target):
                _remove(target, protected, out, own_links)
        return None
    if present:
        if not overwrite:
            raise OutputExistsError(f"{out}: already holds {', '.join(present)} not written by a fmrt-sfm {stage} "
                                    f"run with these inputs; pass --overwrite to replace them, or use another {what}")
        logger.info("--overwrite: removing %s in %s", ", ".join(present), out)
        for n in present:
            _remove(out / n, protected, out, own_links)
    return None
