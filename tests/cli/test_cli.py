"""The CLI contract: option names, JSON keys, one-line errors with exit status 2."""

import json
import platform
import sys

import numpy as np
import pytest
from PIL import Image

from crfstereo.cli import main
from crfstereo.io import write_kitti_disparity, write_pfm

SCORE_KEYS = ["bad1", "bad2", "bad3", "d1", "epe", "density"]


def _pair_files(tmp_path, disparity=3, height=30, width=48, right_width=None):
    generator = np.random.default_rng(0)
    scene = (generator.random((height, width + disparity, 3)) * 255).astype(np.uint8)
    left, right = scene[:, :width], scene[:, disparity:]
    if right_width is not None:
        right = right[:, :right_width]
    Image.fromarray(left).save(tmp_path / "left.png")
    Image.fromarray(np.ascontiguousarray(right)).save(tmp_path / "right.png")
    return tmp_path / "left.png", tmp_path / "right.png"


def test_score_json_matches_a_hand_computation(tmp_path, capsys):
    truth = np.full((4, 5), 10.0, dtype=np.float32)
    truth[0, 0] = 0.0  # invalid
    prediction = truth.copy()
    prediction[1, :] = [10.5, 11.5, 12.5, 13.5, 20.0]  # errors 0.5, 1.5, 2.5, 3.5, 10
    prediction[2, 0] = np.inf  # no estimate: bad, left out of EPE
    write_kitti_disparity(tmp_path / "gt.png", truth, truth > 0)
    write_pfm(tmp_path / "pred.pfm", prediction)
    code = main(
        [
            "score",
            "--prediction",
            str(tmp_path / "pred.pfm"),
            "--ground-truth",
            str(tmp_path / "gt.png"),
            "--json",
        ]
    )
    scores = json.loads(capsys.readouterr().out)
    assert code == 0 and list(scores) == SCORE_KEYS
    evaluated = 19
    assert scores["bad1"] == pytest.approx(100 * 5 / evaluated)  # 1.5, 2.5, 3.5, 10, inf
    assert scores["bad2"] == pytest.approx(100 * 4 / evaluated)
    assert scores["bad3"] == pytest.approx(100 * 3 / evaluated)
    assert scores["d1"] == pytest.approx(100 * 3 / evaluated)  # 5 % of 10 px is below 3 px
    assert scores["epe"] == pytest.approx((0.5 + 1.5 + 2.5 + 3.5 + 10) / 18, rel=1e-5)
    assert scores["density"] == pytest.approx(100 * 18 / evaluated)


def test_predict_writes_a_left_referenced_map(tmp_path, capsys):
    left, right = _pair_files(tmp_path, disparity=3)
    output = tmp_path / "out" / "disparity.pfm"
    code = main(
        [
            "predict",
            str(left),
            str(right),
            "--output",
            str(output),
            "--max-disparity",
            "8",
            "--pipeline",
            "census",
            "--color",
            str(tmp_path / "color.png"),
        ]
    )
    assert code == 0 and "wrote" in capsys.readouterr().out
    from crfstereo.io import read_pfm

    disparity = read_pfm(output)
    assert disparity.shape == (30, 48)
    assert (np.abs(disparity[6:-6, 10:-6] - 3) < 0.5).mean() > 0.95
    assert np.asarray(Image.open(tmp_path / "color.png")).shape == (30, 48, 3)


@pytest.mark.parametrize(
    ("arguments", "message"),
    [(["--max-disparity", "48"], "max-disparity"), (["--pipeline", "nope"], "valid pipelines")],
)
def test_predict_bad_options_give_one_line_errors(tmp_path, capsys, arguments, message):
    left, right = _pair_files(tmp_path)
    output = str(tmp_path / "o.pfm")
    code = main(["predict", str(left), str(right), "--output", output, "--pipeline", "census",
                 *arguments])  # fmt: skip
    error = capsys.readouterr().err
    assert code == 2 and message in error and len(error.strip().splitlines()) == 1


def test_predict_rejects_a_non_positive_max_disparity(tmp_path, capsys):
    left, right = _pair_files(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        main(["predict", str(left), str(right), "--output", "o.pfm", "--max-disparity", "0"])
    assert exit_info.value.code == 2 and "positive integer" in capsys.readouterr().err


def test_predict_mismatched_sizes(tmp_path, capsys):
    left, right = _pair_files(tmp_path, right_width=40)
    code = main(
        [
            "predict",
            str(left),
            str(right),
            "--output",
            str(tmp_path / "o.pfm"),
            "--pipeline",
            "census",
            "--max-disparity",
            "8",
        ]
    )
    error = capsys.readouterr().err
    assert code == 2 and "one size" in error and len(error.strip().splitlines()) == 1


def test_predict_unreadable_image(tmp_path, capsys):
    (tmp_path / "left.png").write_text("not an image")
    code = main(
        [
            "predict",
            str(tmp_path / "left.png"),
            str(tmp_path / "left.png"),
            "--output",
            str(tmp_path / "o.pfm"),
            "--pipeline",
            "census",
        ]
    )
    error = capsys.readouterr().err
    assert code == 2 and "left.png" in error and "Traceback" not in error


def test_score_all_invalid_ground_truth(tmp_path, capsys):
    write_kitti_disparity(tmp_path / "gt.png", np.zeros((3, 3), np.float32), np.zeros((3, 3), bool))
    write_pfm(tmp_path / "pred.pfm", np.ones((3, 3), np.float32))
    code = main(
        [
            "score",
            "--prediction",
            str(tmp_path / "pred.pfm"),
            "--ground-truth",
            str(tmp_path / "gt.png"),
        ]
    )
    assert code == 2 and "valid" in capsys.readouterr().err


def test_evaluate_wrong_root_says_what_was_expected(tmp_path, capsys):
    code = main(
        [
            "evaluate",
            "--dataset",
            "kitti2015",
            "--root",
            str(tmp_path),
            "--predictions",
            str(tmp_path),
        ]
    )
    error = capsys.readouterr().err
    assert code == 2 and "image_2" in error


def test_training_commands_write_files_the_pipelines_read(tmp_path, capsys):
    """train-mccnn -> --weights of wta; calibrate -> a CRF config JSON (smoke scale)."""
    weights = tmp_path / "mccnn.safetensors"
    assert main(["train-mccnn", "--synthetic", "2", "--max-disparity", "12", "--epochs", "1",
                 "--steps-per-epoch", "2", "--output", str(weights)]) == 0  # fmt: skip
    left, right = _pair_files(tmp_path)
    output = tmp_path / "out.png"
    assert main(["predict", str(left), str(right), "--output", str(output), "--max-disparity",
                 "8", "--weights", str(weights)]) == 0  # fmt: skip
    config = tmp_path / "crf.json"
    assert main(["calibrate", "--synthetic", "1", "--max-disparity", "8", "--crop", "32x48",
                 "--iterations", "1", "--max-evaluations", "2", "--log",
                 str(tmp_path / "log.jsonl"), "--output", str(config)]) == 0  # fmt: skip
    assert json.loads(config.read_text())["config"]["num_iterations"] == 1
    assert "bad3" in capsys.readouterr().out


@pytest.mark.parametrize(
    "arguments",
    [
        ["sgm", "--height", "24", "--width", "40", "--disparities", "8"],
        ["crf", "--height", "24", "--width", "40", "--labels", "8", "--iterations", "2"],
    ],
)
def test_bench_prints_json_with_seconds_and_peak_memory(arguments, capsys):
    assert main(["bench", *arguments, "--repeats", "1", "--no-peer", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["seconds"] > 0 and result["peak_mb"] > 0


@pytest.mark.parametrize("layout", ["pixel-major", "label-major"])
def test_bench_crf_records_the_unary_layout(layout, capsys):
    arguments = ["bench", "crf", "--height", "24", "--width", "40", "--labels", "8"]
    arguments += ["--iterations", "2", "--repeats", "1", "--no-backward", "--no-peer", "--json"]
    assert main([*arguments, "--unary-layout", layout]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["unary_layout"] == layout and result["check_passed"]


@pytest.mark.parametrize(
    ("buffers", "expected"),
    [
        ("auto", "permutohedral-fp16"),
        ("float32", "permutohedral"),
        ("bfloat16", "permutohedral-bf16"),
    ],
)
def test_lattice_buffers_flag_sets_the_shipped_crf_filter(buffers, expected, capsys):
    from crfstereo import runtime

    arguments = ["--lattice-buffers", buffers, "bench", "crf", "--height", "24", "--width", "40"]
    arguments += ["--labels", "8", "--iterations", "1", "--repeats", "1", "--no-backward"]
    try:
        assert main([*arguments, "--no-peer", "--config", "shipped", "--json"]) == 0
        assert runtime.lattice_buffers() == buffers
    finally:
        runtime.set_lattice_buffers("auto")
    result = json.loads(capsys.readouterr().out)
    from crfstereo.crf._permutohedral_numba import float16_supported

    if buffers == "auto" and not float16_supported():
        expected = "permutohedral"  # no float16 conversions in this CPU: the config's
    assert result["bilateral_filter"] == expected and result["check_passed"]


def test_reuse_memory_flag_reaches_the_benchmark_children(capsys):
    from crfstereo.runtime import reuse_freed_memory

    try:
        code = main(
            ["--reuse-memory", "bench", "crf", "--height", "24", "--width", "40", "--labels", "8"]
            + ["--iterations", "1", "--repeats", "1", "--no-peer", "--json"]
        )
    finally:
        reuse_freed_memory(False)  # this test process goes back to glibc's defaults
    assert code == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert result["reuse_memory"] is True and result["seconds"] > 0
    glibc = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"
    assert result["reuse_memory_applied"] is glibc


def test_predict_default_max_disparity_on_a_narrow_pair_says_what_to_pass(tmp_path, capsys):
    left, right = _pair_files(tmp_path)  # 48 columns, below the default 128 labels
    code = main(["predict", str(left), str(right), "--output", str(tmp_path / "o.pfm"),
                 "--pipeline", "census"])  # fmt: skip
    error = capsys.readouterr().err
    assert code == 2 and "default of 128 disparity labels" in error and "D < 48" in error


@pytest.mark.parametrize(
    ("output", "extra", "message"),
    [("DIR", [], "is a folder"), ("o.pfm", ["--color", "c.jpg"], "colour map path ending in .png")],
)
def test_predict_output_paths_that_cannot_work(tmp_path, capsys, output, extra, message):
    left, right = _pair_files(tmp_path)
    output = str(tmp_path) if output == "DIR" else str(tmp_path / output)
    code = main(["predict", str(left), str(right), "--output", output, "--pipeline", "census",
                 "--max-disparity", "8", *extra])  # fmt: skip
    error = capsys.readouterr().err
    assert code == 2 and message in error and len(error.strip().splitlines()) == 1


def test_output_below_a_file_says_a_file_is_in_the_way(tmp_path, capsys):
    left, right = _pair_files(tmp_path)
    (tmp_path / "taken").write_text("x")
    code = main(["predict", str(left), str(right), "--output", str(tmp_path / "taken" / "o.pfm"),
                 "--pipeline", "census", "--max-disparity", "8"])  # fmt: skip
    error = capsys.readouterr().err
    assert code == 2 and "a file of that name (or above it) is in the way" in error
    assert len(error.strip().splitlines()) == 1


def test_bench_pipeline_reports_every_stage(tmp_path, capsys):
    from PIL import Image

    g = np.random.default_rng(0)
    texture = (g.random((24, 48, 3)) * 255).astype(np.uint8)
    Image.fromarray(texture).save(tmp_path / "left.png")
    Image.fromarray(np.roll(texture, -2, axis=1)).save(tmp_path / "right.png")
    arguments = ["bench", "pipeline", "--pipeline", "census", str(tmp_path / "left.png"),
                 str(tmp_path / "right.png"), "--max-disparity", "6", "--competing-load", "1",
                 "--json"]  # fmt: skip
    assert main(arguments) == 0
    result = json.loads(capsys.readouterr().out)
    seconds = result["seconds"]
    assert set(seconds) == {"cost", "crf", "sgm", "postprocessing", "other", "total"}
    assert seconds["cost"] > 0 and seconds["total"] >= seconds["cost"]
    assert set(result["stages"]) == {"cost", "readout"}
    assert result["environment"]["competing_processes"] == 1


@pytest.mark.parametrize("module", ["crfstereo", "crfstereo.cli"])
def test_python_dash_m_runs_the_command(module):
    # torchrun -m crfstereo.cli (docs/predict.md) and python -m crfstereo run the same CLI
    import subprocess

    completed = subprocess.run(
        [sys.executable, "-m", module, "--help"], capture_output=True, text=True, check=False
    )
    assert completed.returncode == 0, completed.stderr
    assert completed.stdout.startswith("usage: crfstereo") and "predict" in completed.stdout
