"""Argument types the benchmark scripts share: a value out of range is refused by argparse,
naming the flag (``argument --repeats: must be an integer >= 1, got 0``), before any work."""

from __future__ import annotations

import argparse
import contextlib
import math
from collections.abc import Callable, Iterator

import torch._dynamo


def at_least(minimum: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer ``>= minimum``."""

    def parse(text: str) -> int:
        value = int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {value}")
        return value

    return parse


def positive(text: str) -> float:
    """An argparse ``type``: a finite float ``> 0``."""
    value = float(text)
    if not 0 < value < math.inf:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


#: recompilations Dynamo allows one code object in one process by default
_DYNAMO_LIMIT = 8


@contextlib.contextmanager
def room_to_compile(compiled: int) -> Iterator[None]:
    """Dynamo's recompile limits raised for ``compiled`` compiled updates in one process.

    Each compiled update compiles frames shared by every update (``Optimizer.step``'s wrapper,
    tensordict's leaf access) once per object it guards on: its own optimizers and
    parameters. At the default limit of 8 per code object, the updates built after the first
    few (SAC's three optimizers each: the third pipeline) fall back to eager for those frames,
    and a benchmark would time them partly uncompiled. A recipe compiles one update and is
    not affected."""
    limit = _DYNAMO_LIMIT * max(1, compiled)
    with torch._dynamo.config.patch(
        recompile_limit=max(limit, torch._dynamo.config.recompile_limit),
        accumulated_recompile_limit=max(
            32 * limit, torch._dynamo.config.accumulated_recompile_limit
        ),
    ):
        yield
