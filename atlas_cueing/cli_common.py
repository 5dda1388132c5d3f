"""What every command of the CLI shares: the usage error, config loading, JSON output,
and reading vectors from the command line."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

import numpy as np

from .config import PlatformConfig, default_config, load_config
from .jsonutil import dumps


class UsageError(ValueError):
    """Bad input named precisely; exit code 2."""


class InputError(ValueError):
    """A vehicle file that cannot be used; the message names the row and the column."""


def print_json(obj: object) -> None:
    print(dumps(obj))


def load_cli_config(path: str | None) -> PlatformConfig:
    """The config a command was given, or the embedded default."""
    return default_config() if path is None else load_config(path)


def parse_vector(text: str, name: str, n: int) -> np.ndarray:
    """``n`` finite numbers separated by commas, e.g. ``-0.5,0.2,0.1``; a one-line error
    naming the option otherwise."""
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise UsageError(f"{name}: expected {n} numbers separated by commas, got {text!r}") from None
    if len(v) != n or not all(math.isfinite(x) for x in v):
        raise UsageError(f"{name}: expected {n} finite numbers separated by commas, got {text!r}")
    return np.array(v)


_NEGATIVE = re.compile(r"^-(\d|\.\d)")


def normalise_negative_vectors(argv: Sequence[str]) -> list[str]:
    """``--opt -0.5,0.2`` -> ``--opt=-0.5,0.2``: argparse reads a value that starts with a
    minus sign and holds a comma as an option; a number never is one."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a.startswith("--") and "=" not in a and i + 1 < len(argv) and _NEGATIVE.match(argv[i + 1]):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out
