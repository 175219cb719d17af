"""Which torch device a command runs on: ``--device auto|cpu|cuda|cuda:N|mps``.

:func:`resolve_device` turns the user's choice into a :class:`torch.device` that exists on this
machine, or raises :class:`~crfstereo.errors.InputError` naming the devices that do (a torch built
without CUDA would otherwise fail deep inside with an assertion).

Example:
    >>> from crfstereo.runtime.devices import resolve_device
    >>> resolve_device("cpu")
    device(type='cpu')
"""

from __future__ import annotations

import torch

from crfstereo.errors import InputError

__all__ = ["AUTO", "available_devices", "resolve_device"]

AUTO = "auto"


def _mps_available() -> bool:
    backend = getattr(torch.backends, "mps", None)
    return bool(backend is not None and backend.is_available())


def available_devices() -> list[str]:
    """The devices this process can use: ``cpu``, then ``cuda:0 … cuda:N-1``, then ``mps``."""
    devices = ["cpu"]
    if torch.cuda.is_available():
        devices += [f"cuda:{index}" for index in range(torch.cuda.device_count())]
    if _mps_available():
        devices.append("mps")
    return devices


def _why_no_cuda() -> str:
    if torch.version.cuda is None:
        return f"this torch {torch.__version__} was built without CUDA"
    return f"torch {torch.__version__} (CUDA {torch.version.cuda}) finds no usable GPU"


def resolve_device(
    name: str | torch.device | None = AUTO, *, local_rank: int | None = None
) -> torch.device:
    """The device ``name`` stands for, checked to exist here.

    Args:
        name: ``"auto"`` or ``None`` (CUDA when available, else CPU), ``"cpu"``, ``"cuda"``,
            ``"cuda:N"``, ``"mps"``, or a :class:`torch.device`.
        local_rank: the process's ``LOCAL_RANK`` under ``torchrun``; a CUDA choice without an
            index then means ``cuda:LOCAL_RANK`` (one GPU per process).

    Raises:
        InputError: an unknown device string, or a device that does not exist on this machine;
            the message lists the ones that do.
    """
    if isinstance(name, str):
        name = name.strip().lower()  # "CPU", " cuda:0" as the user typed them
    if name is None or name == AUTO:
        name = "cuda" if torch.cuda.is_available() else "cpu"
    exist = ", ".join(available_devices())
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise InputError(
            f"expected --device auto, cpu, cuda, cuda:N or mps, got {str(name)!r}; devices that "
            f"exist here: {exist}"
        ) from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(
                f"--device {name} asks for a CUDA GPU, but {_why_no_cuda()}; devices that exist "
                f"here: {exist} (fix by --device cpu or --device auto)"
            )
        index = device.index if device.index is not None else (local_rank or 0)
        if not 0 <= index < torch.cuda.device_count():
            raise InputError(
                f"--device {name} asks for GPU {index}, but this machine has "
                f"{torch.cuda.device_count()}; devices that exist here: {exist}"
            )
        return torch.device("cuda", index)
    if device.type == "mps" and not _mps_available():
        raise InputError(
            f"--device {name} asks for Apple's MPS, which this torch cannot use here; devices "
            f"that exist here: {exist}"
        )
    if device.type not in ("cpu", "cuda", "mps"):
        raise InputError(
            f"expected --device auto, cpu, cuda, cuda:N or mps, got {str(name)!r}; devices that "
            f"exist here: {exist}"
        )
    return device
