"""Benchmark of mean-field inference against pydensecrf2 on the same unaries and image.

Each implementation runs in its own spawned subprocess so that its peak memory can be read from
``resource.getrusage(RUSAGE_SELF).ru_maxrss`` of that process alone (the whole process: Python,
torch and the inputs included; on CUDA ``torch.cuda.max_memory_allocated`` is reported too). The
unaries are seeded random normal energies ``(D, H, W)`` regenerated identically in every child;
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

__all__ = ["benchmark_crf", "load_benchmark_image"]

PAPER = {"theta_alpha": 18.65, "theta_beta": 4.39, "theta_gamma": 2.13, "w1": 18.68, "w2": 68.68}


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
    return np.ascontiguousarray(np.asarray(resized, dtype=np.uint8))


def _unary(num_labels: int, height: int, width: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.standard_normal((num_labels, height, width), dtype=np.float32)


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

    reuse_memory_applied = _apply_memory_setting(task)
    if task["threads"]:
        torch.set_num_threads(task["threads"])
    device = torch.device(task["device"])
    D, H, W = task["num_labels"], task["height"], task["width"]
    unary = torch.from_numpy(_unary(D, H, W, task["seed"]))[None].to(device)
    image = torch.from_numpy(task["rgb"]).to(device).permute(2, 0, 1)[None].float() / 255.0
    if task["compatibility"] == "toeplitz":
        compatibility = ToeplitzCompatibility(4).to(device)
    else:
        compatibility = paper_compatibility(D, device=device)
    kwargs = dict(
        num_iterations=task["num_iterations"],
        theta_alpha=PAPER["theta_alpha"],
        theta_beta=PAPER["theta_beta"],
        theta_gamma=PAPER["theta_gamma"],
        kernel_weights=(PAPER["w1"], PAPER["w2"]),
        bilateral_filter=task["bilateral_filter"],
        spatial_filter=task["spatial_filter"],
    )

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
    )
    if device.type == "cuda":
        result["cuda_peak_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
    return result


def _run_pydensecrf(task: dict) -> dict:
    import pydensecrf.densecrf as densecrf

    _apply_memory_setting(task)
    from crfstereo.crf.compatibility import paper_compatibility

    D, H, W = task["num_labels"], task["height"], task["width"]
    unary = _unary(D, H, W, task["seed"]).reshape(D, -1)
    mu = paper_compatibility(D).numpy()
    times = []
    q = None
    for _ in range(task["repeats"]):
        q = None
        start = time.perf_counter()
        crf = densecrf.DenseCRF2D(W, H, D)
        crf.setUnaryEnergy(np.ascontiguousarray(unary))
        crf.addPairwiseGaussian(
            sxy=PAPER["theta_gamma"], compat=np.ascontiguousarray(PAPER["w2"] * mu)
        )
        crf.addPairwiseBilateral(
            sxy=PAPER["theta_alpha"],
            srgb=PAPER["theta_beta"],
            rgbim=task["rgb"],
            compat=np.ascontiguousarray(PAPER["w1"] * mu),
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
    top, left = max(0, (H - size) // 2), max(0, (W - size) // 2)
    h, w = min(size, H), min(size, W)
    unary = _unary(D, H, W, task["seed"])[:, top : top + h, left : left + w].copy()
    rgb = np.ascontiguousarray(task["rgb"][top : top + h, left : left + w])
    mu = paper_compatibility(D)
    crf = densecrf.DenseCRF2D(w, h, D)
    crf.setUnaryEnergy(np.ascontiguousarray(unary.reshape(D, -1)))
    crf.addPairwiseGaussian(
        sxy=PAPER["theta_gamma"], compat=np.ascontiguousarray(PAPER["w2"] * mu.numpy())
    )
    crf.addPairwiseBilateral(
        sxy=PAPER["theta_alpha"],
        srgb=PAPER["theta_beta"],
        rgbim=rgb,
        compat=np.ascontiguousarray(PAPER["w1"] * mu.numpy()),
    )
    theirs = np.array(crf.inference(task["num_iterations"])).reshape(D, h, w)
    with torch.no_grad():
        ours = (
            mean_field(
                torch.from_numpy(unary)[None],
                torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0,
                num_iterations=task["num_iterations"],
                theta_alpha=PAPER["theta_alpha"],
                theta_beta=PAPER["theta_beta"],
                theta_gamma=PAPER["theta_gamma"],
                kernel_weights=(PAPER["w1"], PAPER["w2"]),
                compatibility=mu,
                bilateral_filter="permutohedral-onepass",
                spatial_filter="permutohedral-onepass",
                self_connection=True,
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
    bilateral_filter: str = "permutohedral-onepass",
    spatial_filter: str = "separable",
    compatibility: str = "full",
    reuse_memory: bool = False,
) -> dict:
    """Time ``mean_field`` (paper widths and weights, both kernels) and pydensecrf2.

    ``reuse_memory``: both children call :func:`crfstereo.runtime.reuse_freed_memory` first
    (``crfstereo --reuse-memory``); recorded as ``reuse_memory`` in the result.

    Returns a JSON-ready dict: ``seconds`` (forward median), ``peak_mb`` (child's max RSS),
    ``backward_seconds`` (forward + backward median minus the forward median) and
    ``backward_peak_mb``, ``pydensecrf`` (``seconds``, ``peak_mb``), ``argmax_agreement`` with
    pydensecrf, the settings, ``threads`` and ``versions``.
    """
    for name, value in (("height", height), ("width", width), ("num_labels", num_labels)):
        if value < 1:
            raise InputError(f"expected a positive {name}, got {value}")
    if num_iterations < 0 or repeats < 1:
        raise InputError(
            f"expected num_iterations >= 0 and repeats >= 1, got {num_iterations}, {repeats}"
        )
    rgb = load_benchmark_image(image, height, width)
    task = {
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
        "bilateral_filter": bilateral_filter,
        "spatial_filter": spatial_filter,
        "compatibility": compatibility,
        "reuse_memory": reuse_memory,
        "reuse_memory_applied": ours["reuse_memory_applied"],
        "seconds": ours["seconds"],
        "all_seconds": ours["all_seconds"],
        "peak_mb": ours["peak_mb"],
        "threads": ours["threads"],
        "cpu_count": os.cpu_count(),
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
        report["backward_grad_finite"] = both["grad_finite"]
    check = {"finite": ours["finite"], "max_sum_error": ours["max_sum_error"]}
    if backward:
        check["grad_finite"] = report["backward_grad_finite"]
    if compare_pydensecrf:
        theirs = _in_child(_run_pydensecrf, task)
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
