import json

import pytest

from crfstereo import calibration
from crfstereo.calibration import (
    OBJECTIVES,
    calibrate_crf,
    calibration_pairs,
    crf_bad3,
    crf_errors,
    crf_objective,
)
from crfstereo.cost.classical import census_cost
from crfstereo.crf.mean_field import MeanFieldConfig
from crfstereo.data.synthetic import SyntheticStereo
from crfstereo.errors import InputError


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
    value, errors = crf_objective(result.config, pairs)  # default: bad1 + bad3
    assert result.objective == pytest.approx(value)
    assert value == pytest.approx(errors["bad1"] + errors["bad3"])
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(lines) == result.num_evaluations and lines[0]["theta_alpha"] == pytest.approx(
        BASE.theta_alpha
    )
    assert lines[0]["objective_name"] == "bad1+bad3" and lines[0]["subpixel"] == "cost-parabola"
    assert lines[0]["objective"] == pytest.approx(lines[0]["bad1"] + lines[0]["bad3"])


@pytest.mark.parametrize("objective", list(OBJECTIVES))
def test_each_objective_is_its_error(pairs, objective):
    value, errors = crf_objective(BASE, pairs, objective)
    expected = errors["bad1"] + errors["bad3"] if objective == "bad1+bad3" else errors[objective]
    assert value == pytest.approx(expected)
    assert 0 <= errors["bad3"] <= errors["bad1"] <= 100 and errors["epe"] >= 0


def test_bad3_of_the_integer_argmax_is_the_papers_objective(pairs):
    assert crf_objective(BASE, pairs, "bad3", subpixel="none")[0] == crf_bad3(BASE, pairs)
    integer = crf_errors(BASE, pairs, subpixel="none")
    refined = crf_errors(BASE, pairs, subpixel="cost-parabola")
    assert refined["epe"] != integer["epe"]  # the read-out changes what is scored


def test_unknown_objective_and_a_log_of_another_objective_are_refused(pairs, tmp_path):
    with pytest.raises(InputError, match="expected one of: bad3, bad1, bad1\\+bad3, epe"):
        crf_objective(BASE, pairs, "bad2")
    log = tmp_path / "calibration.jsonl"
    calibrate_crf(pairs, base_config=BASE, max_evaluations=2, log_path=log, progress=False,
                  objective="bad3")  # fmt: skip
    with pytest.raises(InputError, match="holds objective 'bad3'.*pass another --log"):
        calibrate_crf(pairs, base_config=BASE, max_evaluations=2, log_path=log, progress=False,
                      objective="epe")  # fmt: skip


def test_resume_replays_the_log_without_new_evaluations(pairs, tmp_path, monkeypatch):
    log = tmp_path / "calibration.jsonl"
    first = calibrate_crf(pairs, base_config=BASE, max_evaluations=6, log_path=log,
                          progress=False)  # fmt: skip
    calls = []
    original = calibration.crf_objective
    monkeypatch.setattr(
        calibration, "crf_objective", lambda *a, **k: calls.append(1) or original(*a, **k)
    )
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
