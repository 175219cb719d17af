import csv
import json

import numpy as np
import pytest
from PIL import Image

from crfstereo.cli import main
from crfstereo.data.synthetic import SyntheticStereo
from crfstereo.errors import InputError
from crfstereo.io import write_pfm
from crfstereo.table import CSV_COLUMNS, run_table


def test_table_writes_markdown_csv_json_and_html(tmp_path):
    dataset = SyntheticStereo(num_samples=2, height=48, width=72, max_disparity=12, seed=2)
    result = run_table(dataset, output=tmp_path, pipelines=["census", "wta"], progress=False)
    with open(tmp_path / "table.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert [row["pipeline"] for row in rows] == ["MC-CNN–WTA", "Census–WTA"]
    assert {row["post"] for row in rows} == {"no"}
    for row, key in zip(rows, ["wta", "census"], strict=True):
        expected = np.mean([pair["rows"][key]["bad3"] for pair in result.pairs])
        assert float(row["bad3"]) == pytest.approx(expected)
    report = json.loads((tmp_path / "table.json").read_text())
    assert len(report["pairs"]) == 2 and report["rows"][0]["pipeline"] == "MC-CNN–WTA"
    html = (tmp_path / "report.html").read_text()
    assert html.count("<img") == 2 * (1 + 2 * 2)  # per pair: left + two rows x (disparity, error)
    for source in [part.split("'")[0] for part in html.split("src='")[1:]]:
        assert (tmp_path / source).is_file(), source
    assert "| MC-CNN–WTA | no |" in (tmp_path / "table.md").read_text()


def test_table_cli_on_a_plain_folder(tmp_path, capsys):
    generator = np.random.default_rng(1)
    for folder in ("left", "right", "disparity"):
        (tmp_path / "pairs" / folder).mkdir(parents=True)
    scene = (generator.random((40, 70, 3)) * 255).astype(np.uint8)
    Image.fromarray(scene[:, :64]).save(tmp_path / "pairs/left/a.png")
    Image.fromarray(np.ascontiguousarray(scene[:, 4:68])).save(tmp_path / "pairs/right/a.png")
    write_pfm(tmp_path / "pairs/disparity/a.pfm", np.full((40, 64), 4.0, np.float32))
    root, output = str(tmp_path / "pairs"), str(tmp_path / "out")
    code = main(["table", "--dataset", "folder", "--root", root, "--output", output,
                 "--pipelines", "census", "--max-disparity", "8"])  # fmt: skip
    assert code == 0 and "Census–WTA" in capsys.readouterr().out
    assert (tmp_path / "out" / "report.html").is_file()


def test_table_report_shows_the_crf_compatibility(tmp_path):
    dataset = SyntheticStereo(num_samples=1, height=32, width=48, max_disparity=8, seed=3)
    run_table(dataset, output=tmp_path, pipelines=["crf"], progress=False)
    assert (tmp_path / "images" / "compatibility.png").is_file()
    assert "images/kernel_weights.png" in (tmp_path / "report.html").read_text()


def test_unknown_table_pipeline_is_rejected(tmp_path):
    dataset = SyntheticStereo(num_samples=1, height=32, width=48, max_disparity=8)
    with pytest.raises(InputError, match="unknown table pipeline"):
        run_table(dataset, output=tmp_path, pipelines=["nope"], progress=False)


def _folder_with_a_bad_pair(tmp_path):
    """Folder dataset: a and c fine (shift 4), b with a truncated right image."""
    generator = np.random.default_rng(1)
    for folder in ("left", "right", "disparity"):
        (tmp_path / "pairs" / folder).mkdir(parents=True)
    for name in ("a", "b", "c"):
        scene = (generator.random((40, 70, 3)) * 255).astype(np.uint8)
        Image.fromarray(scene[:, :64]).save(tmp_path / f"pairs/left/{name}.png")
        Image.fromarray(np.ascontiguousarray(scene[:, 4:68])).save(
            tmp_path / f"pairs/right/{name}.png"
        )
        write_pfm(tmp_path / f"pairs/disparity/{name}.pfm", np.full((40, 64), 4.0, np.float32))
    (tmp_path / "pairs/right/b.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    return tmp_path / "pairs"


def test_table_skips_and_reports_a_bad_pair(tmp_path, capsys):
    root, output = str(_folder_with_a_bad_pair(tmp_path)), str(tmp_path / "out")
    code = main(["table", "--dataset", "folder", "--root", root, "--output", output,
                 "--pipelines", "census", "--max-disparity", "8"])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 1 and "Traceback" not in captured.err
    assert [line for line in captured.err.splitlines() if "pairs/b" in line][0].count("b.png")
    assert "(2 pairs, 1 failed and not counted)" in captured.out
    report = json.loads((tmp_path / "out" / "table.json").read_text())
    assert [pair["name"] for pair in report["pairs"]] == ["pairs/a", "pairs/c"]
    assert report["failed"][0]["name"] == "pairs/b" and "b.png" in report["failed"][0]["reason"]
    assert "Failed and not counted (1):" in (tmp_path / "out" / "table.md").read_text()


def test_evaluate_skips_and_reports_bad_pairs(tmp_path, capsys):
    root = _folder_with_a_bad_pair(tmp_path)
    predictions = tmp_path / "predictions"
    predictions.mkdir()
    write_pfm(predictions / "a.pfm", np.full((40, 64), 4.0, np.float32))
    write_pfm(predictions / "b.pfm", np.full((40, 64), 4.0, np.float32))
    # c: no prediction at all
    scores = tmp_path / "scores.json"
    code = main(["evaluate", "--dataset", "folder", "--root", str(root), "--predictions",
                 str(predictions), "--json", str(scores)])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 1 and "Traceback" not in captured.err
    assert "pairs/a: bad1 0.00 %" in captured.out
    assert "mean over 1 images" in captured.out and "(2 failed, not counted)" in captured.out
    errors = captured.err.strip().splitlines()
    assert len(errors) == 2 and "b.png" in errors[0] and "no prediction for pair" in errors[1]
    report = json.loads(scores.read_text())
    assert [failure["name"] for failure in report["failed"]] == ["pairs/b", "pairs/c"]


def test_table_passes_the_subpixel_readout_to_the_crf_rows_only(tmp_path, monkeypatch):
    from crfstereo import table

    built = []
    original = table.build_pipeline

    def recording(name, **options):
        built.append((name, options.get("subpixel")))
        return original(name, **options)

    monkeypatch.setattr(table, "build_pipeline", recording)
    dataset = SyntheticStereo(num_samples=1, height=32, width=48, max_disparity=8, seed=2)
    run_table(dataset, output=tmp_path, pipelines=["wta", "crf"], progress=False,
              subpixel="cost-parabola")  # fmt: skip
    assert sorted(built) == [("crf", "cost-parabola"), ("crf", "cost-parabola"), ("wta", None)]
