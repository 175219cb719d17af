"""Benchmark of mean-field inference against pydensecrf2 on the same unaries and image.

Each implementation runs in its own spawned subprocess so that its peak memory can be read from
``resource.getrusage(RUSAGE_SELF).ru_maxrss`` of that process alone (the whole process: Python,
torch and the inputs included; on CUDA ``torch.cuda.max_memory_allocated`` is reported too). The
unaries are seeded random normal energies ``(D, H, W)`` regenerated identically in every child
(ours laid out pixel-major by default, as the two-view pipelines hand it over; see
``unary_layout``);
the image (resized to ``H x W``) drives the appearance kernel. Forward time is the median of
``repeats`` runs (lattice construction included); the backward pass (``sum(q * r)`` for a fixed
random ``r``, gradient to the unary) is timed in a separate child. After timing, a correctness
check compares the argmax of both implementations and verifies that ``q`` is finite and
normalised.
"""

from __future__ import annotations

import multiprocessing
import os
import platform
import resource
import statistics
import time
from importlib import metadata
from pathlib import Path

import numpy as np

from crfstereo.errors import InputError

__all__ = ["UNARY_LAYOUTS", "benchmark_crf", "load_benchmark_image"]

UNARY_LAYOUTS = ("pixel-major", "label-major")  # memory orders of our unary, see benchmark_crf

PAPER = {"theta_alpha": 18.65, "theta_beta": 4.39, "theta_gamma": 2.13, "w1": 18.68, "w2": 68.68}
CONFIGS = ("paper", "shipped")


def crf_settings(config: str) -> dict:
    """Widths, weights, unary scale and bilateral filter of a benchmark configuration:
    ``"paper"`` (the paper's calibrated values, unit unary scale, our default one-pass
    lattice) or ``"shipped"`` (the packaged calibrated CRF, ``weights/crf-default.json``)."""
    if config == "paper":
        return dict(PAPER, unary_scale=1.0, bilateral_filter="permutohedral-onepass")
    if config == "shipped":
        from crfstereo.pipeline import load_crf_config

        shipped = load_crf_config()
        return {
            "theta_alpha": shipped.theta_alpha,
            "theta_beta": shipped.theta_beta,
            "theta_gamma": shipped.theta_gamma,
            "w1": shipped.appearance_weight,
            "w2": shipped.smoothness_weight,
            "unary_scale": shipped.unary_scale,
            "bilateral_filter": shipped.bilateral_filter,
        }
    raise InputError(f"expected a benchmark config in {CONFIGS}, got {config!r}")


def load_benchmark_image(image, height: int, width: int) -> np.ndarray:
    """``(H, W, 3)`` uint8 image resized (bilinear) to ``height x width``.

    ``image``: None (skimage's stereo_motorcycle left view), a path, or an ``(h, w, 3)`` array
    (uint8, or float in ``[0, 1]``).
    """
    from PIL import Image

    if image is None:
        import skimage.data

        array = skimage.data.stereo_motorcycle()[0]
    elif isinstance(image, (str, Path)):
        path = Path(image)
        if not path.is_file():
            raise InputError(f"expected an image file, got '{path}' (not found)")
        array = np.asarray(Image.open(path).convert("RGB"))
    else:
        array = np.asarray(image)
        if array.ndim != 3 or array.shape[2] != 3:
            raise InputError(f"expected an (H, W, 3) image array, got shape {array.shape}")
        if array.dtype != np.uint8:
            array = np.clip(np.round(array * 255.0), 0, 255).astype(np.uint8)
    resized = Image.fromarray(np.ascontiguousarray(array)).resize((width, height), Image.BILINEAR)
    return np.array(resized, dtype=np.uint8)  # a writable copy (torch.from_numpy reads it)


def _unary(num_labels: int, height: int, width: int, seed: int, scale: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    unary = rng.standard_normal((num_labels, height, width), dtype=np.float32)
    return unary if scale == 1.0 else unary * np.float32(scale)


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _apply_memory_setting(task: dict) -> bool:
    """In a child: ``crfstereo --reuse-memory`` when the task asks for it; whether it applied."""
    if not task.get("reuse_memory"):
        return False
    from crfstereo.runtime import reuse_freed_memory

    return reuse_freed_memory()


def _run_ours(task: dict) -> dict:
    import torch

    from crfstereo.crf.compatibility import ToeplitzCompatibility, paper_compatibility
    from crfstereo.crf.mean_field import mean_field
    from crfstereo.crf.permutohedral import resolve_lattice_engine
    from crfstereo.runtime import huge_pages_status, numba_threads

    reuse_memory_applied = _apply_memory_setting(task)
    from crfstereo.runtime import set_num_threads

    set_num_threads(task["threads"])
    device = torch.device(task["device"])
    settings = task["settings"]
    D, H, W = task["num_labels"], task["height"], task["width"]
    unary = torch.from_numpy(_unary(D, H, W, task["seed"], settings["unary_scale"]))[None]
    if task["unary_layout"] == "pixel-major":  # as MC-CNN's compiled cost hands it over
        unary = unary.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
    unary = unary.to(device)
    image = torch.from_numpy(task["rgb"]).to(device).permute(2, 0, 1)[None].float() / 255.0
    if task["compatibility"] == "toeplitz":
        compatibility = ToeplitzCompatibility(4).to(device).as_matrix(D)
    else:
        compatibility = paper_compatibility(D, device=device)
    kwargs = dict(
        num_iterations=task["num_iterations"],
        theta_alpha=settings["theta_alpha"],
        theta_beta=settings["theta_beta"],
        theta_gamma=settings["theta_gamma"],
        kernel_weights=(settings["w1"], settings["w2"]),
        bilateral_filter=task["bilateral_filter"] or settings["bilateral_filter"],
        spatial_filter=task["spatial_filter"],
        engine=task["engine"],
    )
    # First call on a tiny crop: Numba's compilation, or its load from the on-disk cache,
    # timed apart from the steady state (with and without autograd: both code paths).
    start = time.perf_counter()
    tiny = (slice(None), slice(None), slice(0, min(H, 16)), slice(0, min(W, 16)))
    with torch.no_grad():
        mean_field(unary[tiny], image[tiny], compatibility=compatibility, **kwargs)
    if task["backward"]:
        small = unary[tiny].detach().clone().requires_grad_(True)
        mean_field(small, image[tiny], compatibility=compatibility, **kwargs).q.sum().backward()
    warmup_seconds = time.perf_counter() - start

    def synchronise():
        if device.type == "cuda":
            torch.cuda.synchronize()

    times = []
    q = None
    if task["backward"]:
        weights = torch.rand(1, D, H, W, generator=torch.Generator().manual_seed(1)).to(device)
        unary.requires_grad_(True)
        for _ in range(task["repeats"]):
            unary.grad = None
            start = time.perf_counter()
            q = mean_field(unary, image, compatibility=compatibility, **kwargs).q
            (q * weights).sum().backward()
            synchronise()
            times.append(time.perf_counter() - start)
        finite = bool(torch.isfinite(unary.grad).all())
        result = {"seconds_forward_backward": statistics.median(times), "grad_finite": finite}
    else:
        with torch.no_grad():
            for _ in range(task["repeats"]):
                q = None
                start = time.perf_counter()
                q = mean_field(unary, image, compatibility=compatibility, **kwargs).q
                synchronise()
                times.append(time.perf_counter() - start)
        result = {"seconds": statistics.median(times), "all_seconds": times}
    q = q.detach()
    result.update(
        peak_mb=_peak_mb(),
        argmax=q.argmax(1)[0].to(torch.int16).cpu().numpy(),
        max_sum_error=float((q.sum(1) - 1).abs().max()),
        finite=bool(torch.isfinite(q).all()),
        threads=torch.get_num_threads(),
        reuse_memory_applied=reuse_memory_applied,
        warmup_seconds=warmup_seconds,
        engine_used=resolve_lattice_engine(task["engine"], device, torch.float32),
        numba_threads=numba_threads() if task["engine"] != "torch" else None,
        huge_pages=huge_pages_status(),
    )
    if device.type == "cuda":
        result["cuda_peak_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
    return result


def _run_pydensecrf(task: dict) -> dict:
    import pydensecrf.densecrf as densecrf

    _apply_memory_setting(task)
    from crfstereo.crf.compatibility import paper_compatibility

    D, H, W = task["num_labels"], task["height"], task["width"]
    settings = task["settings"]
    unary = _unary(D, H, W, task["seed"], settings["unary_scale"]).reshape(D, -1)
    mu = paper_compatibility(D).numpy()
    times = []
    q = None
    for _ in range(task["repeats"]):
        q = None
        start = time.perf_counter()
        crf = densecrf.DenseCRF2D(W, H, D)
        crf.setUnaryEnergy(np.ascontiguousarray(unary))
        crf.addPairwiseGaussian(
            sxy=settings["theta_gamma"], compat=np.ascontiguousarray(settings["w2"] * mu)
        )
        crf.addPairwiseBilateral(
            sxy=settings["theta_alpha"],
            srgb=settings["theta_beta"],
            rgbim=task["rgb"],
            compat=np.ascontiguousarray(settings["w1"] * mu),
        )
        q = np.array(crf.inference(task["num_iterations"])).reshape(D, H, W)
        times.append(time.perf_counter() - start)
    return {
        "seconds": statistics.median(times),
        "all_seconds": times,
        "peak_mb": _peak_mb(),
        "argmax": q.argmax(0).astype(np.int16),
        "finite": bool(np.isfinite(q).all()),
        "max_sum_error": float(np.abs(q.sum(0) - 1).max()),
    }


def _equivalence_check(task: dict, size: int = 64) -> dict:
    """Our mean field in pydensecrf's configuration vs pydensecrf, on a central crop."""
    import pydensecrf.densecrf as densecrf
    import torch

    from crfstereo.crf.compatibility import paper_compatibility
    from crfstereo.crf.mean_field import mean_field

    D, H, W = task["num_labels"], task["height"], task["width"]
    settings = task["settings"]
    top, left = max(0, (H - size) // 2), max(0, (W - size) // 2)
    h, w = min(size, H), min(size, W)
    unary = _unary(D, H, W, task["seed"], settings["unary_scale"])[
        :, top : top + h, left : left + w
    ].copy()
    rgb = np.ascontiguousarray(task["rgb"][top : top + h, left : left + w])
    mu = paper_compatibility(D)
    crf = densecrf.DenseCRF2D(w, h, D)
    crf.setUnaryEnergy(np.ascontiguousarray(unary.reshape(D, -1)))
    crf.addPairwiseGaussian(
        sxy=settings["theta_gamma"], compat=np.ascontiguousarray(settings["w2"] * mu.numpy())
    )
    crf.addPairwiseBilateral(
        sxy=settings["theta_alpha"],
        srgb=settings["theta_beta"],
        rgbim=rgb,
        compat=np.ascontiguousarray(settings["w1"] * mu.numpy()),
    )
    theirs = np.array(crf.inference(task["num_iterations"])).reshape(D, h, w)
    with torch.no_grad():
        ours = (
            mean_field(
                torch.from_numpy(unary)[None],
                torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0,
                num_iterations=task["num_iterations"],
                theta_alpha=settings["theta_alpha"],
                theta_beta=settings["theta_beta"],
                theta_gamma=settings["theta_gamma"],
                kernel_weights=(settings["w1"], settings["w2"]),
                compatibility=mu,
                bilateral_filter="permutohedral-onepass",
                spatial_filter="permutohedral-onepass",
                self_connection=True,
                engine=task["engine"],
            )
            .q[0]
            .numpy()
        )
    return {
        "equivalent_crop": [h, w],
        "equivalent_max_abs_delta_q": float(np.abs(ours - theirs).max()),
        "equivalent_argmax_agreement": float((ours.argmax(0) == theirs.argmax(0)).mean()),
    }


def _in_child(function, task: dict) -> dict:
    context = multiprocessing.get_context("spawn")
    with context.Pool(1) as pool:
        return pool.apply(function, (task,))


def _versions() -> dict:
    versions = {"python": platform.python_version()}
    for package in ("torch", "numpy", "pydensecrf2", "crfstereo"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    return versions


def benchmark_crf(
    *,
    height: int,
    width: int,
    num_labels: int,
    num_iterations: int,
    image=None,
    repeats: int = 3,
    backward: bool = True,
    compare_pydensecrf: bool = True,
    seed: int = 0,
    device: str = "cpu",
    threads: int | None = None,
    bilateral_filter: str | None = None,
    spatial_filter: str = "separable",
    compatibility: str = "full",
    reuse_memory: bool = False,
    config: str = "paper",
    engine: str = "auto",
    unary_layout: str = "pixel-major",
    lattice_buffers: str = "auto",
) -> dict:
    """Time ``mean_field`` (both kernels) and pydensecrf2 on the same unaries and image.

    ``config``: ``"paper"`` (the paper's widths and weights) or ``"shipped"`` (the packaged
    calibrated CRF), see :func:`crf_settings`; pydensecrf2 gets the same widths, weights and
    unaries. ``bilateral_filter`` overrides the configuration's lattice; ``engine`` is the
    lattice engine (``"auto"``, ``"numba"``, ``"torch"``). ``lattice_buffers`` sets the
    shipped configuration's lattice buffers as the pipelines do
    (:func:`~crfstereo.crf.mean_field.run_bilateral_filter` in inference; ``"auto"``: float16
    where the Numba engine runs them, as ``crfstereo --lattice-buffers`` says).
    ``warmup_seconds`` is the first call on a 16x16 crop (Numba's compilation or its load from
    the disk cache), outside the timings.

    ``unary_layout``: the memory order of our ``(1, D, H, W)`` unary, made before the timings:
    ``"pixel-major"`` (each pixel's labels side by side, as MC-CNN's compiled cost gives it to
    the CRF in the pipelines that compute both views' costs) or ``"label-major"`` (NCHW
    memory; the benchmark's input until 2026-12-20). pydensecrf2 always gets its own layout,
    ``(D, H W)`` label-major. The values are the same either way.

    ``reuse_memory``: both children call :func:`crfstereo.runtime.reuse_freed_memory` first
    (``crfstereo --reuse-memory``); recorded as ``reuse_memory`` in the result.

    Returns a JSON-ready dict: ``seconds`` (forward median), ``peak_mb`` (child's max RSS),
    ``backward_seconds`` (forward + backward median minus the forward median),
    ``backward_peak_mb`` and ``backward_warmup_seconds`` (that process's first call, with
    autograd too), ``pydensecrf`` (``seconds``, ``peak_mb``), ``argmax_agreement`` with
    pydensecrf, the settings, ``threads`` and ``versions``.
    """
    for name, value in (("height", height), ("width", width), ("num_labels", num_labels)):
        if value < 1:
            raise InputError(f"expected a positive {name}, got {value}")
    if num_iterations < 0 or repeats < 1:
        raise InputError(
            f"expected num_iterations >= 0 and repeats >= 1, got {num_iterations}, {repeats}"
        )
    settings = crf_settings(config)
    import torch

    from crfstereo.crf.mean_field import run_bilateral_filter
    from crfstereo.crf.permutohedral import ENGINES

    if engine not in ENGINES:
        raise InputError(f"expected an engine in {ENGINES}, got {engine!r}")
    if config == "shipped":  # the lattice the pipelines run (inference: no autograd)
        with torch.no_grad():
            settings["bilateral_filter"] = run_bilateral_filter(
                settings["bilateral_filter"], lattice_buffers, torch.device(device), engine
            )
    if unary_layout not in UNARY_LAYOUTS:
        raise InputError(f"expected a unary layout in {UNARY_LAYOUTS}, got {unary_layout!r}")
    rgb = load_benchmark_image(image, height, width)
    load_before = os.getloadavg()
    task = {
        "settings": settings,
        "engine": engine,
        "height": height,
        "width": width,
        "num_labels": num_labels,
        "num_iterations": num_iterations,
        "seed": seed,
        "rgb": rgb,
        "repeats": repeats,
        "device": device,
        "threads": threads,
        "bilateral_filter": bilateral_filter,
        "spatial_filter": spatial_filter,
        "compatibility": compatibility,
        "backward": False,
        "reuse_memory": reuse_memory,
        "unary_layout": unary_layout,
    }
    ours = _in_child(_run_ours, task)
    report = {
        "height": height,
        "width": width,
        "num_labels": num_labels,
        "num_iterations": num_iterations,
        "repeats": repeats,
        "seed": seed,
        "image": "skimage.data.stereo_motorcycle (left)"
        if image is None
        else str(image if isinstance(image, (str, Path)) else "array"),
        "device": device,
        "config": config,
        "settings": settings,
        "engine": engine,
        "bilateral_filter": bilateral_filter or settings["bilateral_filter"],
        "spatial_filter": spatial_filter,
        "compatibility": compatibility,
        "reuse_memory": reuse_memory,
        "reuse_memory_applied": ours["reuse_memory_applied"],
        "unary_layout": unary_layout,
        "warmup_seconds": ours["warmup_seconds"],
        "engine_used": ours["engine_used"],
        "numba_threads": ours["numba_threads"],
        "huge_pages": ours["huge_pages"],
        "seconds": ours["seconds"],
        "all_seconds": ours["all_seconds"],
        "peak_mb": ours["peak_mb"],
        "threads": ours["threads"],
        "cpu_count": os.cpu_count(),
        "load_average_before": load_before,
        "load_average": os.getloadavg(),
        "versions": _versions(),
    }
    if "cuda_peak_mb" in ours:
        report["cuda_peak_mb"] = ours["cuda_peak_mb"]
    if backward:
        both = _in_child(_run_ours, dict(task, backward=True))
        report["forward_backward_seconds"] = both["seconds_forward_backward"]
        report["backward_seconds"] = both["seconds_forward_backward"] - ours["seconds"]
        report["backward_peak_mb"] = both["peak_mb"]
        # that process's first call (inference and autograd paths): the training kernels'
        # compilation, or their load from the cache, on top of the inference ones
        report["backward_warmup_seconds"] = both["warmup_seconds"]
        report["backward_grad_finite"] = both["grad_finite"]
    check = {"finite": ours["finite"], "max_sum_error": ours["max_sum_error"]}
    if backward:
        check["grad_finite"] = report["backward_grad_finite"]
    if compare_pydensecrf:
        theirs = _in_child(_run_pydensecrf, task)
        report["ratio_to_pydensecrf"] = ours["seconds"] / theirs["seconds"]
        report["pydensecrf"] = {
            "seconds": theirs["seconds"],
            "all_seconds": theirs["all_seconds"],
            "peak_mb": theirs["peak_mb"],
            "finite": theirs["finite"],
        }
        check["argmax_agreement_with_pydensecrf"] = float(
            (ours["argmax"] == theirs["argmax"]).mean()
        )
    report["check"] = check
    # The full-size agreement is informational: with the paper's large weights and random
    # unaries the mean-field dynamics amplify small model differences (our default excludes the
    # self-connection and symmetrises the lattice blur). The correctness check proper runs our
    # mean field in pydensecrf's configuration on a crop of the same inputs.
    if compare_pydensecrf:
        check.update(_equivalence_check(task))
    report["check_passed"] = bool(
        check["finite"]
        and check["max_sum_error"] < 1e-3
        and check.get("grad_finite", True)
        and check.get("equivalent_argmax_agreement", 1.0) > 0.999
    )
    return report
