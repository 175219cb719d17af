"""Going through a dataset pair by pair without letting one bad pair stop the run.

``crfstereo predict --dataset``, ``evaluate`` and ``table`` read hundreds of pairs; a truncated
PNG or a missing right view in one of them is reported at the end (:class:`PairFailure`) instead
of aborting the batch. Only user-data errors count as a bad pair (:class:`InputError`, which every
reader raises for unreadable files and wrong sizes, and :class:`OSError`); anything else is a bug
and propagates.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from torch.utils.data import ConcatDataset, Dataset

from crfstereo.data.sample import StereoSample
from crfstereo.errors import InputError

__all__ = [
    "PAIR_ERRORS",
    "PairFailure",
    "describe_error",
    "iter_samples",
    "load_sample",
    "sample_names",
]

# What a bad pair raises: reader and size errors (InputError), and file-system errors.
PAIR_ERRORS: tuple[type[BaseException], ...] = (InputError, OSError)


@dataclass(frozen=True)
class PairFailure:
    """A pair that could not be processed: its sample name and the one-line reason."""

    name: str
    reason: str


def describe_error(error: BaseException) -> str:
    """A one-line reason: the message of an :class:`InputError`, ``strerror: 'file'`` for an
    :class:`OSError`."""
    if isinstance(error, OSError) and error.strerror and error.filename:
        return f"{error.strerror}: '{error.filename}'"
    text = str(error).strip() or type(error).__name__
    return " ".join(text.split())


def sample_names(dataset: Dataset) -> list[str]:
    """The name of every item of ``dataset`` in order, without reading images where the
    dataset knows them (``sample_names`` of the readers, :class:`ConcatDataset` of those);
    otherwise item ``i`` is loaded for its name (``"#i"`` when it cannot be read)."""
    known = getattr(dataset, "sample_names", None)
    if known is not None:
        return list(known)
    if isinstance(dataset, ConcatDataset):
        return [name for part in dataset.datasets for name in sample_names(part)]
    names = []
    for index in range(len(dataset)):
        try:
            names.append(dataset[index].name)
        except PAIR_ERRORS:
            names.append(f"#{index}")
    return names


def iter_samples(
    dataset: Dataset, indices: Sequence[int] | None = None, *, names: Sequence[str] | None = None
) -> Iterator[tuple[str, StereoSample | None, PairFailure | None]]:
    """``(name, sample, None)`` for each readable item, ``(name, None, failure)`` for the others.

    Args:
        dataset: a crfstereo dataset.
        indices: the items to visit, in this order (default: all).
        names: ``sample_names(dataset)`` if the caller already has them.
    """
    names = sample_names(dataset) if names is None else names
    for index in range(len(dataset)) if indices is None else indices:
        sample, failure = load_sample(dataset, index, names[index])
        yield (names[index] if sample is None else sample.name), sample, failure


def load_sample(
    dataset: Dataset, index: int, name: str
) -> tuple[StereoSample | None, PairFailure | None]:
    """``(dataset[index], None)``, or ``(None, failure)`` when the pair cannot be read."""
    try:
        return dataset[index], None
    except PAIR_ERRORS as error:
        return None, PairFailure(name, describe_error(error))
