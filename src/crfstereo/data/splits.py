"""Train / validation splits: the paper's, seeded ones, and user split files.

The paper (see ``DESIGN.md``) holds out **40 of the 200 KITTI 2015 training pairs** and **100
FlyingThings3D pairs** for validation. It does not list them, so crfstereo draws them with a
seeded, order-independent rule:

* every pair name gets the key ``sha256(f"{seed}:{name}")``; names sorted by key form the
  shuffle; the first ``num_val`` are the validation pairs, the rest the training pairs (both
  returned in sorted name order). The key depends on the name only, so adding or removing pairs
  never moves the others between train and val, and the result is the same on every platform.
* ``num_val = min(paper_count, ceil(20 % of the pairs))``: exactly 40 of KITTI 2015's 200
  (also used for KITTI 2012's 194: 39), 100 of FlyingThings3D's ~22k ``TRAIN`` pairs, and for
  small sets (e.g. the 2 KITTI pairs in ``../shared/data``) one fifth rounded up: 1 of 2.

Split files are plain text: one pair name per line (the name inside the dataset, e.g.
``000123_10`` or ``TRAIN/A/0000/0006``; a ``kitti2015/``-style prefix is accepted), blank lines
and ``#`` comments ignored. :func:`write_split_file` writes the paper-rule split for a dataset so
it can be versioned beside the results.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path

from crfstereo.errors import InputError

__all__ = [
    "KITTI_NUM_VAL",
    "FLYINGTHINGS3D_NUM_VAL",
    "make_split",
    "paper_num_val",
    "kitti_split",
    "flyingthings3d_split",
    "read_split_file",
    "write_split_file",
    "select_split",
]

KITTI_NUM_VAL = 40
FLYINGTHINGS3D_NUM_VAL = 100
SplitRule = Callable[[Sequence[str], int], tuple[list[str], list[str]]]


def _key(name: str, seed: int) -> str:
    return hashlib.sha256(f"{seed}:{name}".encode()).hexdigest()


def make_split(names: Sequence[str], *, num_val: int, seed: int = 0) -> tuple[list[str], list[str]]:
    """Seeded split of ``names`` into ``(train, val)`` with ``len(val) == num_val``.

    Args:
        names: distinct pair names.
        num_val: number of validation pairs, ``0 <= num_val <= len(names)``.
        seed: any integer; the same seed and names always give the same split.

    Returns:
        ``(train, val)``, each sorted by name.

    Example:
        >>> make_split(["a", "b", "c", "d"], num_val=1, seed=0)
        (['a', 'b', 'c'], ['d'])
    """
    names = list(names)
    if len(set(names)) != len(names):
        raise InputError("expected distinct pair names to split, got duplicates")
    if not 0 <= num_val <= len(names):
        raise InputError(
            f"expected 0 <= num_val <= {len(names)} (the number of pairs), got {num_val}"
        )
    shuffled = sorted(names, key=lambda name: _key(name, seed))
    val = sorted(shuffled[:num_val])
    train = sorted(shuffled[num_val:])
    return train, val


def paper_num_val(num_pairs: int, paper_count: int) -> int:
    """``min(paper_count, ceil(0.2 * num_pairs))``: the paper's count, or a fifth of small sets."""
    return min(paper_count, math.ceil(0.2 * num_pairs))


def kitti_split(names: Sequence[str], seed: int = 0) -> tuple[list[str], list[str]]:
    """The paper's KITTI split: 40 of 200 pairs for validation (small sets: a fifth, rounded up)."""
    return make_split(names, num_val=paper_num_val(len(names), KITTI_NUM_VAL), seed=seed)


def flyingthings3d_split(names: Sequence[str], seed: int = 0) -> tuple[list[str], list[str]]:
    """The paper's FlyingThings3D split: 100 validation pairs (small sets: a fifth, rounded up)."""
    return make_split(names, num_val=paper_num_val(len(names), FLYINGTHINGS3D_NUM_VAL), seed=seed)


def read_split_file(path: str | os.PathLike) -> list[str]:
    """Pair names listed in a split file (one per line; blank lines and ``#`` comments skipped)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"cannot read split file '{path}': {error}") from error
    names = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            names.append(line)
    if not names:
        raise InputError(f"expected pair names (one per line) in split file '{path}', found none")
    return names


def write_split_file(path: str | os.PathLike, names: Sequence[str], *, header: str = "") -> None:
    """Write ``names`` one per line, after optional ``# header`` comment lines."""
    lines = [f"# {line}" for line in header.splitlines()] + [str(name) for name in names]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def select_split(
    names: Sequence[str],
    split: str | os.PathLike,
    *,
    rule: SplitRule | None = None,
    seed: int = 0,
    dataset: str = "dataset",
) -> list[str]:
    """The names of ``split`` (``"all"``, ``"train"``, ``"val"`` or a split file), in dataset order.

    Names in a split file may carry a ``prefix/`` (as in sample names); the longest suffix that
    names a pair of the dataset is used. Unknown names raise :class:`InputError`.
    """
    names = list(names)
    if isinstance(split, str) and split == "all":
        return names
    if isinstance(split, str) and split in ("train", "val"):
        if rule is None:
            raise InputError(
                f"{dataset} has no predefined {split!r} split; fix by passing split='all' or the "
                "path of a split file (one pair name per line)"
            )
        train, val = rule(names, seed)
        chosen = set(train if split == "train" else val)
        return [name for name in names if name in chosen]
    path = Path(split)
    if not path.is_file():
        raise InputError(
            f"expected split 'all', 'train', 'val' or a split file for {dataset}, "
            f"got {str(split)!r} (no such file)"
        )
    known = set(names)
    wanted = []
    missing = []
    for entry in read_split_file(path):
        parts = entry.split("/")
        match = next(
            ("/".join(parts[i:]) for i in range(len(parts)) if "/".join(parts[i:]) in known), None
        )
        if match is None:
            missing.append(entry)
        else:
            wanted.append(match)
    if missing:
        shown = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
        raise InputError(
            f"split file '{path}' names {len(missing)} pairs not found in {dataset}: {shown}; "
            f"fix by checking the root (it has {len(names)} pairs, e.g. "
            f"{', '.join(names[:3]) or 'none'})"
        )
    chosen = set(wanted)
    return [name for name in names if name in chosen]
