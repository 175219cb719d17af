"""Peer check against pydensecrf2 (Krähenbühl's C++ dense CRF, dev extra).

pydensecrf's model in our terms (established numerically, see docs/crf.md): its kernels include
the self-connection, use NORMALIZE_SYMMETRIC, and its lattice blurs in one direction order
("permutohedral-onepass"); a matrix ``compat`` M is our ``mu = M`` (added to the energy), a scalar
Potts ``compat`` c is our ``mu = -c I``.
"""

import numpy as np
import pytest
import torch

from crfstereo.crf import mean_field, paper_compatibility

densecrf = pytest.importorskip("pydensecrf.densecrf", reason="pydensecrf2 (dev extra) missing")

THETA_ALPHA, THETA_BETA, THETA_GAMMA = 18.65, 4.39, 2.13


def _pydensecrf(unary, rgb, mu_bilateral, mu_gaussian, iterations):
    L, H, W = unary.shape
    crf = densecrf.DenseCRF2D(W, H, L)
    crf.setUnaryEnergy(np.ascontiguousarray(unary.reshape(L, -1), dtype=np.float32))
    crf.addPairwiseGaussian(sxy=THETA_GAMMA, compat=np.ascontiguousarray(mu_gaussian, np.float32))
    crf.addPairwiseBilateral(
        sxy=THETA_ALPHA,
        srgb=THETA_BETA,
        rgbim=np.ascontiguousarray(rgb),
        compat=np.ascontiguousarray(mu_bilateral, np.float32),
    )
    return np.array(crf.inference(iterations)).reshape(L, H, W)


def _agreement(rgb, num_labels=48, iterations=3, seed=0):
    H, W, _ = rgb.shape
    rng = np.random.default_rng(seed)
    unary = (rng.standard_normal((num_labels, H, W)) * 2).astype(np.float32)
    mu = paper_compatibility(num_labels)
    w1, w2 = 10.0, 3.0
    theirs = _pydensecrf(unary, rgb, (w1 * mu).numpy(), (w2 * mu).numpy(), iterations)
    image = torch.tensor(rgb / 255.0, dtype=torch.float32).permute(2, 0, 1)[None]
    results = {}
    for bilateral, spatial in (
        ("permutohedral-onepass", "permutohedral-onepass"),  # pydensecrf's own model
        ("permutohedral", "separable"),  # our defaults, self-connection aside
    ):
        ours = (
            mean_field(
                torch.from_numpy(unary)[None],
                image,
                num_iterations=iterations,
                theta_alpha=THETA_ALPHA,
                theta_beta=THETA_BETA,
                theta_gamma=THETA_GAMMA,
                kernel_weights=(w1, w2),
                compatibility=mu,
                bilateral_filter=bilateral,
                spatial_filter=spatial,
                self_connection=True,
            )
            .q[0]
            .numpy()
        )
        results[bilateral] = (
            float(np.abs(ours - theirs).max()),
            float((ours.argmax(0) == theirs.argmax(0)).mean()),
        )
    return results


def _check(results):
    # measured: pydensecrf's model reproduced to max |dQ| ~ 5e-5 with 100 % argmax agreement;
    # our symmetrised lattice + exact separable spatial kernel: ~97-99 % argmax agreement
    max_delta, agreement = results["permutohedral-onepass"]
    assert max_delta < 1e-3 and agreement > 0.999
    assert results["permutohedral"][1] > 0.95


@pytest.mark.peer
def test_agrees_with_pydensecrf_on_embedded_motorcycle():
    import skimage.data

    rgb = skimage.data.stereo_motorcycle()[0][180:228, 300:364]
    _check(_agreement(rgb))


@pytest.mark.peer
@pytest.mark.shared_data
def test_agrees_with_pydensecrf_on_kitti(shared_data):
    from PIL import Image

    path = shared_data / "kitti2015" / "training" / "image_2" / "000000_10.png"
    rgb = np.asarray(Image.open(path).convert("RGB"))[200:264, 400:496]
    _check(_agreement(rgb))


@pytest.mark.peer
def test_potts_sign_matches_pydensecrf():
    import skimage.data

    rgb = skimage.data.stereo_motorcycle()[0][100:124, 100:132]
    H, W, _ = rgb.shape
    L = 8
    unary = np.random.default_rng(1).standard_normal((L, H, W)).astype(np.float32)
    crf = densecrf.DenseCRF2D(W, H, L)
    crf.setUnaryEnergy(np.ascontiguousarray(unary.reshape(L, -1)))
    crf.addPairwiseGaussian(sxy=THETA_GAMMA, compat=5.0)  # Potts, attractive
    theirs = np.array(crf.inference(2)).reshape(L, H, W)
    image = torch.tensor(rgb / 255.0, dtype=torch.float32).permute(2, 0, 1)[None]
    ours = (
        mean_field(
            torch.from_numpy(unary)[None],
            image,
            num_iterations=2,
            kernel_weights=(0.0, 1.0),
            compatibility=-5.0 * torch.eye(L),
            spatial_filter="permutohedral-onepass",
            self_connection=True,
        )
        .q[0]
        .numpy()
    )
    assert np.abs(ours - theirs).max() < 1e-4
