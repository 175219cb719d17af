"""What several commands share, defined once: the subparser of a command (its help text the
handler's docstring), argument types, the device and training-data options, the training
datasets they name, the options passed on under their own names, and the printing of JSON and
failed pairs."""

from __future__ import annotations

import argparse
import inspect
import json
import sys

from crfstereo.errors import InputError

__all__ = [
    "add_command",
    "add_device_option",
    "add_training_data_options",
    "given",
    "passed",
    "non_negative_int",
    "positive_float",
    "positive_int",
    "print_failures",
    "print_json",
    "size",
    "training_datasets",
]


def positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text}")
    return value


def positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def size(text: str) -> tuple[int, int]:
    try:
        height, width = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected HEIGHTxWIDTH, e.g. 256x512, got {text}"
        ) from None
    if height <= 0 or width <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive HEIGHTxWIDTH, got {text}")
    return height, width


def training_datasets(args: argparse.Namespace, split: str | None):
    """The ``--dataset``/``--root`` dataset (``split`` applied), plus ``--synthetic N`` pairs."""
    from torch.utils.data import ConcatDataset

    from crfstereo.data import build_dataset

    parts = []
    if args.dataset:
        options = {"split": split} if split else {}
        parts.append(build_dataset(args.dataset, args.root, **options))
    if getattr(args, "synthetic", 0):
        parts.append(
            build_dataset(
                "synthetic",
                None,
                num_samples=args.synthetic,
                max_disparity=args.max_disparity or 64,
                seed=args.seed,
            )
        )
    if not parts:
        raise InputError("expected --dataset NAME --root DIR and/or --synthetic N")
    return parts[0] if len(parts) == 1 else ConcatDataset(parts)


def print_json(payload: object) -> None:
    print(json.dumps(payload, indent=2, sort_keys=False))


def print_failures(failures, what: str) -> None:
    for failure in failures:
        print(f"crfstereo: {what} {failure.name}: {failure.reason}", file=sys.stderr)


def _destination(option: str) -> str:
    """The ``args`` attribute of an option or positional: ``--output-dir`` -> ``output_dir``,
    ``LEFT`` -> ``left``."""
    return option.lstrip("-").replace("-", "_").lower()


def given(args: argparse.Namespace, *options: str) -> list[str]:
    """Those of ``options`` (``--name``, or a positional's ``NAME``) that were given (not None)."""
    return [option for option in options if getattr(args, _destination(option)) is not None]


def passed(args: argparse.Namespace, names: str) -> dict[str, object]:
    """``{name: args.name}`` for the space-separated ``names``: the options a library call takes
    under their own names (``**passed(args, "weights preset device")``)."""
    return {name: getattr(args, name) for name in names.split()}


def add_training_data_options(
    parser: argparse.ArgumentParser, *, split: str | None, validation: bool
) -> None:
    """``--dataset --root --split --synthetic --max-disparity --seed`` (+ validation options)."""
    parser.add_argument("--dataset", help="dataset name, e.g. kitti2015")
    parser.add_argument("--root", help="dataset root folder")
    parser.add_argument(
        "--split", default=split, help=f"training split (default {split or 'all'}) or a file"
    )
    parser.add_argument("--synthetic", type=int, default=0, help="add N synthetic pairs")
    parser.add_argument(
        "--max-disparity", type=positive_int, help="labels D (synthetic pairs: their range)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed (also of synthetic pairs)")
    if validation:
        parser.add_argument("--val-split", default="val", help="validation split (default val)")
        parser.add_argument("--val-pairs", type=positive_int, help="validate on at most N")


def add_device_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--device",
        default="auto",
        help="torch device: auto (default: cuda when available, else cpu), cpu, cuda, cuda:N, mps",
    )


def add_command(commands, name: str, handler) -> argparse.ArgumentParser:
    """The subparser of command ``name``, run by ``handler(args) -> int``.

    The handler's docstring is the command's text: its first paragraph the one-line help of
    ``crfstereo --help``, the rest the description of ``crfstereo NAME --help`` (argparse
    refills both, so their line breaks are free; under ``python -OO`` both are empty).
    """
    summary, _, description = inspect.cleandoc(handler.__doc__ or "").partition("\n\n")
    parser = commands.add_parser(name, help=summary, description=description or None)
    parser.set_defaults(handler=handler)
    return parser
