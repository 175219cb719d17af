"""Check `crfstereo score` by hand: KITTI 2015 000000 GT plus N(0, 2 px) noise (seed 0).

    python tools/perturbed_score_check.py   # writes /tmp/perturbed.pfm, prints the NumPy scores
    crfstereo score --prediction /tmp/perturbed.pfm \\
        --ground-truth ../shared/data/kitti2015/training/disp_occ_0/000000_10.png --json
"""

import os
from pathlib import Path

import numpy as np
from PIL import Image

from crfstereo.io import write_pfm

DATA = Path(
    os.environ.get("CRFSTEREO_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared/data")
)
raw = np.asarray(Image.open(DATA / "kitti2015/training/disp_occ_0/000000_10.png")).astype(
    np.float64
)
valid = raw > 0
truth = raw / 256
noisy = truth + np.random.default_rng(0).normal(0, 2.0, truth.shape)
prediction = np.where(valid, noisy, np.inf).astype(np.float32)  # no estimate where GT is unknown
write_pfm("/tmp/perturbed.pfm", prediction)
error = np.abs(prediction.astype(np.float64) - truth)[valid]
scores = {f"bad{t}": 100 * (error > t).mean() for t in (1, 2, 3)}
scores["d1"] = 100 * ((error > 3) & (error > 0.05 * truth[valid])).mean()
scores["epe"] = error.mean()
scores["density"] = 100.0
print(scores)
