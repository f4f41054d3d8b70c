"""What every command-line program of the monitor shares: one-line usage and input
errors with exit status 2, the bag and model arguments, the weights-provenance warning."""

from __future__ import annotations

import argparse
import glob
import os
import sys
from typing import Sequence

from str_dl_estimator.weights import DLWeights, WeightsError, parse_gain
from str_driver import bagio

from ..core.thresholds import Thresholds, ThresholdsError
from ..offline.provenance import other_weights_message
from ..offline.runs import OfflineError

INPUT_ERRORS = (bagio.BagError, WeightsError, ThresholdsError, ValueError, OSError)
"""Exceptions that mean bad input (the CLIs turn them into one line and exit 2)."""


class CliParser(argparse.ArgumentParser):
    """argparse with usage errors as ONE line ``prog: error: ... (see --help)``, exit 2."""

    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message} (see {self.prog} --help)\n")
        sys.exit(2)


def one_line(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    if isinstance(exc, OSError) and exc.filename and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    return " ".join(text.split())


def exit_status(prog: str, body, argv) -> int:
    """The exit status of a program whose work is body(argv) -> int: its return value;
    bad input (INPUT_ERRORS) -> one line on stderr and 2; Ctrl-C -> 130."""
    try:
        return int(body(argv) or 0)
    except SystemExit as exc:            # argparse: --help (0) or a usage error (2)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    except INPUT_ERRORS as exc:
        sys.stderr.write(f"{prog}: error: {one_line(exc)}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"{prog}: interrupted\n")
        return 130



def expand_bags(args: Sequence[str]) -> list[str]:
    """Bag arguments as given (the shell expands globs); an unexpanded glob pattern
    (quoted, or a shell without globbing) is expanded here.  Duplicates are dropped
    (first occurrence kept); a pattern that matches nothing is an error."""
    out: list[str] = []
    for a in args:
        if not os.path.exists(a) and glob.has_magic(a):
            hits = sorted(glob.glob(a))
            if not hits:
                raise OfflineError(f"{a}: no bag matches this pattern")
        else:
            hits = [a]
        for h in hits:
            if h not in out:
                out.append(h)
    return out


def parse_B(text: str | None):
    """--B value: None, one number (b I) or n comma/space separated numbers (diag)."""
    if text is None:
        return None
    try:
        return parse_gain(text, "--B")
    except ValueError as exc:
        raise OfflineError(str(exc)) from None


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """--weights and --B, as every offline tool takes them."""
    p.add_argument("--weights", required=True, metavar="W.npz", help="averaged weights file")
    p.add_argument("--B", dest="B", default=None, metavar="B",
                   help="Eq. 6 gain: a number or 5 comma-separated diagonal values "
                        "(default: the B stored in the weights)")


def warn_if_other_weights(prog: str, thresholds: Thresholds | None, weights_path,
                          thresholds_path, weights: DLWeights | None = None) -> None:
    """stderr warning when the thresholds were calibrated with other weights
    (:func:`~..offline.provenance.other_weights_message`)."""
    msg = other_weights_message(thresholds, weights_path, thresholds_path, weights)
    if msg is not None:
        sys.stderr.write(f"{prog}: warning: {msg}\n")
