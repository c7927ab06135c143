"""``fmrt-sfm`` command line: one sub-command per module in fmrt_sfm/commands/.

Each command module defines ``add_parser(subparsers)`` (registering its sub-parser with
``set_defaults(func=run)``) and ``run(args) -> int``. Errors that users can fix (bad input,
missing files) are raised as :class:`fmrt_sfm.errors.UserError` and printed as one line.
"""
from __future__ import annotations

import argparse
import errno
import importlib
import logging
import sys
from pathlib import Path
from typing import List, Optional

from .log import __version__, logger
from .errors import UserError

# name → module; modules are imported lazily so `fmrt-sfm --help` stays fast
COMMANDS = {
    "demo": "fmrt_sfm.commands.demo",
    "match": "fmrt_sfm.commands.match",
    "reconstruct": "fmrt_sfm.commands.reconstruct",
    "localize": "fmrt_sfm.commands.localize",
    "export": "fmrt_sfm.commands.export",
    "evaluate-poses": "fmrt_sfm.commands.evaluate_poses",
    "evaluate": "fmrt_sfm.commands.evaluate",
    "compare": "fmrt_sfm.commands.compare",
    "datasets": "fmrt_sfm.commands.datasets",
    "train": "fmrt_sfm.commands.train",
    "train-pack": "fmrt_sfm.commands.train_pack",
    "benchmark": "fmrt_sfm.commands.benchmark",
}


class OneLineParser(argparse.ArgumentParser):
    """Usage errors as one line (the full usage is one ``--help`` away); sub-parsers inherit it."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="fmrt-sfm", description="FMRT feature matching for SfM and visual localization.")
    parser.add_argument("--version", action="version", version=f"fmrt-sfm {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, mod in COMMANDS.items():
        try:
            module = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name == mod:  # command not implemented in this version
                continue
            raise
        module.add_parser(sub)
    _add_logging_flags(sub)
    return parser


def _add_logging_flags(subparsers) -> None:
    """-v/-q in every (sub-)command's --help, with one meaning: they may stand anywhere."""
    for p in subparsers.choices.values():
        g = p.add_argument_group("logging (also before the command)")
        g.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="debug logging")
        g.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                       help="warnings and errors only")
        for action in p._actions:  # nested sub-commands (datasets check, benchmark model, ...)
            if isinstance(action, argparse._SubParsersAction):
                _add_logging_flags(action)


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C: finished work is kept, the exit status is 143."""


def _install_signal_handlers() -> None:
    """SIGTERM ends a run as Ctrl-C does. pycolmap installs glog's failure handler (a native stack
    dump) on import, so it is imported first and then replaced."""
    import signal

    try:
        import pycolmap  # noqa: F401 - its import installs the handler we replace
    except ImportError:
        pass

    def on_term(signum, frame):
        raise Terminated()

    try:
        signal.signal(signal.SIGTERM, on_term)
    except ValueError:  # not the main thread (main() called from a thread): leave signals alone
        pass


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    if args.verbose:
        logger.setLevel(logging.DEBUG)
    elif args.quiet:
        logger.setLevel(logging.WARNING)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    _install_signal_handlers()
    from .device import cpu_allocator_tuned

    try:
        with cpu_allocator_tuned():  # reuse freed activation memory (fmrt_sfm.device; FMRT_DEFAULT_MALLOC=1 skips)
            return int(args.func(args) or 0)
    except UserError as e:
        print(f"fmrt-sfm {args.command}: error: {e}", file=sys.stderr)
        return int(getattr(e, "exit_code", 2))
    except KeyboardInterrupt as e:
        what = "terminated" if isinstance(e, Terminated) else "interrupted"
        print(f"fmrt-sfm {args.command}: {what}; finished work is kept, re-run to resume", file=sys.stderr)
        return 143 if isinstance(e, Terminated) else 130
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
            print(f"fmrt-sfm {args.command}: error: {_disk_full_message(e)}", file=sys.stderr)
            return 2
        if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS) and e.filename:
            print(f"fmrt-sfm {args.command}: error: {e.filename}: {e.strerror}; check the permissions of the "
                  f"file and its folder, or choose another path", file=sys.stderr)
            return 2
        raise


def _disk_full_message(e: OSError) -> str:
    import shutil

    where = e.filename or "an output file"
    free = ""
    try:
        probe = Path(e.filename).parent if e.filename else Path.cwd()
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        free = f" ({shutil.disk_usage(probe).free / 2 ** 20:.0f} MB free on that filesystem)"
    except OSError:
        pass
    reason = {errno.ENOSPC: "no space left on the device", errno.EDQUOT: "disk quota exceeded",
              errno.EFBIG: "file size limit reached"}[e.errno]
    return (f"{where}: cannot write, {reason}{free}; free some space or choose an --out on another disk, "
            f"then re-run (finished work is kept)")


if __name__ == "__main__":
    sys.exit(main())
