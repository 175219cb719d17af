"""Atomic, resumable checkpoints.

A checkpoint is a plain ``dict`` written with :func:`torch.save` and read back with
``weights_only=True`` (so loading one never runs code). The training loop stores in it:

- ``"model"``: the model's ``state_dict`` without DDP's ``module.`` prefixes
  (see :func:`unwrap_model`);
- ``"optimizer"``: the optimiser's ``state_dict``;
- ``"config"``: the frozen :class:`~crfstereo.training.TrainConfig` as a dict, plus any
  ``"model_config"`` the caller passes, so loading needs no flags;
- ``"epoch"`` (the epoch in progress, 0-based), ``"step_in_epoch"`` (batches of that epoch already
  applied) and ``"global_step"``;
- ``"rng"``: the torch, CUDA, NumPy and Python generator states of every rank
  (:func:`capture_rng_state`); the data order itself is a pure function of ``(seed, epoch)``, so
  it needs no saved state;
- ``"log"``: the list of logged rows so far.
"""

from __future__ import annotations

import os
import pickle
import random
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from crfstereo.errors import InputError

__all__ = [
    "capture_rng_state",
    "copy_checkpoint",
    "load_checkpoint",
    "restore_rng_state",
    "save_checkpoint",
    "unwrap_model",
]


def unwrap_model(model: nn.Module) -> nn.Module:
    """The module inside a ``DistributedDataParallel`` / ``DataParallel`` wrapper (or ``model``)."""
    while True:
        if isinstance(model, nn.parallel.DistributedDataParallel | nn.DataParallel):
            model = model.module
        elif hasattr(model, "_orig_mod"):  # torch.compile
            model = model._orig_mod
        else:
            return model


def save_checkpoint(path: str | os.PathLike[str], state: dict[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically.

    The bytes go to a temporary file in the same folder, are flushed and ``fsync``-ed, and the file
    is then renamed over ``path`` with :func:`os.replace`; a reader (or a run killed mid-write)
    sees either the previous checkpoint or the new one, never half a file.

    Args:
        path: destination file; its folder is created if needed.
        state: a dict of tensors, numbers, strings, lists, tuples and dicts (what
            ``torch.load(weights_only=True)`` accepts).

    Returns:
        The path written.
    """
    if not isinstance(state, dict):
        raise InputError(
            f"expected a dict as checkpoint state, got {type(state).__name__}; fix by wrapping "
            "the values in a dict"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            torch.save(state, stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    # Make the rename itself durable (POSIX); harmless where directories cannot be opened.
    try:
        directory = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(directory)
    except OSError:
        pass
    finally:
        os.close(directory)
    return path


def copy_checkpoint(source: str | os.PathLike[str], destination: str | os.PathLike[str]) -> Path:
    """Make ``destination`` a copy of ``source`` atomically (a hard link when possible).

    A hard link costs no space or time, and stays valid when ``source`` is later replaced by
    :func:`save_checkpoint` (which swaps in a new file rather than rewriting the old one).
    """
    source, destination = Path(source), Path(destination)
    handle, temporary = tempfile.mkstemp(
        prefix=f".{destination.name}.", suffix=".tmp", dir=destination.parent
    )
    os.close(handle)
    os.unlink(temporary)
    try:
        try:
            os.link(source, temporary)
        except OSError:  # file systems without hard links
            shutil.copyfile(source, temporary)
        os.replace(temporary, destination)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return destination


def load_checkpoint(
    path: str | os.PathLike[str], *, map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises:
        InputError: the file is missing, truncated, or not a checkpoint (the message names it).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(
            f"expected a checkpoint file at '{path}', got no such file; fix by pointing to the "
            "checkpoint.pt written by training, or start without resume"
        )
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, OSError) as error:
        raise InputError(
            f"expected a torch checkpoint in '{path}', got an unreadable file ({error}); fix by "
            "deleting it and resuming from another checkpoint (last.pt) or starting afresh"
        ) from error
    if not isinstance(state, dict):
        raise InputError(
            f"expected a dict in checkpoint '{path}', got {type(state).__name__}; fix by using a "
            "checkpoint written by crfstereo.training.save_checkpoint"
        )
    return state


def capture_rng_state() -> dict[str, Any]:
    """The torch, CUDA (if initialised), NumPy and Python generator states, checkpoint-safe."""
    numpy_state = np.random.get_state(legacy=True)  # noqa: NPY002 (user code's global RNG)
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        # (name, keys, position, has_gauss, cached_gaussian); keys as a tensor so that
        # torch.load(weights_only=True) accepts it.
        "numpy": (
            numpy_state[0],
            torch.from_numpy(numpy_state[1].astype(np.int64)),
            int(numpy_state[2]),
            int(numpy_state[3]),
            float(numpy_state[4]),
        ),
        "python": _to_lists(random.getstate()),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    torch.set_rng_state(state["torch"])
    name, keys, position, has_gauss, cached = state["numpy"]
    keys = keys.numpy().astype(np.uint32)
    np.random.set_state((name, keys, position, has_gauss, cached))  # noqa: NPY002
    random.setstate(_to_tuples(state["python"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _to_lists(value: Any) -> Any:
    return [_to_lists(item) for item in value] if isinstance(value, tuple | list) else value


def _to_tuples(value: Any) -> Any:
    return tuple(_to_tuples(item) for item in value) if isinstance(value, list) else value
