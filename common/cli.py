"""What every service's command line does the same way.

A bad argument or configuration is one line on stderr, ``error: <what, where, which value>``,
and exit code 2 (``EXIT_USAGE``): the stack supervisor and the systemd units never restart a
service that exits with it, since restarting cannot fix a configuration. A service's ``main``
raises :class:`UsageError` (or lets a :class:`common.errors.ConfigError` through) and is
wrapped in :func:`service_main`, which prints and returns the code.

Opens no session: the Zenoh options are only checked.
"""

from __future__ import annotations

import argparse
import functools
import logging
import sys
from typing import Callable

from common.bus import ZenohOptions, add_zenoh_args, zenoh_config
from common.config import Cell, load_cell
from common.errors import ConfigError
from common.realtime import add_realtime_arg

EXIT_USAGE = 2
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class UsageError(Exception):
    """A bad command-line argument (the message names it and its value)."""


def service_main(main: Callable[[list[str]], int]) -> Callable[[list[str]], int]:
    """Wrap a service's ``main(argv) -> exit code``: a UsageError or ConfigError becomes
    ``error: ...`` on stderr and EXIT_USAGE."""

    @functools.wraps(main)
    def wrapped(argv: list[str]) -> int:
        try:
            return main(argv)
        except (UsageError, ConfigError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return EXIT_USAGE

    return wrapped


def add_common_args(ap: argparse.ArgumentParser, *, realtime: bool = True) -> argparse.ArgumentParser:
    """--log-level, --realtime-priority (for a service on the safety path) and the Zenoh session
    options."""
    ap.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    if realtime:
        add_realtime_arg(ap)
    add_zenoh_args(ap)
    return ap


def setup_logging(level: str) -> None:
    logging.basicConfig(level=level, format=LOG_FORMAT, stream=sys.stderr)


def load_service_cell(path: str) -> Cell:
    """The cell file, with its robots' URDFs loaded and checked before the service goes live."""
    cell = load_cell(path)
    cell.robot_models  # noqa: B018 - loads and checks them
    return cell


def zenoh_options(args: argparse.Namespace) -> ZenohOptions:
    """The session options of the command line, checked by building the zenoh configuration
    once (an endpoint, --cfg or --config file zenoh refuses is a UsageError, not a traceback
    when the session opens)."""
    try:
        opts = ZenohOptions.from_args(args)
        zenoh_config(opts)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return opts
