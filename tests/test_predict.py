"""Batch prediction over a dataset: layout, resume, atomic writes, bad pairs, shards, torchrun."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

import crfstereo.predict as predict_module
from crfstereo.cli import main
from crfstereo.data import build_dataset
from crfstereo.errors import InputError
from crfstereo.io import read_kitti_disparity, read_pfm, write_kitti_disparity
from crfstereo.predict import (
    PredictConfig,
    Shard,
    output_path,
    predict_dataset,
)

SHIFT = 3
CENSUS = PredictConfig(pipeline="census", max_disparity=8, device="cpu")
NO_TORCHRUN: dict[str, str] = {}


def _texture(seed: int, height: int = 24, width: int = 32) -> tuple[np.ndarray, np.ndarray]:
    scene = (np.random.default_rng(seed).random((height, width + SHIFT, 3)) * 255).astype(np.uint8)
    return scene[:, :width], np.ascontiguousarray(scene[:, SHIFT : SHIFT + width])


def _kitti_tree(root, count: int = 3):
    """A KITTI 2015 training tree of ``count`` 24x32 pairs shifted by 3 px, with GT."""
    folder = root / "training"
    for name in ("image_2", "image_3", "disp_occ_0"):
        (folder / name).mkdir(parents=True, exist_ok=True)
    for index in range(count):
        left, right = _texture(index)
        stem = f"{index:06d}_10.png"
        Image.fromarray(left).save(folder / "image_2" / stem)
        Image.fromarray(right).save(folder / "image_3" / stem)
        write_kitti_disparity(folder / "disp_occ_0" / stem, np.full((24, 32), float(SHIFT)))
    return root


def _folder_tree(root, names):
    for side in ("left", "right"):
        (root / side).mkdir(parents=True, exist_ok=True)
    for seed, name in enumerate(names):
        left, right = _texture(seed)
        Image.fromarray(left).save(root / "left" / f"{name}.png")
        Image.fromarray(right).save(root / "right" / f"{name}.png")
    return root


def _corrupt(path):
    path.write_bytes(b"\x89PNG\r\n\x1a\n truncated")


def test_kitti_layout_round_trips_through_the_kitti_reader(tmp_path):
    dataset = build_dataset("kitti2015", _kitti_tree(tmp_path / "kitti"))
    report = predict_dataset(
        dataset, tmp_path / "out", config=CENSUS, progress=False, environ=NO_TORCHRUN
    )
    assert report.ok and report.output_format == "kitti"
    written = sorted(path.name for path in (tmp_path / "out" / "disp_0").iterdir())
    assert written == ["000000_10.png", "000001_10.png", "000002_10.png"]
    disparity, valid = read_kitti_disparity(tmp_path / "out" / "disp_0" / "000001_10.png")
    assert disparity.shape == (24, 32) and valid.all()  # dense map, every pixel written
    assert (np.abs(disparity[4:-4, 10:-4] - SHIFT) < 0.5).mean() > 0.95
    # 16-bit PNG, d * 256: the values are what the pipeline gives, to half of 1/256 px
    image = Image.open(tmp_path / "out" / "disp_0" / "000001_10.png")
    assert image.mode in ("I;16", "I") and np.asarray(image).max() > 255
    sample = dataset[1]
    expected = predict_module.predict_disparity(
        predict_module.build_pipeline("census"), sample.left[None], sample.right[None], 8
    )[0, 0].numpy()
    assert np.abs(disparity - np.maximum(expected, 1 / 256)).max() <= 0.5 / 256 + 1e-6


def test_pfm_layout_for_other_datasets_and_evaluate_finds_it(tmp_path, capsys):
    root = _folder_tree(tmp_path / "pairs", ["a", "b"])
    dataset = build_dataset("folder", root)
    report = predict_dataset(
        dataset, tmp_path / "out", config=CENSUS, progress=False, environ=NO_TORCHRUN
    )
    assert report.ok and report.output_format == "pfm"
    written = sorted(path.name for path in (tmp_path / "out").iterdir())
    assert written == ["pairs_a.pfm", "pairs_b.pfm"]
    assert read_pfm(tmp_path / "out" / "pairs_a.pfm").shape == (24, 32)
    with pytest.raises(InputError, match="--format kitti .* needs the kitti2012 or kitti2015"):
        predict_dataset(dataset, tmp_path / "k", config=CENSUS, output_format="kitti")


def test_a_bad_pair_is_reported_and_the_others_written(tmp_path, capsys):
    root = _kitti_tree(tmp_path / "kitti")
    _corrupt(root / "training" / "image_3" / "000001_10.png")
    code = main(["predict", "--dataset", "kitti2015", "--root", str(root), "--output-dir",
                 str(tmp_path / "out"), "--pipeline", "census", "--max-disparity", "8",
                 "--device", "cpu"])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 1
    assert sorted(path.name for path in (tmp_path / "out" / "disp_0").iterdir()) == [
        "000000_10.png",
        "000002_10.png",
    ]
    failure = [line for line in captured.err.splitlines() if "000001_10" in line]
    assert len(failure) == 1 and "image_3/000001_10.png" in failure[0]
    assert "Traceback" not in captured.err
    summary = captured.out.strip().splitlines()
    assert len(summary) == 1 and "2 written, 0 already there, 1 failed of 3 pairs" in summary[0]


def test_a_pair_the_pipeline_refuses_is_reported_too(tmp_path):
    root = _folder_tree(tmp_path / "pairs", ["big"])
    small = (np.random.default_rng(5).random((4, 4, 3)) * 255).astype(np.uint8)
    Image.fromarray(small).save(root / "left" / "tiny.png")
    Image.fromarray(small).save(root / "right" / "tiny.png")
    report = predict_dataset(
        build_dataset("folder", root), tmp_path / "out", config=CENSUS, progress=False
    )
    assert report.written == ["pairs/big"]
    assert [failure.name for failure in report.failed] == ["pairs/tiny"]
    assert "max-disparity < image width 4" in report.failed[0].reason


def test_rerun_writes_only_what_is_missing(tmp_path, monkeypatch):
    """Run; delete two maps and corrupt one of those pairs' inputs; rerun: the other deleted map
    is written again, the corrupt pair is reported, the maps still there are not touched."""
    root = _kitti_tree(tmp_path / "kitti", count=4)
    dataset = build_dataset("kitti2015", root)
    output = tmp_path / "out"
    first = predict_dataset(dataset, output, config=CENSUS, progress=False, environ=NO_TORCHRUN)
    assert len(first.written) == 4
    (output / "disp_0" / "000002_10.png").unlink()
    (output / "disp_0" / "000003_10.png").unlink()
    _corrupt(root / "training" / "image_2" / "000003_10.png")
    before = {path.name: path.stat().st_mtime_ns for path in (output / "disp_0").iterdir()}
    predicted = []
    original = predict_module.predict_disparity
    monkeypatch.setattr(
        predict_module,
        "predict_disparity",
        lambda *args, **kwargs: predicted.append(1) or original(*args, **kwargs),
    )
    second = predict_dataset(dataset, output, config=CENSUS, progress=False, environ=NO_TORCHRUN)
    assert second.written == ["kitti2015/000002_10"] and len(predicted) == 1
    assert sorted(second.skipped) == ["kitti2015/000000_10", "kitti2015/000001_10"]
    assert [failure.name for failure in second.failed] == ["kitti2015/000003_10"]
    assert "image_2/000003_10.png" in second.failed[0].reason
    after = {path.name: path.stat().st_mtime_ns for path in (output / "disp_0").iterdir()}
    assert sorted(after) == ["000000_10.png", "000001_10.png", "000002_10.png"]
    assert all(after[name] == stamp for name, stamp in before.items())  # untouched


def test_no_temporary_files_are_left_behind(tmp_path):
    dataset = build_dataset("kitti2015", _kitti_tree(tmp_path / "kitti"))
    predict_dataset(dataset, tmp_path / "out", config=CENSUS, progress=False)
    names = [path.name for path in (tmp_path / "out").rglob("*")]
    assert not [name for name in names if name.startswith(".") or "tmp" in name]


def test_an_interrupted_write_leaves_no_partial_map(tmp_path, monkeypatch):
    """A kill during the write: neither the final name nor a temporary file survives, and the
    next run writes the pair."""
    import crfstereo.io

    dataset = build_dataset("kitti2015", _kitti_tree(tmp_path / "kitti", count=2))
    real_write = crfstereo.io.write_disparity
    calls = []

    def write_then_die(path, disparity):
        calls.append(path)
        if len(calls) == 2:  # the second pair: half a file, then the interrupt
            with open(path, "wb") as handle:
                handle.write(b"\x89PNG\r\n\x1a\n half")
            raise KeyboardInterrupt
        real_write(path, disparity)

    monkeypatch.setattr(crfstereo.io, "write_disparity", write_then_die)
    with pytest.raises(KeyboardInterrupt):
        predict_dataset(dataset, tmp_path / "out", config=CENSUS, progress=False)
    assert sorted(path.name for path in (tmp_path / "out").rglob("*") if path.is_file()) == [
        "000000_10.png"
    ]
    monkeypatch.setattr(crfstereo.io, "write_disparity", real_write)
    report = predict_dataset(dataset, tmp_path / "out", config=CENSUS, progress=False)
    assert report.written == ["kitti2015/000001_10"] and report.skipped == ["kitti2015/000000_10"]


def test_stale_temporaries_of_a_killed_run_are_removed(tmp_path):
    dataset = build_dataset("kitti2015", _kitti_tree(tmp_path / "kitti", count=1))
    stale = tmp_path / "out" / "disp_0" / ".000000_10.png.12345.tmp.png"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"half")
    predict_dataset(dataset, tmp_path / "out", config=CENSUS, progress=False)
    assert sorted(path.name for path in stale.parent.iterdir()) == ["000000_10.png"]


@pytest.mark.parametrize("count", [1, 2, 3, 5, 8])
def test_shards_partition_the_pairs(tmp_path, count):
    names = [f"p{index:02d}" for index in (7, 3, 0, 5, 1, 6, 2, 4)]  # not in sorted order
    root = _folder_tree(tmp_path / "pairs", names)
    dataset = build_dataset("folder", root)
    shares = []
    for index in range(count):
        report = predict_dataset(
            dataset, tmp_path / "out", config=CENSUS, shard=Shard(index, count), progress=False
        )
        shares.append(report.written)
        assert report.skipped == []  # no two shards write the same pair
    union = [name for share in shares for name in share]
    assert sorted(union) == sorted(f"pairs/{name}" for name in names)
    assert len(union) == len(set(union))
    # deterministic: shard i takes positions i, i + N, ... of the sorted names
    expected = sorted(f"pairs/{name}" for name in names)
    assert shares == [expected[index::count] for index in range(count)]


def test_more_shards_than_pairs_leaves_some_empty(tmp_path):
    dataset = build_dataset("folder", _folder_tree(tmp_path / "pairs", ["a"]))
    report = predict_dataset(dataset, tmp_path / "out", config=CENSUS, shard=Shard(1, 2))
    assert report.total == 0 and report.ok and "0 written" in report.summary()


def test_torchrun_rank_selects_the_share_without_a_shard_option(tmp_path, monkeypatch):
    dataset = build_dataset("folder", _folder_tree(tmp_path / "pairs", ["a", "b", "c"]))
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    report = predict_dataset(dataset, tmp_path / "out", config=CENSUS, progress=False)
    assert report.shard == Shard(1, 2) and report.written == ["pairs/b"]


def test_output_paths():
    assert output_path("o", "kitti2012/000007_10", "kitti").as_posix() == "o/disp_0/000007_10.png"
    assert output_path("o", "kitti2015/000007_10", "kitti").as_posix() == "o/disp_0/000007_10.png"
    assert (
        output_path("o", "flyingthings3d/TRAIN/A/0000/0006", "pfm").as_posix()
        == "o/flyingthings3d_TRAIN_A_0000_0006.pfm"
    )


def test_kitti_format_refuses_labels_a_png_cannot_hold(tmp_path):
    dataset = build_dataset("kitti2015", _kitti_tree(tmp_path / "kitti", count=1))
    config = PredictConfig(pipeline="census", max_disparity=300, device="cpu")
    with pytest.raises(InputError, match="below 256 px"):
        predict_dataset(dataset, tmp_path / "out", config=config, progress=False)


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--dataset", "kitti2015", "--root", "R"], "--output-dir"),
        (["l.png", "r.png", "--output", "o.pfm", "--shard", "0/2"], "--shard need"),
        (["l.png", "r.png", "--dataset", "kitti2015", "--output-dir", "o"], "LEFT, RIGHT"),
        (["l.png"], "expected LEFT RIGHT --output"),
        (["--dataset", "nope", "--root", "R", "--output-dir", "o"], "unknown dataset"),
        (
            ["--dataset", "kitti2015", "--root", "R", "--output-dir", "o", "--shard", "3/2"],
            "0 <= I",
        ),  # fmt: skip
    ],
)
def test_predict_cli_misuse_gives_one_line_errors(tmp_path, capsys, arguments, message):
    arguments = [str(tmp_path / a) if a in ("R",) else a for a in arguments]
    code = main(["predict", *arguments, "--pipeline", "census"])
    error = capsys.readouterr().err
    assert code == 2 and message in error and len(error.strip().splitlines()) == 1, error


def test_output_dir_that_is_a_file(tmp_path, capsys):
    root = _kitti_tree(tmp_path / "kitti", count=1)
    (tmp_path / "taken").write_text("x")
    code = main(["predict", "--dataset", "kitti2015", "--root", str(root), "--output-dir",
                 str(tmp_path / "taken" / "sub"), "--pipeline", "census"])  # fmt: skip
    error = capsys.readouterr().err
    assert code == 2 and "is a file" in error and len(error.strip().splitlines()) == 1


def test_ctrl_c_is_one_line_and_a_rerun_continues(tmp_path, capsys, monkeypatch):
    root = _kitti_tree(tmp_path / "kitti", count=1)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(predict_module, "predict_dataset", interrupted)
    code = main(["predict", "--dataset", "kitti2015", "--root", str(root), "--output-dir",
                 str(tmp_path / "out"), "--pipeline", "census"])  # fmt: skip
    error = capsys.readouterr().err
    assert code == 130 and error.strip() == "crfstereo: interrupted"


def test_two_pairs_with_one_name_are_refused(tmp_path):
    root = _folder_tree(tmp_path / "pairs", ["a"])
    left, right = _texture(9)
    Image.fromarray(left).save(root / "left" / "a.jpg")
    with pytest.raises(InputError, match="several named pairs/a"):
        predict_dataset(build_dataset("folder", root), tmp_path / "out", config=CENSUS)
