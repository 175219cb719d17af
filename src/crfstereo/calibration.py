"""Nelder–Mead calibration of the dense CRF's widths and kernel weights (``crfstereo calibrate``).

The paper (DESIGN.md section 3) calibrates five values — ``theta_alpha``, ``theta_beta``,
``theta_gamma`` and the two scalar kernel weights ``w1``, ``w2`` — by Nelder–Mead on the mean
3-pixel error of 20 training pairs. Here the search runs in log space (every value stays
positive) with SciPy's optimiser over precomputed MC-CNN similarity volumes, on one of
:data:`OBJECTIVES` (default ``"bad1+bad3"``: the paper's bad3 alone chose wide kernels that let the
1-pixel error grow, docs/crf.md). The disparity scored is the CRF's argmax refined by a sub-pixel
read-out (:func:`crfstereo.readout.refine_subpixel`, default the parabola on the matching cost).
Every evaluation is appended to a JSON-lines log; a resumed run replays the logged evaluations
(Nelder–Mead is deterministic given its start), so an interrupted calibration continues where it
stopped at the cost of no CRF evaluation already made.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from crfstereo.crf.mean_field import MeanFieldConfig, MeanFieldCRF
from crfstereo.errors import InputError
from crfstereo.readout import argmax_disparity, refine_subpixel

__all__ = [
    "CALIBRATED_FIELDS",
    "DEFAULT_OBJECTIVE",
    "OBJECTIVES",
    "CalibrationPair",
    "CalibrationResult",
    "calibrate_crf",
    "calibration_pairs",
    "crf_bad3",
    "crf_errors",
    "crf_objective",
    "run_calibration",
]

# Objective name -> what it is (means over the pairs of the per-pair values).
OBJECTIVES = {
    "bad3": "mean bad3 (percent)",
    "bad1": "mean bad1 (percent)",
    "bad1+bad3": "mean bad1 + mean bad3 (percent)",
    "epe": "mean end-point error (px)",
}
DEFAULT_OBJECTIVE = "bad1+bad3"
DEFAULT_CALIBRATION_SUBPIXEL = "cost-parabola"

# The five values the paper calibrates, in the order of the search vector.
CALIBRATED_FIELDS = (
    "theta_alpha",
    "theta_beta",
    "theta_gamma",
    "appearance_weight",
    "smoothness_weight",
)


@dataclass(frozen=True)
class CalibrationPair:
    """One pair's precomputed inputs: ``similarity`` ``(1, D, H, W)`` (higher = better),
    ``match_mask`` (broadcastable bool), ``image`` ``(1, 3, H, W)`` in ``[0, 1]``, ground truth
    ``disparity`` and ``valid_mask`` ``(H, W)``."""

    name: str
    similarity: torch.Tensor
    match_mask: torch.Tensor
    image: torch.Tensor
    disparity: torch.Tensor
    valid_mask: torch.Tensor


@dataclass(frozen=True)
class CalibrationResult:
    config: MeanFieldConfig
    objective: float
    initial_objective: float
    num_evaluations: int
    history: list[dict[str, object]]


def calibration_pairs(
    dataset,
    similarity_fn: Callable[[torch.Tensor, torch.Tensor, int], tuple[torch.Tensor, torch.Tensor]],
    *,
    num_pairs: int = 20,
    max_disparity: int | None = None,
    crop: tuple[int, int] | None = None,
) -> list[CalibrationPair]:
    """Compute the similarity volumes of the first ``num_pairs`` pairs with ground truth.

    Args:
        dataset: a crfstereo dataset.
        similarity_fn: ``(left, right, D) -> (similarity, match_mask)`` on ``(1, 3, H, W)``.
        num_pairs: how many pairs (fewer if the dataset has fewer).
        max_disparity: labels per pair; default the pair's own, else 228.
        crop: optional ``(height, width)`` centre crop to bound memory and time.
    """
    from crfstereo.data.transforms import center_crop

    pairs = []
    for index in range(len(dataset)):
        if len(pairs) == num_pairs:
            break
        sample = dataset[index]
        if sample.disparity is None:
            continue
        if crop is not None:
            sample = center_crop(sample, *crop)
        labels = min(max_disparity or sample.max_disparity or 228, sample.left.shape[-1] - 1)
        with torch.inference_mode():
            similarity, match_mask = similarity_fn(sample.left[None], sample.right[None], labels)
        pairs.append(
            CalibrationPair(
                name=sample.name,
                similarity=similarity,
                match_mask=match_mask,
                image=sample.left[None],
                disparity=sample.disparity[0],
                valid_mask=sample.valid_mask[0],
            )
        )
    if not pairs:
        raise InputError("calibration needs pairs with ground truth; the dataset has none")
    return pairs


def _check_objective(objective: str) -> None:
    if objective not in OBJECTIVES:
        raise InputError(
            f"unknown calibration objective {objective!r}; expected one of: {', '.join(OBJECTIVES)}"
        )


@torch.inference_mode()
def crf_errors(
    config: MeanFieldConfig,
    pairs: Sequence[CalibrationPair],
    *,
    subpixel: str = DEFAULT_CALIBRATION_SUBPIXEL,
) -> dict[str, float]:
    """Means over the pairs of bad1, bad3 (percent) and the end-point error (px) of the CRF's
    argmax refined by the read-out ``subpixel`` (a method of
    :data:`crfstereo.readout.SUBPIXEL_METHODS`; ``"none"`` keeps the integers)."""
    values: dict[str, list[float]] = {"bad1": [], "bad3": [], "epe": []}
    for pair in pairs:
        crf = MeanFieldCRF(config, num_labels=pair.similarity.shape[1])
        result = crf(pair.similarity, pair.image, pair.match_mask)
        q = result.q.contiguous()
        integer = argmax_disparity(q, pair.match_mask)
        disparity = refine_subpixel(
            integer,
            subpixel,
            cost=-torch.log_softmax(result.logits, dim=1),
            match_mask=pair.match_mask,
            data_cost=-pair.similarity,
            marginals=q,
        )[0, 0]
        valid = pair.valid_mask
        error = (disparity[valid] - pair.disparity[valid]).abs()
        values["bad1"].append(100.0 * (error > 1).float().mean().item())
        values["bad3"].append(100.0 * (error > 3).float().mean().item())
        values["epe"].append(error.mean().item())
    return {name: float(np.mean(entries)) for name, entries in values.items()}


def crf_objective(
    config: MeanFieldConfig,
    pairs: Sequence[CalibrationPair],
    objective: str = DEFAULT_OBJECTIVE,
    *,
    subpixel: str = DEFAULT_CALIBRATION_SUBPIXEL,
) -> tuple[float, dict[str, float]]:
    """``(value of objective, the errors it came from)`` (see :data:`OBJECTIVES`)."""
    _check_objective(objective)
    errors = crf_errors(config, pairs, subpixel=subpixel)
    if objective == "bad1+bad3":
        return errors["bad1"] + errors["bad3"], errors
    return errors[objective], errors


def crf_bad3(config: MeanFieldConfig, pairs: Sequence[CalibrationPair]) -> float:
    """Mean over pairs of the 3-pixel error (percent) of the CRF's integer argmax."""
    return crf_errors(config, pairs, subpixel="none")["bad3"]


def _fields(vector_length: int) -> tuple[str, ...]:
    return CALIBRATED_FIELDS + (("unary_scale",) if vector_length == 6 else ())


def _config_from(vector: np.ndarray, base: MeanFieldConfig) -> MeanFieldConfig:
    names = _fields(len(vector))
    values = {name: float(math.exp(value)) for name, value in zip(names, vector, strict=True)}
    return replace(base, **values)


def _read_log(log_path: Path | None, objective: str, subpixel: str) -> list[dict[str, object]]:
    if log_path is None or not log_path.is_file():
        return []
    lines = log_path.read_text().splitlines()
    entries = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            entries.append(json.loads(line))
        except json.JSONDecodeError as error:
            if number == len(lines):
                break  # the last line cut by an interruption: it is simply evaluated again
            raise InputError(f"calibration log '{log_path}' line {number} is not JSON") from error
    for entry in entries:
        # Logs written before the objective was recorded were all bad3 of the integer argmax.
        logged = (entry.get("objective_name", "bad3"), entry.get("subpixel", "none"))
        if logged != (objective, subpixel):
            raise InputError(
                f"calibration log '{log_path}' holds objective {logged[0]!r} with read-out "
                f"{logged[1]!r}, not {objective!r} with {subpixel!r}; pass another --log to "
                "start a new calibration, or the logged objective to resume it"
            )
    return entries


def calibrate_crf(
    pairs: Sequence[CalibrationPair],
    *,
    base_config: MeanFieldConfig | None = None,
    max_evaluations: int = 200,
    log_path: str | Path | None = None,
    progress: bool = True,
    initial_step: float = 0.5,
    calibrate_unary_scale: bool = False,
    objective: str = DEFAULT_OBJECTIVE,
    subpixel: str = DEFAULT_CALIBRATION_SUBPIXEL,
) -> CalibrationResult:
    """Nelder–Mead over the five calibrated values, minimising :func:`crf_objective`.

    Args:
        pairs: from :func:`calibration_pairs`.
        base_config: start point and the fixed settings (iterations, filters, unary scale).
        max_evaluations: CRF evaluations of the objective at most.
        log_path: JSON-lines log of every evaluation; an existing log is replayed (resume).
        initial_step: size of the initial simplex in log space (0.5 = a factor ``e^0.5``).
        calibrate_unary_scale: also search the unary scale ``s`` (a sixth value; the paper's
            five assume a unary scale it does not state).
        objective: one of :data:`OBJECTIVES`; logged with every evaluation, and a log of another
            objective (or read-out) is refused on resume.
        subpixel: the read-out whose disparities are scored.
    """
    from scipy.optimize import minimize
    from tqdm.auto import tqdm

    base = MeanFieldConfig() if base_config is None else base_config
    _check_objective(objective)
    log_path = None if log_path is None else Path(log_path)
    history = _read_log(log_path, objective, subpixel)
    cache = {tuple(np.round(entry["x"], 12)): float(entry["objective"]) for entry in history}
    names = CALIBRATED_FIELDS + (("unary_scale",) if calibrate_unary_scale else ())
    start = np.array([math.log(getattr(base, name)) for name in names])
    bar = tqdm(total=max_evaluations, disable=not progress, desc="calibrate", unit="eval")
    best = [math.inf]

    def evaluate(vector: np.ndarray) -> float:
        key = tuple(np.round(vector, 12))
        if key in cache:
            value = cache[key]
        else:
            value, errors = crf_objective(
                _config_from(vector, base), pairs, objective, subpixel=subpixel
            )
            cache[key] = value
            entry = {
                "x": [float(v) for v in vector],
                "objective": value,
                "objective_name": objective,
                "subpixel": subpixel,
                **errors,
                **_config_from(vector, base).to_dict(),
            }
            history.append(entry)
            if log_path is not None:
                with open(log_path, "a") as handle:
                    handle.write(json.dumps(entry) + "\n")
                    handle.flush()
        best[0] = min(best[0], value)
        bar.update(1)
        bar.set_postfix_str(f"{objective} {value:.2f} (best {best[0]:.2f})")
        return value

    initial_objective = evaluate(start)
    simplex = np.vstack(
        [start] + [start + initial_step * np.eye(len(start))[i] for i in range(len(start))]
    )
    result = minimize(
        evaluate,
        start,
        method="Nelder-Mead",
        options={
            "maxfev": max_evaluations,
            "initial_simplex": simplex,
            "xatol": 1e-3,
            "fatol": 1e-3,
        },
    )
    bar.close()
    return CalibrationResult(
        config=_config_from(result.x, base),
        objective=float(result.fun),
        initial_objective=initial_objective,
        num_evaluations=len(history),
        history=history,
    )


def run_calibration(
    dataset,
    *,
    weights: str = "mccnn-fast-kitti2012",
    base_config: MeanFieldConfig | None = None,
    num_pairs: int = 20,
    max_disparity: int | None = None,
    crop: tuple[int, int] | None = None,
    max_evaluations: int = 200,
    log_path: str | Path | None = None,
    output: str | Path | None = None,
    progress: bool = True,
    calibrate_unary_scale: bool = False,
    objective: str = DEFAULT_OBJECTIVE,
    subpixel: str = DEFAULT_CALIBRATION_SUBPIXEL,
) -> CalibrationResult:
    """``crfstereo calibrate``: MC-CNN volumes of ``num_pairs`` pairs, Nelder–Mead, and the CRF
    config written to ``output`` (JSON ``{"config": ..., "objective": ..., ...}``, which
    ``--crf-config`` and the ``crf`` pipelines read)."""
    from crfstereo.cost import MCCNNCost, load_mccnn

    cost = MCCNNCost(load_mccnn(weights), border_fix=True)

    def similarity(left, right, labels):
        result = cost(left, right, labels)
        return result.similarity, result.match_mask

    pairs = calibration_pairs(
        dataset, similarity, num_pairs=num_pairs, max_disparity=max_disparity, crop=crop
    )
    result = calibrate_crf(
        pairs,
        base_config=base_config,
        max_evaluations=max_evaluations,
        log_path=log_path,
        progress=progress,
        calibrate_unary_scale=calibrate_unary_scale,
        objective=objective,
        subpixel=subpixel,
    )
    if output is not None:
        payload = {
            "config": result.config.to_dict(),
            "objective": result.objective,
            "objective_name": f"{objective}: {OBJECTIVES[objective]} of the CRF argmax "
            f"refined by {subpixel!r}",
            "initial_objective": result.initial_objective,
            "num_evaluations": result.num_evaluations,
            "pairs": [pair.name for pair in pairs],
            "weights": weights,
            "crop": list(crop) if crop else None,
        }
        path = Path(output)
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_name(path.name + ".tmp")
        temporary.write_text(json.dumps(payload, indent=2) + "\n")
        temporary.replace(path)
    return result
