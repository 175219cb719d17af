"""The Numba engine of the permutohedral lattice against the PyTorch engine (the reference)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crfstereo import runtime
from crfstereo.crf.compatibility import ToeplitzCompatibility, paper_compatibility
from crfstereo.crf.mean_field import appearance_features, mean_field, smoothness_features
from crfstereo.crf.permutohedral import PermutohedralLattice, resolve_lattice_engine
from crfstereo.errors import InputError

pytest.importorskip("numba")


def _features(crop, kind: str, dtype, batch: int = 1):
    images = [crop(40 + 30 * b, 60 + 20 * b, 18, 22, dtype=dtype) for b in range(batch)]
    image = torch.cat(images)
    if kind == "appearance":
        return appearance_features(image, theta_alpha=6.0, theta_beta=12.0)
    return smoothness_features(image, theta_gamma=2.0)


def _pair(features, **options):
    return (
        PermutohedralLattice(features, engine="numba", **options),
        PermutohedralLattice(features, engine="torch", **options),
    )


@pytest.mark.parametrize("kind", ["appearance", "spatial"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("symmetric", [True, False])
@pytest.mark.parametrize("channels", [1, 7, 228])
def test_numba_engine_equals_torch_engine(crop, kind, dtype, symmetric, channels):
    features = _features(crop, kind, dtype, batch=2)
    fast, reference = _pair(features, symmetric=symmetric)
    assert fast.engine == "numba" and reference.engine == "torch"
    assert fast.num_vertices == reference.num_vertices
    tolerance = {"rtol": 1e-12, "atol": 1e-12} if dtype == torch.float64 else {}
    torch.testing.assert_close(fast.self_weight, reference.self_weight, **tolerance)
    torch.testing.assert_close(fast.constant_response, reference.constant_response, **tolerance)
    torch.manual_seed(channels)
    values = torch.rand(2, channels, 18, 22, dtype=dtype)
    expected = reference.filter(values)
    scale = float(expected.abs().max())
    tolerance = {"rtol": 0, "atol": (1e-12 if dtype == torch.float64 else 2e-6) * scale}
    torch.testing.assert_close(fast.filter(values), expected, **tolerance)
    flat = values.permute(0, 2, 3, 1).reshape(-1, channels)
    torch.testing.assert_close(
        fast._apply(flat, transpose=True), reference._apply(flat, transpose=True), **tolerance
    )


def test_numba_engine_channel_blocks_do_not_change_the_result(crop):
    features = _features(crop, "appearance", torch.float64)
    values = torch.rand(1, 10, 18, 22, dtype=torch.float64)
    whole = PermutohedralLattice(features, engine="numba").filter(values)
    for block in (1, 3, 4):
        blocked = PermutohedralLattice(features, engine="numba", block_channels=block)
        assert torch.equal(blocked.filter(values), whole)


def test_numba_engine_is_deterministic_and_thread_independent(crop):
    features = _features(crop, "appearance", torch.float32, batch=2)
    values = torch.rand(2, 9, 18, 22)
    outputs = []
    for threads in (1, 2, 1):
        runtime.set_num_threads(threads)
        lattice = PermutohedralLattice(features, engine="numba", symmetric=False)
        outputs.append((lattice._numba.vertex_of.copy(), lattice.filter(values)))
    for vertex_of, out in outputs[1:]:
        assert np.array_equal(vertex_of, outputs[0][0])
        assert torch.equal(out, outputs[0][1])


def test_numba_engine_linearity_and_adjoint(crop):
    features = _features(crop, "appearance", torch.float64)
    symmetric = PermutohedralLattice(features, engine="numba")
    onepass = PermutohedralLattice(features, engine="numba", symmetric=False)
    torch.manual_seed(5)
    x, y = torch.rand(2, 396, 3, dtype=torch.float64)
    torch.testing.assert_close(
        symmetric._apply(2 * x - 3 * y), 2 * symmetric._apply(x) - 3 * symmetric._apply(y)
    )
    torch.testing.assert_close(
        (symmetric._apply(x) * y).sum(), (x * symmetric._apply(y)).sum(), rtol=1e-12, atol=0
    )
    torch.testing.assert_close(
        (onepass._apply(x) * y).sum(),
        (x * onepass._apply(y, transpose=True)).sum(),
        rtol=1e-12,
        atol=0,
    )
    assert (onepass._apply(y) - onepass._apply(y, transpose=True)).abs().max() > 1e-6


@pytest.mark.parametrize("symmetric", [True, False])
def test_numba_engine_gradcheck(crop, symmetric):
    features = appearance_features(crop(50, 70, 5, 6), theta_alpha=3.0, theta_beta=30.0)
    lattice = PermutohedralLattice(features, engine="numba", symmetric=symmetric)
    values = torch.rand(1, 30, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lattice.filter_pixels, (values,))


def _chain_lattice(crop):
    # ~9 k vertices: more than one parallel block (1024) of chains in every direction
    features = appearance_features(crop(20, 30, 60, 90), theta_alpha=4.0, theta_beta=10.0)
    return PermutohedralLattice(features, engine="numba", symmetric=False)._numba


def test_chain_lists_are_the_lattice_lines(crop):
    from crfstereo.crf._permutohedral_numba import chain_lists

    lattice = _chain_lattice(crop)
    neighbours = lattice.neighbours
    for direction in range(lattice.points):
        starts, members = lattice.chains[direction]
        assert starts.shape[0] - 1 > 1024
        forward, backward = neighbours[:, direction, 0], neighbours[:, direction, 1]
        # the table's two sides agree: w = forward(v) exactly when v = backward(w)
        has_forward, has_backward = np.flatnonzero(forward >= 0), np.flatnonzero(backward >= 0)
        assert np.array_equal(backward[forward[has_forward]], has_forward)
        assert np.array_equal(forward[backward[has_backward]], has_backward)
        linked = (forward >= 0) | (backward >= 0)
        # every vertex with a neighbour along the direction, in exactly one chain
        assert np.array_equal(np.sort(members), np.flatnonzero(linked))
        assert starts[0] == 0 and starts[-1] == members.shape[0]
        assert np.all(np.diff(starts) >= 2)
        heads = members[starts[:-1]]
        assert np.all(backward[heads] < 0) and np.all(np.diff(heads) > 0)
        tails = members[starts[1:] - 1]
        assert np.all(forward[tails] < 0)
        within = np.ones(members.shape[0], bool)
        within[starts[1:] - 1] = False  # consecutive members, tails excepted, are linked
        assert np.array_equal(forward[members[within]], members[np.flatnonzero(within) + 1])
        again_starts, again_members = chain_lists(neighbours, direction)
        assert np.array_equal(again_starts, starts) and np.array_equal(again_members, members)


@pytest.mark.parametrize("dtype", [np.float64, np.float32, "bfloat16", "float16"])
def test_blur_chains_in_place_equals_blur_step_bit_for_bit(crop, dtype):
    from crfstereo.crf._permutohedral_numba import blur_chains, blur_step

    lattice = _chain_lattice(crop)
    rng = np.random.default_rng(3)
    values = rng.standard_normal((lattice.num_vertices, 13))
    if dtype == "bfloat16":
        stored = torch.from_numpy(values).float().to(torch.bfloat16)
        values, half = stored.view(torch.int16).numpy().view(np.uint16), np.float32(0.5)
    elif dtype == "float16":  # stored as int16 bits
        values, half = values.astype(np.float16).view(np.int16), np.float32(0.5)
    else:
        values, half = values.astype(dtype), np.dtype(dtype).type(0.5)
    for threads in (1, 2):
        runtime.set_num_threads(threads)
        for direction in range(lattice.points):
            expected = np.empty_like(values)
            blur_step(values, lattice.neighbours, direction, half, False, expected)
            in_place = values.copy()
            blur_chains(in_place, *lattice.chains[direction], half)
            assert np.array_equal(in_place, expected)
        # the mean with what the target holds: the symmetrised blur's last step
        target = values[::-1].copy()
        step = np.empty_like(values)
        blur_step(values, lattice.neighbours, 0, half, False, step)
        blur_step(values, lattice.neighbours, 0, half, True, target)
        if dtype not in ("bfloat16", "float16"):
            np.testing.assert_array_equal(target, half * (step + values[::-1]))


@pytest.mark.parametrize("pixels", [1, 1023, 2500])
def test_key_bounds_are_numpy_min_and_max(pixels):
    from crfstereo.crf._permutohedral_numba import embed, embed_blocks, key_bounds

    d = 5
    positions = np.random.default_rng(pixels).normal(0.0, 50.0, (pixels, d))
    keys = np.empty((pixels, d + 1, d), np.int64)
    weights = np.empty((pixels, d + 1))
    lows = np.empty((embed_blocks(pixels), d), np.int64)
    highs = np.empty_like(lows)
    embed(positions, np.ones(d), keys, weights, lows, highs)
    low, high = key_bounds(lows, highs)
    assert np.array_equal(low, keys.min(axis=(0, 1)))
    assert np.array_equal(high, keys.max(axis=(0, 1)))


def test_tile_order_is_a_permutation_tile_by_tile():
    from crfstereo.crf._permutohedral_numba import tile_order

    order = tile_order(2, 5, 7, 3)
    assert np.array_equal(np.sort(order), np.arange(70))
    # image 0 first; its first tile (rows 0-2, columns 0-2) row-major, then the next tile
    assert list(order[:12]) == [0, 1, 2, 7, 8, 9, 14, 15, 16, 3, 4, 5]
    assert np.all(order[:35] < 35) and np.all(order[35:] >= 35)
    assert np.array_equal(order[35:] - 35, order[:35])


@pytest.mark.parametrize("symmetric", [True, False])
def test_tiled_vertex_numbering_gives_the_same_filter_bit_for_bit(crop, symmetric):
    from crfstereo.crf._permutohedral_numba import NumbaLattice
    from crfstereo.crf.permutohedral import _elevation_scale

    # batch 2, sizes that are no multiple of the tile
    images = torch.cat([crop(10, 20, 37, 45), crop(60, 80, 37, 45)])
    features = appearance_features(images, theta_alpha=5.0, theta_beta=12.0)
    positions = features.permute(0, 2, 3, 1).reshape(-1, 5).to(torch.float64).numpy()
    values = np.random.default_rng(1).random((positions.shape[0], 9), dtype=np.float32)
    outputs = []
    for tile in (0, 8, 64):
        lattice = NumbaLattice(
            np.ascontiguousarray(positions),
            _elevation_scale(5).numpy(),
            37 * 45,
            symmetric=symmetric,
            weight_dtype=np.float32,
            storage="native",
            block_channels=None,
            width=45,
            tile=tile,
        )
        out = np.empty_like(values)
        lattice.apply(values, out, transpose=True)
        outputs.append((lattice.num_vertices, out, lattice.vertex_of))
    assert outputs[0][0] == outputs[1][0] == outputs[2][0]
    assert not np.array_equal(outputs[0][2], outputs[1][2])  # the numbering did change
    for _, out, _ in outputs[1:]:
        assert np.array_equal(out, outputs[0][1])


def test_vertex_numbering_follows_the_pixel_order():
    from crfstereo.crf._permutohedral_numba import number_vertices

    codes = np.random.default_rng(2).integers(0, 500, 3000).astype(np.int64) * 7919
    order = np.random.default_rng(3).permutation(1000).astype(np.int64)
    table_codes, table_vertices = np.empty(8192, np.int64), np.full(8192, -1, np.int32)
    vertex_codes = np.empty(codes.shape[0], np.int64)
    vertex_of, count = number_vertices(codes, order, table_codes, table_vertices, vertex_codes)
    visited = codes.reshape(1000, 3)[order].reshape(-1)  # pixel by pixel in `order`
    unique, first = np.unique(visited, return_index=True)
    assert count == unique.shape[0]
    assert np.array_equal(vertex_codes[:count], visited[np.sort(first)])
    assert np.array_equal(vertex_codes[vertex_of], codes)


def test_bfloat16_buffers_round_like_torch(crop):
    from numba import njit

    from crfstereo.crf._permutohedral_numba import _from_bfloat16, _to_bfloat16

    @njit
    def round_trip(values, bits, back):
        for index in range(values.shape[0]):
            bits[index] = _to_bfloat16(values[index])
            back[index] = _from_bfloat16(bits[index])

    values = np.concatenate(
        [np.random.default_rng(0).standard_normal(10_000).astype(np.float32) * 100, [0, -0.0]]
    ).astype(np.float32)
    # ties: exactly half-way between two bfloat16 values round to the even one
    values = np.concatenate([values, np.array([1 + 2**-8, 1 + 3 * 2**-8], np.float32)])
    bits, back = np.empty(values.shape, np.uint16), np.empty(values.shape, np.float32)
    round_trip(values, bits, back)
    expected = torch.from_numpy(values).to(torch.bfloat16)
    assert np.array_equal(bits, expected.view(torch.int16).numpy().view(np.uint16))
    assert np.array_equal(back, expected.float().numpy())


def test_float16_buffers_round_like_numpy():
    from numba import njit

    from crfstereo.crf._permutohedral_numba import _from_float16, _to_float16

    @njit
    def round_trip(values, bits, back):
        for index in range(values.shape[0]):
            bits[index] = _to_float16(values[index])
            back[index] = _from_float16(bits[index])

    rng = np.random.default_rng(0)
    values = [rng.standard_normal(10_000) * 100, [0, -0.0, 65504, 65520, 1e6, -1e6]]
    # ties to even (1 + 2^-11 is half-way), subnormals (below 2^-14) and underflow to zero
    values += [[1 + 2**-11, 1 + 3 * 2**-11, 2**-15, 3e-6, 2**-26, 1e-9]]
    values = np.concatenate(values).astype(np.float32)
    bits, back = np.empty(values.shape, np.int16), np.empty(values.shape, np.float32)
    round_trip(values, bits, back)
    with np.errstate(over="ignore"):
        expected = values.astype(np.float16)  # IEEE round to nearest even, inf above 65504
    assert np.array_equal(bits, expected.view(np.int16))
    assert np.array_equal(back, expected.astype(np.float32))
    assert np.isinf(back[values >= 65520]).all()


def _float16_lattice(features, symmetric: bool = True):
    return PermutohedralLattice(
        features, engine="numba", symmetric=symmetric, value_dtype=torch.float16
    )


@pytest.mark.parametrize("symmetric", [True, False])
@pytest.mark.parametrize("scale", [1.0, 1e6, 1e-9])
def test_float16_buffers_are_scaled_into_range(crop, symmetric, scale):
    # one flat colour under a kernel wider than the image: every pixel on the same few
    # vertices, so the unscaled buffers would hold more than float16's 65504 at unit inputs
    ys, xs = torch.meshgrid(torch.arange(320.0), torch.arange(400.0), indexing="ij")
    flat = torch.zeros(1, 5, 320, 400)
    flat[0, 0], flat[0, 1] = xs / 400, ys / 400
    for features in (flat, _features(crop, "appearance", torch.float32, batch=2)):
        B, _, H, W = features.shape
        half = _float16_lattice(features, symmetric)
        exact = PermutohedralLattice(features, engine="numba", symmetric=symmetric)
        torch.manual_seed(5)
        values = (torch.rand(B, H * W, 6) - 0.25) * scale
        expected = exact.filter_pixels(values)
        result = half.filter_pixels(values)
        assert torch.isfinite(result).all()
        error = float((result - expected).abs().max() / expected.abs().max())
        assert 0 < error < 2e-3  # float16 rounds to 2^-11 relative; bfloat16 would be ~1e-2
        flat_values = values.reshape(-1, 6)
        adjoint = half._apply(flat_values, transpose=True)
        expected_adjoint = exact._apply(flat_values, transpose=True)
        error = float((adjoint - expected_adjoint).abs().max() / expected_adjoint.abs().max())
        assert error < 2e-3
    # and against the reference operator, the PyTorch lattice, on the crop (the last features)
    reference = PermutohedralLattice(features, engine="torch", symmetric=symmetric)
    expected = reference.filter_pixels(values)
    error = float((half.filter_pixels(values) - expected).abs().max() / expected.abs().max())
    assert 0 < error < 2e-3
    # the flat region did need the scale: unit inputs alone store more than float16 holds
    lattice = PermutohedralLattice(flat, engine="numba", symmetric=symmetric)._numba
    assert _largest_stored(lattice, np.ones((320 * 400, 1), np.float32)) > 65504


def _largest_stored(lattice, values):
    """The largest ``|value|`` float32 buffers hold in a filtering of ``values``: after the
    splat and after every step of both blur orders."""
    from crfstereo.crf._permutohedral_numba import blur_chains, splat

    V, c = lattice.num_vertices, values.shape[1]
    first, second = np.empty((V, c), np.float32), np.empty((V, c), np.float32)
    splat(values, 0, lattice.splat_rows, lattice.splat_entries, lattice.splat_weights,
          lattice.points, first, second)  # fmt: skip
    largest = np.abs(first).max()
    for forward, buffer in ((True, first), (False, second)):  # each order, every step
        directions = range(lattice.points) if forward else range(lattice.points - 1, -1, -1)
        for direction in directions:
            blur_chains(buffer, *lattice.chains[direction], np.float32(0.5))
            largest = max(largest, np.abs(buffer).max())
    return largest


@pytest.mark.parametrize("symmetric", [True, False])
def test_float16_value_bound_bounds_every_stored_value(crop, symmetric):
    features = _features(crop, "appearance", torch.float32, batch=2)
    lattice = PermutohedralLattice(features, engine="numba", symmetric=symmetric)._numba
    values = np.random.default_rng(4).random((lattice.vertex_of.shape[0] // 6, 5), np.float32)
    values *= np.where(values > 0.5, 1, -1).astype(np.float32)  # both signs, |x| <= 1
    largest = _largest_stored(lattice, values)
    bound = lattice._value_bound()
    assert largest <= bound
    # at unit inputs the splat alone stores the largest mass: the bound is at most the blur's
    # growth 2^(d + 1) above what those buffers hold
    ones = np.ones((values.shape[0], 1), np.float32)
    assert bound <= 2**6 * _largest_stored(lattice, ones) * (1 + 1e-4)
    # scaled lattices (mean field's n^-1/2 K n^-1/2) get their own bound: the splat's scale
    # reaches the buffers, the slice's does not
    scaled = lattice.scaled(np.full(values.shape[0], 0.25, np.float32))
    assert scaled._value_bound() == pytest.approx(bound / 4, rel=1e-5)


def test_float16_messages_with_a_known_bound(crop):
    # marginals are bounded by 1: mean field passes value_bound=1 and spares the max
    features = _features(crop, "appearance", torch.float32, batch=2)
    lattice = _float16_lattice(features)._numba
    exact = PermutohedralLattice(features, engine="numba")._numba
    M = lattice.vertex_of.shape[0] // 6
    rng = np.random.default_rng(6)
    q = rng.random((M, 9), np.float32) * 0.5
    own, weights = rng.random(M, np.float32), rng.random(9, np.float32)
    outputs = []
    for operator, bound in ((exact, None), (lattice, None), (lattice, 1.0)):
        out = np.zeros_like(q)
        operator.message(q, out, own, weights, accumulate=False, value_bound=bound)
        outputs.append(out)
    scale = np.abs(outputs[0]).max()
    for out in outputs[1:]:
        assert 0 < np.abs(out - outputs[0]).max() / scale < 2e-3


def _mean_field_inputs(crop, labels: int = 12, batch: int = 2):
    torch.manual_seed(labels)
    image = torch.cat([crop(40 + 25 * b, 50, 16, 20, dtype=torch.float64) for b in range(batch)])
    unary = torch.randn(batch, labels, 16, 20, dtype=torch.float64) * 3
    mask = torch.rand(batch, labels, 16, 20) > 0.2
    return unary, image, mask


@pytest.mark.parametrize("compatibility", ["paper", "toeplitz", "dense"])
@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("bilateral_filter", ["permutohedral", "permutohedral-onepass"])
def test_fused_mean_field_equals_the_reference(crop, compatibility, masked, bilateral_filter):
    unary, image, mask = _mean_field_inputs(crop)
    D = unary.shape[1]
    matrix = {
        "paper": paper_compatibility(D, dtype=torch.float64),
        "toeplitz": ToeplitzCompatibility(3).as_matrix(D).double(),
        "dense": torch.randn(D, D, dtype=torch.float64) * 0.3,
    }[compatibility]
    options = dict(
        compatibility=matrix,
        match_mask=mask if masked else None,
        bilateral_filter=bilateral_filter,
        kernel_weights=(torch.linspace(2, 6, D, dtype=torch.float64), 3.0),
    )
    with torch.no_grad():
        fused = mean_field(unary, image, engine="numba", **options)
        reference = mean_field(unary, image, engine="torch", **options)
    torch.testing.assert_close(fused.q, reference.q, rtol=0, atol=1e-10)
    torch.testing.assert_close(fused.logits, reference.logits, rtol=1e-10, atol=1e-8)
    if masked:
        assert float(fused.q[~mask.expand_as(fused.q)].abs().max()) == 0.0


def test_fused_mean_field_float32_close_to_the_reference(crop):
    unary, image, mask = _mean_field_inputs(crop, labels=228, batch=1)
    unary, image = unary.float(), image.float()
    with torch.no_grad():
        fused = mean_field(unary, image, engine="numba", match_mask=mask).q
        reference = mean_field(unary, image, engine="torch", match_mask=mask).q
    assert float((fused - reference).abs().max()) < 1e-4
    assert float((fused.argmax(1) == reference.argmax(1)).float().mean()) > 0.999
    assert torch.isfinite(fused).all()


def test_engine_selection_and_errors(crop):
    features = _features(crop, "appearance", torch.float32)
    assert resolve_lattice_engine("auto", torch.device("cpu"), torch.float32) == "numba"
    assert resolve_lattice_engine("auto", torch.device("cuda"), torch.float32) == "torch"
    float8 = torch.float8_e4m3fn
    assert resolve_lattice_engine("auto", torch.device("cpu"), float8) == "torch"
    with pytest.raises(InputError, match="no torch.float8_e4m3fn buffers"):
        PermutohedralLattice(features, engine="numba", value_dtype=float8)
    with pytest.raises(InputError, match="lattice engine in"):
        PermutohedralLattice(features, engine="fast")
    with pytest.raises(InputError, match="block_channels"):
        PermutohedralLattice(features, engine="numba", block_channels=0)


def test_float16_engine_needs_hardware_conversions(crop, monkeypatch):
    from crfstereo.crf import _permutohedral_numba

    features = _features(crop, "appearance", torch.float32)
    if _permutohedral_numba.float16_supported():
        assert resolve_lattice_engine("auto", torch.device("cpu"), torch.float16) == "numba"
    monkeypatch.setattr(_permutohedral_numba, "float16_supported", lambda: False)
    assert resolve_lattice_engine("auto", torch.device("cpu"), torch.float16) == "torch"
    with pytest.raises(InputError, match="no float16 conversions"):
        PermutohedralLattice(features, engine="numba", value_dtype=torch.float16)


def test_toeplitz_band_keeps_one_coefficient_per_constant_diagonal():
    from crfstereo.crf._softmax_numba import band_of, toeplitz_band

    prior = ToeplitzCompatibility(3)
    with torch.no_grad():
        prior.prior.copy_(torch.tensor([-1.0, 0.5, 0.25, 0.125]))
    rows = band_of(prior.as_matrix(10))
    constants = toeplitz_band(rows)
    assert constants.shape == (7, 1)
    assert constants[:, 0].tolist() == [0.125, 0.25, 0.5, -1.0, 0.5, 0.25, 0.125]
    not_toeplitz = rows.copy()
    not_toeplitz[2, 4] += 1.0  # one entry of one diagonal differs
    assert toeplitz_band(not_toeplitz) is not_toeplitz
    assert toeplitz_band(None) is None


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("half", [0, 1, 2, 3, 4, 8])
def test_banded_softmax_by_toeplitz_coefficients_is_bit_for_bit_the_rows(dtype, half):
    # every count of diagonal pairs (two pairs per pass, a pair left over, the odd diagonal)
    from crfstereo.crf._softmax_numba import band_of, banded_softmax, toeplitz_band

    rng = np.random.default_rng(half)
    rows, labels = 300, 37
    prior = ToeplitzCompatibility(half)
    with torch.no_grad():
        prior.prior.copy_(torch.from_numpy(rng.standard_normal(half + 1)))
    diagonals = band_of(prior.as_matrix(labels).to(torch.float64)).astype(dtype)
    constants = toeplitz_band(diagonals)
    assert constants.shape == (2 * half + 1, 1)
    energy = rng.standard_normal((rows, labels)).astype(dtype)
    message = (rng.standard_normal((rows, labels)) * 5).astype(dtype)
    invalid = rng.random((rows, labels)) < 0.3
    results = []
    for band in (diagonals, constants):
        logits, q = message.copy(), np.empty_like(message)
        banded_softmax(logits, energy, dtype(1.0), band, invalid, True, -1e4, q, logits)
        results.append((logits, q))
    assert np.array_equal(results[0][0], results[1][0])
    assert np.array_equal(results[0][1], results[1][1])


@pytest.mark.parametrize("dtype, tolerance", [(np.float32, 1e-6), (np.float64, 1e-13)])
@pytest.mark.parametrize("labels", [1, 17, 228])
def test_banded_softmax_equals_torch_logits_and_softmax(dtype, tolerance, labels):
    from crfstereo.crf._softmax_numba import band_of, banded_softmax
    from crfstereo.crf.mean_field import _masked_logit

    rng = np.random.default_rng(labels)
    rows = 64
    energy = (rng.standard_normal((rows, labels)) * 30).astype(dtype)
    energy[1] *= 1e6  # logits far apart: all but the largest underflow
    energy[2] -= 1e30 if dtype == np.float64 else 1e20  # huge logits
    message = rng.standard_normal((rows, labels)).astype(dtype)
    invalid = rng.random((rows, labels)) < 0.3
    invalid[3] = True  # all but one masked
    invalid[3, -1] = False
    invalid[4] = True  # all masked: uniform, as torch
    torch_dtype = torch.float32 if dtype == np.float32 else torch.float64
    fill = _masked_logit(torch_dtype)
    mu = paper_compatibility(labels, dtype=torch_dtype)
    band = band_of(mu).astype(dtype)
    for diagonals, matrix in ((band, mu), (band[:0], 0 * mu)):  # an iteration; q0 = softmax(-U)
        for masked in (False, True):
            # the reference: -U - message mu^T (the PyTorch path's GEMM), the mask, softmax
            expected = torch.addmm(
                torch.from_numpy(energy), torch.from_numpy(message), matrix.t(), beta=-1, alpha=-1
            )
            if masked:
                expected.masked_fill_(torch.from_numpy(invalid), fill)
            logits, q = message.copy(), np.empty_like(message)
            one = dtype(1.0)
            banded_softmax(logits, energy, one, diagonals, invalid, masked, fill, q, logits)
            # asked for no logits: the same q, the message left as it was
            kept, q_only = message.copy(), np.empty_like(message)
            banded_softmax(kept, energy, one, diagonals, invalid, masked, fill, q_only, kept[:0])
            assert np.array_equal(q_only, q) and np.array_equal(kept, message)
            # a scale applied as the energy is read: the pre-scaled energy's result, bit for bit
            scale = dtype(-1.75)
            scaled, q_scaled = message.copy(), np.empty_like(message)
            banded_softmax(
                scaled, energy / scale, scale, diagonals, invalid, masked, fill, q_scaled, scaled
            )
            prescaled, q_prescaled = message.copy(), np.empty_like(message)
            banded_softmax(
                prescaled, scale * (energy / scale), one, diagonals, invalid, masked, fill,
                q_prescaled, prescaled,
            )  # fmt: skip
            assert np.array_equal(scaled, prescaled) and np.array_equal(q_scaled, q_prescaled)
            # the logits: the GEMM's, up to the order of the 9 products' sum
            scale = np.abs(expected.numpy()).max(axis=1, keepdims=True)
            assert (np.abs(logits - expected.numpy()) <= tolerance * scale).all()
            if len(diagonals) == 0:
                assert np.array_equal(logits, expected.numpy())  # -energy, exactly
            # q: torch.softmax of those logits, up to the kernel's own exp
            reference = torch.softmax(torch.from_numpy(logits), dim=-1).numpy()
            assert np.isfinite(q).all()
            assert np.abs(q - reference).max() <= tolerance
            large = reference > 1e-30
            assert (np.abs(q - reference)[large] / reference[large]).max() <= tolerance
            assert np.abs(q.sum(axis=1) - 1).max() <= tolerance
            if masked:  # masked labels exactly 0 where an unmasked label has a real logit
                rows_with_a_match = ~invalid.all(axis=1)
                rows_with_a_match[2] = False  # its logits lie below the mask's fill
                assert not q[rows_with_a_match[:, None] & invalid].any()


def test_fused_mean_field_reads_either_unary_layout(crop):
    # label-major (B, D, H, W) as given, or pixel-major (a channels-last unary): the same
    # numbers bit for bit; 16 x 20 pixels per image, so one 256-pixel block spans both images
    unary, image, mask = _mean_field_inputs(crop)
    pixel_major = unary.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
    assert not pixel_major.is_contiguous()
    with torch.no_grad():
        for match_mask in (None, mask):
            first = mean_field(unary, image, engine="numba", match_mask=match_mask)
            second = mean_field(pixel_major, image, engine="numba", match_mask=match_mask)
            assert torch.equal(first.q, second.q)
            assert torch.equal(first.logits, second.logits)
