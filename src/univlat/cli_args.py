"""Shared pieces of the command line: checked number types and the help formatter.

Option values are checked when they are parsed, so `--ensemble-decay inf` or
`--token-bound nan` is a usage error naming the option, not NaN tokens on a robot.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path

TASK_NAMES = ("backtap", "sweeping", "basket", "hugging", "cleanup")  # the simulated tasks


def size_arg(text: str) -> tuple[int, int]:
    """An argparse type: HxW, e.g. 64x64."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected HxW like 64x64, got {text!r}") from err
    if h < 1 or w < 1:
        raise argparse.ArgumentTypeError(f"expected positive sides, got {text!r}")
    return h, w


def finite_float(minimum: float | None = None, strict: bool = False
                 ) -> Callable[[str], float]:
    """An argparse type: a finite float, >= minimum (> with `strict`)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if minimum is not None and (value <= minimum if strict else value < minimum):
            raise argparse.ArgumentTypeError(
                f"expected a number {'>' if strict else '>='} {minimum:g}, got {text!r}")
        return value

    parse.__name__ = "number"  # argparse names the type in its messages
    return parse


def bounded_int(minimum: int) -> Callable[[str], int]:
    """An argparse type: an integer >= minimum."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}")
        return value

    parse.__name__ = "integer"
    return parse


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows '(default: X)' once, and only when there is a value to show: not for None or
    False (a profile or the code decides), nor when the help text already says its default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if default is None or default is False or default == argparse.SUPPRESS or (
                "default" in text):
            return text
        return super()._get_help_string(action)


def add_scale_options(p: argparse.ArgumentParser) -> None:
    """--demos, --steps, --batch-size: the scale of `bench` and `experiment` (None: the
    profile decides)."""
    p.add_argument("--demos", type=bounded_int(1), default=None,
                   help="demonstrations per task (default: quick 12, full 50)")
    p.add_argument("--steps", type=bounded_int(1), default=None,
                   help="optimiser steps (default: quick 3600, full 10000)")
    p.add_argument("--batch-size", type=bounded_int(1), default=None,
                   help="batch size (default: quick 16, full 32)")


def checkpoint_dir(path: str, option: str = "--checkpoint") -> Path:
    """A checkpoint directory, or a run directory's latest checkpoint."""
    from univlat.config import ConfigError
    from univlat.model.checkpoint_io import has_weights, latest_checkpoint

    src = Path(path)
    if has_weights(src):
        return src
    found = latest_checkpoint(src)
    if found is None:
        raise ConfigError(f"{option} {src}: neither a checkpoint nor a run directory with one")
    return found
