"""Stage timing hooks and the pipeline benchmark's summary."""

from __future__ import annotations

import os
import time

import pytest
import torch

from crfstereo.pipeline import StereoPipeline
from crfstereo.runtime.benchmarking import competing_load, summarize_stages
from crfstereo.runtime.timing import record_stages, stage
from crfstereo.stages import CensusCostStage, WinnerTakeAll


def test_stages_nest_and_add_up():
    with record_stages() as times:
        for _ in range(2):
            with stage("readout"):
                with stage("sgm"):
                    time.sleep(0.01)
    assert set(times) == {"readout", "readout/sgm"}
    assert times["readout"] >= times["readout/sgm"] >= 0.02


def test_stage_outside_recording_records_nothing():
    with stage("cost"):
        pass
    with record_stages() as times:
        pass
    assert times == {}


def test_pipeline_parts_are_timed():
    pipeline = StereoPipeline(cost=CensusCostStage(), readout=WinnerTakeAll())
    left = torch.rand(1, 3, 16, 24)
    with record_stages() as times:
        pipeline(left, left.roll(-2, dims=-1), max_disparity=4)
    assert set(times) == {"cost", "readout"}


def test_crf_pipeline_times_its_crf_parts_and_the_read_out_sgm():
    # the shipped crf pipeline: both views' CRF (Numba engine), the sgm-window read-out
    pytest.importorskip("numba")
    from crfstereo.pipeline import build_pipeline

    torch.manual_seed(0)
    left = torch.rand(1, 3, 24, 40)
    with torch.no_grad(), record_stages() as times:
        build_pipeline("crf")(left, left.roll(-3, dims=-1), max_disparity=8)
    parts = ["filter_build", "lattice", "separable", "softmax", "output"]
    assert {f"crf/{part}" for part in parts} <= set(times)
    assert sum(times[f"crf/{part}"] for part in parts) <= times["crf"]
    assert "readout/sgm" in times
    assert summarize_stages(times, sum(times[p] for p in times if "/" not in p))["sgm"] > 0


def test_summary_splits_readout_into_sgm_and_postprocessing():
    stages = {"cost": 2.0, "crf": 3.0, "readout": 4.0, "readout/sgm": 1.5, "readout/median": 0.5}
    summary = summarize_stages(stages, total=9.5)
    assert summary == {
        "cost": 2.0,
        "crf": 3.0,
        "sgm": 1.5,
        "postprocessing": 2.5,
        "other": 0.5,
        "total": 9.5,
    }


def test_competing_load_runs_and_stops_its_processes():
    with competing_load(1) as pids:
        assert len(pids) == 1
        os.kill(pids[0], 0)  # alive
    with pytest.raises(ProcessLookupError):
        os.kill(pids[0], 0)
