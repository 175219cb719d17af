"""Every benchmark JSON records the machine: the CPU's model and flags among them."""

from __future__ import annotations

import sys

import pytest

from crfstereo.runtime.benchmarking import cpu_description, environment


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/cpuinfo (Linux)")
def test_environment_records_the_cpu_model_and_flags():
    record = environment()
    assert record["cpu_flags"] == cpu_description()["cpu_flags"]
    assert isinstance(record["cpu_flags"], list) and record["cpu_flags"]
    assert all(isinstance(flag, str) and " " not in flag for flag in record["cpu_flags"])
    assert isinstance(record["cpu_model"], str) or record["cpu_model"] is None
