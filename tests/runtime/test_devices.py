"""--device: auto, existing devices, and one-line errors naming the devices that exist."""

import pytest
import torch

from crfstereo.cli import main
from crfstereo.errors import InputError
from crfstereo.runtime.devices import available_devices, resolve_device


def test_auto_and_none_pick_cuda_when_available_else_cpu():
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected
    assert resolve_device(None).type == expected
    assert resolve_device("cpu") == torch.device("cpu") == resolve_device(" CPU ")
    assert available_devices()[0] == "cpu"


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks a torch without a usable GPU")
def test_cuda_without_a_gpu_names_the_devices_that_exist():
    with pytest.raises(InputError, match=r"asks for a CUDA GPU.*devices that exist here: cpu"):
        resolve_device("cuda")


@pytest.mark.parametrize("name", ["gpu", "cuda:x", "meta", "banana"])
def test_unknown_device_strings(name):
    with pytest.raises(InputError, match="expected --device auto, cpu, cuda, cuda:N or mps"):
        resolve_device(name)


def test_cuda_index_and_local_rank(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device("cuda", local_rank=1) == torch.device("cuda", 1)
    assert resolve_device("auto", local_rank=1) == torch.device("cuda", 1)
    assert resolve_device("cuda:0", local_rank=1) == torch.device("cuda", 0)  # explicit wins
    assert resolve_device("cuda") == torch.device("cuda", 0)
    with pytest.raises(InputError, match="GPU 3, but this machine has 2.*cuda:0, cuda:1"):
        resolve_device("cuda:3")
    with pytest.raises(InputError, match="GPU 2"):
        resolve_device("cuda", local_rank=2)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks a torch without a usable GPU")
@pytest.mark.parametrize(
    "command",
    [
        ["predict", "L", "R", "--output", "o.pfm"],
        ["predict", "--dataset", "kitti2015", "--root", "D", "--output-dir", "o"],
        ["table", "--dataset", "synthetic"],
        ["train-mccnn", "--synthetic", "1"],
    ],
)
def test_cli_device_cuda_without_cuda_is_a_one_line_error(tmp_path, capsys, command):
    """No traceback, exit status 2, before any file is read or network loaded."""
    command = [str(tmp_path / part) if part in ("L", "R", "D") else part for part in command]
    code = main([*command, "--device", "cuda"])
    error = capsys.readouterr().err
    assert code == 2 and len(error.strip().splitlines()) == 1, error
    assert "devices that exist here: cpu" in error and "Traceback" not in error
