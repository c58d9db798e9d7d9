"""`keygnet <verb>`: a thin command line over the library (parses, calls, prints).

Each verb lives in its own module of this package with a `register(subparsers)` function that adds
its parser and sets `func` to a callable taking the parsed namespace and returning an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .. import __version__
from ..errors import KeygnetError

# modules of keygnet.cli, each registering one or more verbs (in --help order)
COMMAND_MODULES: list[str] = [
    "synth",
    "masks",
    "segments",
    "keypoints",
    "analyze",
    "export",
    "train",
    "readout",
    "optimize",
    "compare",
    "pose",
    "select",
    "eval_poses",
    "bench",
    "demo",
    "models",
    "download",
    "learn",
]


class _Parser(argparse.ArgumentParser):
    """argparse, with a bad flag reported as one line (exit 2) like every other error."""

    def error(self, message: str):  # type: ignore[override]
        _close_progress_bars()
        line = " ".join(f"{message} (see `{self.prog} --help`)".split())
        print(f"{self.prog}: error: {line}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every verb registered."""
    parser = _Parser(
        prog="keygnet",
        description="Learn better pre-defined keypoints for keypoint-voting 6DoF pose estimation, and prove it.",
    )
    parser.add_argument("--version", action="version", version=f"keygnet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="<verb>")
    for name in COMMAND_MODULES:
        module = importlib.import_module(f"{__name__}.{name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `keygnet` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeygnetError as exc:
        return _fail(args.command, str(exc))
    except OSError as exc:  # unwritable --out, a full disk, a folder where a file should be, ...
        where = f"{exc.filename}: " if exc.filename else ""
        return _fail(args.command, f"{where}{exc.strerror or exc}")
    except KeyboardInterrupt:
        _close_progress_bars()
        print(f"keygnet {args.command}: interrupted", file=sys.stderr)
        return 130


def _close_progress_bars() -> None:
    """Close open tqdm bars, so that a message starts on its own line instead of being printed onto a bar."""
    tqdm = sys.modules.get("tqdm")
    for bar in list(getattr(getattr(tqdm, "tqdm", None), "_instances", ()) or ()):
        try:
            bar.close()
        except Exception:  # a bar that cannot close must not hide the error
            pass


def _fail(command: str, message: str) -> int:
    """The error contract: one line `keygnet VERB: error: ...` on stderr, exit status 2 (docs/errors.md)."""
    _close_progress_bars()
    line = " ".join(str(message).split())  # one line, whatever the message holds
    print(f"keygnet {command}: error: {line}", file=sys.stderr)
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
