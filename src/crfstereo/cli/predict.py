"""``crfstereo predict``: one pair, or every pair of a dataset (resumable, sharded), with depth and
point clouds from a calibration."""

from __future__ import annotations

import argparse

from crfstereo.cli import _options
from crfstereo.cli._options import positive_float, positive_int
from crfstereo.errors import InputError

__all__ = ["COMMANDS"]


def _cmd_predict(args: argparse.Namespace) -> int:
    """disparity maps: one rectified pair, or every pair of a dataset

    One pair: LEFT RIGHT --output OUT.pfm|png writes a left-referenced disparity map (x_right =
    x_left - d), PFM float32 or KITTI 16-bit PNG by the suffix. A dataset: --dataset NAME --root DIR
    --output-dir OUT writes one map per pair (KITTI: OUT/disp_0/000000_10.png, the submission
    layout; others: OUT/NAME.pfm with '/' as '_'), skips maps already there (a rerun continues),
    writes each map under a temporary name first, reports unreadable pairs at the end (exit status
    1) and shares the pairs between processes with --shard I/N or under torchrun (RANK/WORLD_SIZE;
    --device cuda then uses cuda:LOCAL_RANK). --depth and --point-cloud add depth in metres and a
    coloured PLY point cloud of the left camera, from --calib or --focal/--baseline (one pair) or
    the dataset's calibration (Middlebury 2014, ETH3D, KITTI with its calib folder).
    """
    from crfstereo.predict import PredictConfig

    config = PredictConfig(
        **_options.passed(args, "pipeline max_disparity weights preset post device")
    )
    if args.dataset is not None:
        return _predict_dataset(args, config)
    batch_only = _options.given(args, "--output-dir", "--root", "--split", "--format", "--shard")
    if batch_only:
        raise InputError(
            f"{', '.join(batch_only)} need(s) --dataset NAME; for one pair pass LEFT RIGHT "
            "--output OUT.pfm"
        )
    if args.left is None or args.right is None or args.output is None:
        raise InputError(
            "expected LEFT RIGHT --output OUT.pfm|png for one pair, or --dataset NAME --root DIR "
            "--output-dir OUT for a whole dataset; see crfstereo predict --help"
        )
    from crfstereo.predict import DEFAULT_MAX_DISPARITY, predict_files

    for option, value, expected in (
        ("--depth", args.depth, "DEPTH.pfm|png"),
        ("--point-cloud", args.point_cloud, "CLOUD.ply"),
    ):
        if value is not None and "." not in value:
            raise InputError(
                f"{option} for one pair needs a file name, {expected}, got {value!r} (a bare "
                f"{option} or a format belongs to --dataset)"
            )
    disparity = predict_files(
        args.left,
        args.right,
        args.output,
        config=config,
        color_path=args.color,
        calibration=_calibration_option(args),
        depth_path=args.depth,
        point_cloud_path=args.point_cloud,
    )
    print(
        f"wrote {args.output} ({disparity.shape[1]}x{disparity.shape[0]}, pipeline "
        f"{args.pipeline}, disparity {disparity.min():.2f}..{disparity.max():.2f} px, "
        f"{args.max_disparity or DEFAULT_MAX_DISPARITY} labels)"
    )
    for path in (args.depth, args.point_cloud):
        if path is not None:
            print(f"wrote {path}")
    return 0


def _calibration_option(args: argparse.Namespace):
    """``--calib FILE`` (a path, read by predict_files), ``--focal/--baseline[/--cx/--cy/
    --doffs]`` (a StereoCalibration) or None."""
    plain = _options.given(args, "--focal", "--baseline", "--cx", "--cy", "--doffs")
    if args.calib is not None:
        if plain:
            raise InputError(
                f"give either --calib FILE or {', '.join(plain)}, not both; the file holds "
                "every value"
            )
        return args.calib
    if not plain:
        return None
    if args.focal is None or args.baseline is None:
        raise InputError(
            f"plain calibration values need --focal PX and --baseline M, got only "
            f"{', '.join(plain)}"
        )
    from crfstereo.io import StereoCalibration

    return StereoCalibration(
        focal_length=args.focal,
        baseline=args.baseline,
        cx=args.cx,
        cy=args.cy,
        doffs=args.doffs or 0.0,
    )


def _predict_dataset(args: argparse.Namespace, config) -> int:
    import signal

    from crfstereo.data import build_dataset
    from crfstereo.predict import parse_shard, predict_dataset
    from crfstereo.runtime.devices import resolve_device

    single = _options.given(args, "LEFT", "RIGHT", "--output", "--color")
    if single:
        raise InputError(
            f"{', '.join(single)} belong(s) to one-pair prediction; with --dataset the maps go to "
            "--output-dir OUT (drop the others)"
        )
    calibration = _options.given(
        args, "--calib", "--focal", "--baseline", "--cx", "--cy", "--doffs"
    )
    if calibration:
        raise InputError(
            f"{', '.join(calibration)} belong(s) to one-pair prediction; with --dataset each "
            "pair's calibration comes from the dataset (Middlebury 2014 / ETH3D calib.txt, "
            "KITTI calib_cam_to_cam/ or calib/)"
        )
    depth_format = args.depth
    if depth_format is not None:
        depth_format = depth_format.rsplit(".", 1)[-1].lower()  # "depth.png" -> "png"
    if args.point_cloud is not None and args.point_cloud.rsplit(".", 1)[-1].lower() != "ply":
        raise InputError(
            f"with --dataset, --point-cloud takes no file name (the clouds go to "
            f"--output-dir/cloud*/NAME.ply), got {args.point_cloud!r}"
        )
    if args.output_dir is None:
        raise InputError("--dataset needs --output-dir OUT, the folder the maps go to")
    shard = parse_shard(args.shard) if args.shard is not None else None
    resolve_device(args.device)  # fail on an unusable --device before reading the dataset
    options = {"split": args.split} if args.split else {}
    dataset = build_dataset(args.dataset, args.root, **options)

    def stop(signum, frame):  # SIGTERM (timeout, torchrun, schedulers): unwind, drop temp files
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        report = predict_dataset(
            dataset,
            args.output_dir,
            config=config,
            output_format=args.format or "auto",
            shard=shard,
            depth_format=depth_format,
            point_cloud=args.point_cloud is not None,
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
    _options.print_failures(report.failed, "failed pair")
    print(report.summary())
    return 0 if report.ok else 1


# --- parsers ---------------------------------------------------------------------------------


def add_predict(commands) -> None:
    predict = _options.add_command(commands, "predict", _cmd_predict)
    predict.add_argument("left", nargs="?", help="left image (one pair)")
    predict.add_argument("right", nargs="?", help="right image (one pair)")
    predict.add_argument("--output", help="OUT.pfm or OUT.png (one pair)")
    predict.add_argument("--dataset", help="predict every pair of this dataset, e.g. kitti2015")
    predict.add_argument("--root", help="dataset root folder (with --dataset)")
    predict.add_argument("--split", help="split name (train, val, all) or a split file")
    predict.add_argument("--output-dir", help="folder for the maps (with --dataset)")
    predict.add_argument(
        "--format",
        choices=("auto", "kitti", "pfm"),
        help="with --dataset: kitti (16-bit PNG, disp_0/000000_10.png; KITTI datasets only), "
        "pfm (float32), auto (default: kitti for KITTI, else pfm)",
    )
    predict.add_argument(
        "--shard",
        metavar="I/N",
        help="with --dataset: run the I-th of N shares of the name-sorted pairs (I from 0; "
        "default: torchrun's RANK/WORLD_SIZE, else all)",
    )
    predict.add_argument(
        "--max-disparity",
        type=positive_int,
        help="number of disparity labels D, searching 0..D-1 (default 128 for one pair; with "
        "--dataset each pair's own: KITTI 228, FlyingThings3D 256, Middlebury its reader's "
        "(2014: ndisp), else 128)",
    )
    predict.add_argument(
        "--pipeline",
        default="sgm",
        help="pipeline name (default sgm, the best measured on the KITTI dev pairs; see "
        "docs/results.md): wta, sgm, crf, crf-sgm, dispnet, opencv-sgbm, census",
    )
    predict.add_argument("--weights", help="MC-CNN weights: a registered name or a path")
    predict.add_argument("--preset", help="SGM / post-processing parameter set")
    predict.add_argument(
        "--post",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="MC-CNN post-processing (default on; ignored by pipelines without it)",
    )
    predict.add_argument("--color", metavar="OUT.png", help="also write a colour-mapped PNG")
    predict.add_argument(
        "--depth",
        nargs="?",
        const="pfm",
        metavar="DEPTH.pfm|png",
        help="also write depth Z = f * B / (d + doffs) in metres: .pfm float (inf = no depth) "
        "or .png 16-bit millimetres (0 = none, also beyond 65.535 m); needs a calibration. With "
        "--dataset give pfm or png (bare --depth: pfm): OUT/depth_0/NAME.EXT for KITTI, "
        "OUT/depth/NAME.EXT otherwise",
    )
    predict.add_argument(
        "--point-cloud",
        nargs="?",
        const="ply",
        metavar="CLOUD.ply",
        help="also write the left camera's point cloud (binary PLY, x right, y down, z forward, "
        "metres, colours of the left image); needs a calibration. With --dataset a bare "
        "--point-cloud: OUT/cloud_0/NAME.ply for KITTI, OUT/cloud/NAME.ply otherwise",
    )
    predict.add_argument(
        "--calib",
        metavar="FILE",
        help="one pair: calibration file, Middlebury / ETH3D calib.txt (cam0, doffs, baseline "
        "in mm) or KITTI calib_cam_to_cam.txt / calib/NNNNNN.txt (colour pair P_rect_02/03, "
        "P2/P3); with --dataset the calibration comes from the dataset",
    )
    predict.add_argument(
        "--focal", type=positive_float, metavar="PX", help="one pair: focal length in pixels"
    )
    predict.add_argument(
        "--baseline", type=positive_float, metavar="M", help="one pair: baseline in metres"
    )
    predict.add_argument(
        "--cx",
        type=float,
        metavar="PX",
        help="with --focal: principal point column (default the image centre, (W - 1) / 2)",
    )
    predict.add_argument(
        "--cy",
        type=float,
        metavar="PX",
        help="with --focal: principal point row (default (H - 1) / 2)",
    )
    predict.add_argument(
        "--doffs",
        type=float,
        metavar="PX",
        help="with --focal: right minus left principal point column (default 0)",
    )
    _options.add_device_option(predict)


#: The commands of this family: name -> the function adding its subparser.
COMMANDS = {
    "predict": add_predict,
}
