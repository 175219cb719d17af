"""The ``crfstereo`` command line: argument parsing only; every command calls a library function.

One module per command family (``evaluate``: score, evaluate, table; ``predict``; ``train``:
calibrate, train, train-mccnn, train-dispnet, pseudo-label; ``demo``: demo, warmup, plot;
``bench``), each with a ``COMMANDS`` mapping of its command names to the function that adds the
subparser (whose handler ``args.handler(args) -> int`` only turns arguments into a library call);
the options several commands share are defined once in ``_options``. User errors (bad files, bad
options, wrong dataset layout) print one line ``crfstereo: error: …`` and exit with status 2,
without a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from crfstereo.cli import bench, demo, evaluate, predict, train
from crfstereo.cli._options import positive_int
from crfstereo.errors import InputError

__all__ = ["main", "build_parser"]

# The commands in the order ``crfstereo --help`` lists them.
COMMAND_ORDER = (
    "score",
    "evaluate",
    "predict",
    "pseudo-label",
    "demo",
    "warmup",
    "calibrate",
    "train",
    "train-mccnn",
    "train-dispnet",
    "table",
    "plot",
    "bench",
)
_FAMILIES = (evaluate, predict, train, demo, bench)


def build_parser() -> argparse.ArgumentParser:
    from crfstereo import __version__
    from crfstereo.runtime import LATTICE_BUFFER_CHOICES

    parser = argparse.ArgumentParser(
        prog="crfstereo",
        description="Deep stereo matching with dense CRF priors: MC-CNN cost, dense CRF, SGM.",
    )
    parser.add_argument("--version", action="version", version=f"crfstereo {__version__}")
    parser.add_argument(
        "--threads",
        type=positive_int,
        help="CPU threads for torch and the compiled kernels (default: the cores this process "
        "may use, from its CPU affinity)",
    )
    parser.add_argument(
        "--lattice-buffers",
        choices=LATTICE_BUFFER_CHOICES,
        default="auto",
        help="precision of the CRF appearance lattice's buffers in the pipelines (and bench "
        "crf --config shipped): auto (default) = float16 in inference where the compiled CPU "
        "kernels run them, else what the CRF config names; float32 = the configs' own "
        "(the published tables' setting). Sums are float32 either way (docs/crf.md)",
    )
    parser.add_argument(
        "--reuse-memory",
        action="store_true",
        help="keep freed memory in the process for reuse (Linux/glibc): no page faults for "
        "repeated large tensors, faster CRF and batch runs, higher peak memory "
        "(see docs/crf.md)",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    added = {name: add for family in _FAMILIES for name, add in family.COMMANDS.items()}
    assert sorted(added) == sorted(COMMAND_ORDER), sorted(added)
    for name in COMMAND_ORDER:
        added[name](commands)
    return parser


# Commands that run no compiled kernel: they need not import Numba for the compilation notice.
_COMMANDS_WITHOUT_KERNELS = ("score", "evaluate", "plot")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from crfstereo.runtime import set_lattice_buffers, set_num_threads

    set_num_threads(args.threads)
    set_lattice_buffers(args.lattice_buffers)
    if args.command not in _COMMANDS_WITHOUT_KERNELS:
        from crfstereo.runtime import announce_first_compilation

        announce_first_compilation()  # one line before a cold cache's compilation wait
    if args.reuse_memory:
        from crfstereo.runtime import reuse_freed_memory

        if not reuse_freed_memory():
            print(
                "crfstereo: note: --reuse-memory needs Linux with glibc; ignored", file=sys.stderr
            )
    try:
        return args.handler(args)
    except KeyboardInterrupt:
        # Ctrl-C: files are written atomically, so a rerun continues (predict --dataset).
        print("crfstereo: interrupted", file=sys.stderr)
        return 130
    except InputError as error:
        print(f"crfstereo: error: {error}", file=sys.stderr)
        return 2
    except (FileExistsError, NotADirectoryError) as error:
        # mkdir where a file is in the way (e.g. --output FILE/x.pfm, --output FILE for a folder)
        print(
            f"crfstereo: error: cannot create the folder '{error.filename}': a file of that name "
            "(or above it) is in the way; fix by choosing another output path",
            file=sys.stderr,
        )
        return 2
    except OSError as error:
        if error.filename is None:
            raise
        print(f"crfstereo: error: {error.strerror}: '{error.filename}'", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
