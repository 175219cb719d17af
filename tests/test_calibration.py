import json

import pytest

from crfstereo import calibration
from crfstereo.calibration import calibrate_crf, calibration_pairs, crf_bad3
from crfstereo.cost.classical import census_cost
from crfstereo.crf.mean_field import MeanFieldConfig
from crfstereo.data.synthetic import SyntheticStereo


def _census_similarity(left, right, max_disparity):
    cost, mask = census_cost(left, right, max_disparity)
    return -cost, mask


@pytest.fixture(scope="module")
def pairs():
    dataset = SyntheticStereo(num_samples=2, height=32, width=48, max_disparity=10, seed=5)
    return calibration_pairs(dataset, _census_similarity, num_pairs=2)


BASE = MeanFieldConfig(num_iterations=2, unary_scale=20.0)


def test_calibration_does_not_get_worse_and_logs_every_evaluation(pairs, tmp_path):
    log = tmp_path / "calibration.jsonl"
    result = calibrate_crf(pairs, base_config=BASE, max_evaluations=8, log_path=log,
                           progress=False)  # fmt: skip
    assert result.objective <= result.initial_objective
    assert result.objective == pytest.approx(crf_bad3(result.config, pairs))
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(lines) == result.num_evaluations and lines[0]["theta_alpha"] == pytest.approx(
        BASE.theta_alpha
    )


def test_resume_replays_the_log_without_new_evaluations(pairs, tmp_path, monkeypatch):
    log = tmp_path / "calibration.jsonl"
    first = calibrate_crf(pairs, base_config=BASE, max_evaluations=6, log_path=log,
                          progress=False)  # fmt: skip
    calls = []
    original = calibration.crf_bad3
    monkeypatch.setattr(calibration, "crf_bad3", lambda *a: calls.append(1) or original(*a))
    again = calibrate_crf(pairs, base_config=BASE, max_evaluations=6, log_path=log,
                          progress=False)  # fmt: skip
    assert calls == [] and again.config == first.config


def test_interrupted_last_line_is_evaluated_again(pairs, tmp_path):
    log = tmp_path / "calibration.jsonl"
    calibrate_crf(pairs, base_config=BASE, max_evaluations=4, log_path=log, progress=False)
    text = log.read_text()
    log.write_text(text[: len(text) - 20])  # cut the last line as a kill would
    result = calibrate_crf(pairs, base_config=BASE, max_evaluations=4, log_path=log,
                           progress=False)  # fmt: skip
    assert result.num_evaluations >= 4


def test_unary_scale_can_be_searched_as_a_sixth_value(pairs):
    result = calibrate_crf(pairs, base_config=BASE, max_evaluations=8, progress=False,
                           calibrate_unary_scale=True)  # fmt: skip
    assert len(result.history[0]["x"]) == 6
    assert result.objective <= result.initial_objective
