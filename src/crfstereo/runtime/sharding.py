"""Sharing a dataset's pairs between processes: ``--shard I/N`` and ``torchrun``.

Shard ``I`` of ``N`` takes the pairs at positions ``I, I + N, ...`` of the name-sorted list, so
``N`` shards partition a dataset the same way on every machine. Under ``torchrun`` the shard is
``RANK``/``WORLD_SIZE`` from its environment and ``LOCAL_RANK`` picks the process's GPU; no process
group is needed, since the shards never exchange anything.

Example:
    >>> from crfstereo.runtime.sharding import Shard
    >>> Shard(1, 3).select(["c", "a", "e", "b", "d"])
    ['b', 'e']
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from crfstereo.errors import InputError

__all__ = ["Shard", "parse_shard", "resolve_shard", "shard_from_environment"]


@dataclass(frozen=True)
class Shard:
    """Shard ``index`` of ``count``: the pairs at positions ``index, index + count, ...`` of the
    name-sorted list, so ``count`` shards partition a dataset deterministically."""

    index: int = 0
    count: int = 1

    def __post_init__(self) -> None:
        if not 0 <= self.index < self.count:
            raise InputError(
                f"expected a shard I/N with 0 <= I < N (I counts from 0, like torchrun's RANK), "
                f"got {self.index}/{self.count}; e.g. --shard 0/2 and --shard 1/2"
            )

    def select(self, names: Sequence[str]) -> list[str]:
        """This shard's names of ``names``, taken from the sorted list."""
        return sorted(names)[self.index :: self.count]

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


def parse_shard(text: str) -> Shard:
    """``"I/N"`` -> :class:`Shard` (``I`` counts from 0)."""
    try:
        index, count = (int(part) for part in text.split("/"))
    except ValueError:
        raise InputError(
            f"expected --shard I/N with integers 0 <= I < N (e.g. 0/4), got {text!r}"
        ) from None
    return Shard(index, count)


def shard_from_environment(
    environ: Mapping[str, str] | None = None,
) -> tuple[Shard | None, int | None]:
    """``(Shard(RANK, WORLD_SIZE), LOCAL_RANK)`` from a ``torchrun`` environment, ``(None,
    None)`` outside one. ``LOCAL_RANK`` is ``None`` when unset."""
    environ = os.environ if environ is None else environ
    if "WORLD_SIZE" not in environ and "RANK" not in environ:
        return None, None
    values = {key: environ.get(key) for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    try:
        rank, world_size = int(values["RANK"] or ""), int(values["WORLD_SIZE"] or "")
        local_rank = None if values["LOCAL_RANK"] is None else int(values["LOCAL_RANK"])
    except ValueError:
        shown = ", ".join(f"{key}={value!r}" for key, value in values.items())
        raise InputError(
            f"expected integer RANK, WORLD_SIZE (and LOCAL_RANK) as torchrun sets them, got "
            f"{shown}; fix by launching with torchrun or unsetting them"
        ) from None
    if not 0 <= rank < world_size:
        raise InputError(
            f"expected 0 <= RANK < WORLD_SIZE from torchrun, got RANK={rank}, "
            f"WORLD_SIZE={world_size}"
        )
    return Shard(rank, world_size), local_rank


def resolve_shard(
    shard: Shard | None, environ: Mapping[str, str] | None = None
) -> tuple[Shard, int | None]:
    """The shard to run (``shard``, else torchrun's, else ``0/1``) and ``LOCAL_RANK``.

    Raises:
        InputError: ``shard`` given under a torchrun world of several processes that says
            otherwise.
    """
    from_environment, local_rank = shard_from_environment(environ)
    if shard is None:
        return from_environment or Shard(), local_rank
    if from_environment is not None and from_environment.count > 1 and from_environment != shard:
        raise InputError(
            f"--shard {shard} disagrees with torchrun's RANK/WORLD_SIZE = {from_environment}; "
            "fix by dropping --shard under torchrun (each process then takes its rank's share)"
        )
    return shard, local_rank
