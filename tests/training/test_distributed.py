"""DDP on CPU with the gloo backend: two processes launched by torchrun on 127.0.0.1."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tiny_training import TinyStereoNet, tiny_loss, tiny_samples

from crfstereo.training import TrainConfig, init_distributed, train

HERE = Path(__file__).resolve().parent


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _torchrun(output: Path) -> dict[str, list[dict]]:
    environment = dict(os.environ)
    environment["PYTHONPATH"] = os.pathsep.join(
        [str(HERE), *filter(None, [environment.get("PYTHONPATH")])]
    )
    environment["OMP_NUM_THREADS"] = "1"
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        environment.pop(name, None)
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes=1",
        "--nproc_per_node=2",
        "--master_addr=127.0.0.1",
        f"--master_port={_free_port()}",
        str(HERE / "ddp_worker.py"),
        str(output),
    ]
    completed = subprocess.run(
        command, env=environment, capture_output=True, text=True, timeout=120, check=False
    )
    assert completed.returncode == 0, completed.stderr[-4000:]
    return {
        phase: [torch.load(output / f"{phase}_rank{rank}.pt", weights_only=True) for rank in (0, 1)]
        for phase in ("full", "stopped", "resumed")
    }


def _single_process(output: Path, *, batch_size: int):
    config = TrainConfig(
        epochs=2,
        batch_size=batch_size,
        crop=(8, 8),
        learning_rate=0.01,
        optimizer="adam",
        seed=5,
        checkpoint_every=3,
        log_every=1,
        output_dir=str(output),
        device="cpu",
    )
    torch.manual_seed(100)  # rank 0's initial weights in ddp_worker.py
    return train(TinyStereoNet(), tiny_loss, tiny_samples(16), config=config, progress=False)


@pytest.mark.slow
def test_two_gloo_ranks_match_single_process_and_resume_exactly(tmp_path):
    runs = _torchrun(tmp_path / "ddp")
    rank0, rank1 = runs["full"]
    # Both ranks hold the same parameters, bit for bit.
    for key, value in rank0["model"].items():
        assert torch.equal(value, rank1["model"][key]), key
    # Two ranks with batch 2 take the steps of one process with batch 4 (same seeded order).
    single = _single_process(tmp_path / "single", batch_size=4)
    for key, value in single.model.state_dict().items():
        torch.testing.assert_close(rank0["model"][key], value, rtol=1e-5, atol=1e-6)
    ddp_losses = [row["loss"] for row in rank0["log"] if "loss" in row]
    single_losses = [row["loss"] for row in single.log if "loss" in row]
    assert len(ddp_losses) == 8
    assert ddp_losses == pytest.approx(single_losses, rel=1e-5, abs=1e-6)
    # Only rank 0 wrote files, and nothing but the expected ones.
    names = {path.name for path in (tmp_path / "ddp" / "full").iterdir()}
    assert names == {"checkpoint.pt", "last.pt", "log.csv"}

    # The DDP run stopped after 5 steps (mid-epoch) and resumed equals the uninterrupted one.
    assert len([row for row in runs["stopped"][0]["log"] if "loss" in row]) == 5
    for resumed in runs["resumed"]:
        for key, value in rank0["model"].items():
            assert torch.equal(resumed["model"][key], value), key
        assert resumed["log"] == rank0["log"]


def test_single_process_context_without_torchrun(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    context = init_distributed(device="cpu")
    assert (context.rank, context.world_size, context.is_main) == (0, 1, True)
    assert not context.is_distributed


def test_missing_torchrun_variables(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    monkeypatch.delenv("RANK", raising=False)
    with pytest.raises(ValueError, match="torchrun"):
        init_distributed(device="cpu")
