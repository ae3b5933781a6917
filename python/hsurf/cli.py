"""The ``hsurf`` command line (argparse from the standard library; one module per command)."""

from __future__ import annotations

import argparse
import sys

from . import commands
from .errors import HsurfError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hsurf", description="Learned point-cloud normals.")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in commands.ALL:
        child = sub.add_parser(command.NAME, help=command.HELP,
                               description=command.__doc__.splitlines()[0])
        command.add_arguments(child)
        child.set_defaults(func=command.run)
    return parser


def _accept_ctrl_c() -> None:
    """Unblocks SIGINT in this thread: a process inherits its parent's signal mask, and a
    parent that had SIGINT blocked would leave Ctrl-C without effect for the whole run."""
    import signal

    if hasattr(signal, "pthread_sigmask"):
        try:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
        except (OSError, ValueError):
            pass


class _Terminated(KeyboardInterrupt):
    """SIGTERM (a batch system's or `kill`'s stop), raised as an interrupt so that partial
    outputs and temporary files are removed on the way out, as for Ctrl-C."""


def _terminate_like_ctrl_c() -> None:
    import signal

    def terminated(signum: int, frame: object) -> None:
        raise _Terminated

    try:
        signal.signal(signal.SIGTERM, terminated)
    except ValueError:  # not the main thread
        pass


def _stdout_to_devnull() -> None:
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def _stdout_closed() -> bool:
    """Whether stdout is a pipe whose reader has gone (poll reports an error on it)."""
    import select

    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & select.POLLERR for _, events in poll.poll(0))
    except (OSError, ValueError, AttributeError):
        return False


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # run as the `hsurf` program, not called from Python
        _accept_ctrl_c()
        _terminate_like_ctrl_c()
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except HsurfError as exc:
        print(f"hsurf: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError as exc:
        if not _stdout_closed():  # another pipe or socket broke: an error like any other
            print(f"hsurf: error: {exc.strerror or exc}", file=sys.stderr)
            return 2
        # The reader of the output went away (`hsurf info | head -1`).
        if argv is None:  # no flush at exit into the closed pipe (another error)
            _stdout_to_devnull()
        return 141  # 128 + SIGPIPE, as the shell reports a writer stopped by it
    except OSError as exc:  # the system refused a path (too long a name, no permission...)
        where = f"{exc.filename}: " if exc.filename else ""
        if exc.filename2:
            where = f"{exc.filename} -> {exc.filename2}: "
        print(f"hsurf: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except _Terminated:
        print("hsurf: terminated", file=sys.stderr)
        return 143  # 128 + SIGTERM, as the shell reports a process killed by it
    except KeyboardInterrupt:
        print("hsurf: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
