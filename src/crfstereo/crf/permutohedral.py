"""Permutohedral-lattice Gaussian filtering (Adams, Baek & Davis 2010), in pure PyTorch.

The lattice approximates the dense Gaussian filter

    out_i = sum_j exp(-|f_i - f_j|^2 / 2) * v_j          (self term j = i included)

for features ``f`` already divided by their widths. Building the lattice (embedding, hashing,
neighbour search) happens once per image; :meth:`PermutohedralLattice.filter` then applies
``slice o blur o splat`` to any number of value channels:

- *splat*: every pixel spreads its value over the ``d + 1`` vertices of its enclosing simplex
  with barycentric weights (a sparse ``(V, N)`` matrix ``S`` with ``d + 1`` entries per column);
- *blur*: one ``[1/2, 1, 1/2]`` pass along each of the ``d + 1`` lattice directions, neighbours
  found by ``searchsorted`` on the sorted vertex keys (missing neighbours contribute 0);
- *slice*: ``S^T`` reads the blurred vertices back with the same weights, times
  ``1 / (1 + 2^-d)`` so that a pixel sitting on a vertex receives weight 1 from itself.

The blur passes do not commute where lattice vertices are missing (``B_d ... B_0`` differs from
its transpose by up to ~25 % of the largest entry on real images), so by default the blur is
symmetrised: ``B = (B_d ... B_0 + B_0 ... B_d) / 2``. The filter ``S^T B S`` is then an exactly
symmetric linear operator and the custom autograd function's backward applies the same filter
to the gradient (the exact adjoint). ``symmetric=False`` blurs in one order only, like
Krähenbühl's code (and reproduces pydensecrf's kernels to float precision); its backward
applies the reverse order, again the exact adjoint.

Every sparse product is one fused ``embedding_bag`` over CSR rows (:class:`_SparseRows`); the
blur steps are composed 3 at a time into one sparse pass each (exactly the step-by-step blur,
kept as ``_blur`` for tests), and the symmetrised blur runs both orders in the same 2 passes
(see ``docs/crf.md``). Values are processed in chunks of channels to bound memory. Device and
dtype follow the features (``value_dtype`` may lower the lattice buffers' precision).
"""

from __future__ import annotations

import copy
import math
import warnings

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from crfstereo.crf._checks import check_filter_pixels, check_filter_values
from crfstereo.errors import InputError
from crfstereo.runtime._engine import ENGINES

__all__ = [
    "ENGINES",
    "PermutohedralLattice",
    "permutohedral_filter",
    "resolve_lattice_engine",
]

_NUMBA_DTYPES = (torch.float32, torch.float64, torch.bfloat16, torch.float16)
_NUMBA_STORAGE = {torch.bfloat16: "bfloat16", torch.float16: "float16"}  # else "native"
_warned_no_numba = False


def resolve_lattice_engine(engine: str, device: torch.device, value_dtype: torch.dtype) -> str:
    """The engine that runs a lattice: ``"numba"`` (compiled CPU kernels) or ``"torch"``.

    Unlike the other operators' :func:`crfstereo.runtime._engine.resolve_engine`, gradients do not
    matter: the Numba lattice has its exact adjoint behind a ``torch.autograd.Function``.

    ``"auto"`` takes Numba on the CPU when it imports and the buffers are float32, float64,
    bfloat16 or float16 (float16 where the CPU converts it in hardware: F16C on x86), else
    PyTorch (CUDA, or no Numba: a one-line notice, once). ``"numba"`` insists and raises
    ``InputError`` where it cannot run.
    """
    global _warned_no_numba
    if engine not in ENGINES:
        raise InputError(f"expected a lattice engine in {ENGINES}, got {engine!r}")
    if engine == "torch":
        return "torch"
    from crfstereo.runtime import numba_available

    problem = None
    if torch.device(device).type != "cpu":
        problem = f"the features are on {device}"
    elif value_dtype not in _NUMBA_DTYPES:
        problem = (
            f"its kernels have no {value_dtype} buffers (use torch.float32, float64, bfloat16 "
            "or float16)"
        )
    elif not numba_available():
        problem = "numba does not import (pip install numba)"
    elif value_dtype == torch.float16 and not _float16_supported():
        problem = "this CPU has no float16 conversions (x86: F16C); use torch.bfloat16"
    if problem is None:
        return "numba"
    if engine == "numba":
        raise InputError(
            f"expected the lattice's numba engine to run here, but {problem}; fix by choosing "
            "engine='torch' or 'auto'"
        )
    if problem.startswith("numba") and not _warned_no_numba:
        _warned_no_numba = True
        warnings.warn(
            f"crfstereo: {problem}: the dense CRF uses the slower PyTorch lattice", stacklevel=3
        )
    return "torch"


def _float16_supported() -> bool:
    from crfstereo.crf._permutohedral_numba import float16_supported

    return float16_supported()


_MAX_CODE = 2**62
# blur steps composed into one sparse pass (3 steps: at most 27 entries per row)
_BLUR_GROUP = 3


def _elevation_scale(d: int, device=None) -> Tensor:
    """``(d,)`` float64 factors of the embedding, scaled so that the lattice blur approximates a
    unit-variance Gaussian in feature units (Adams et al., sec. 3.1); both engines use these
    exact values (``scalar / tensor`` rounds like ``scalar * tensor.reciprocal()`` in torch)."""
    inverse_std = math.sqrt(2.0 / 3.0) * (d + 1)
    index = torch.arange(d, device=device, dtype=torch.float64)
    return inverse_std / torch.sqrt((index + 1) * (index + 2))


class _SparseRows:
    """A sparse ``(R, K)`` matrix in CSR form, applied to dense ``(K, c)`` blocks.

    The product is one fused ``embedding_bag`` (weighted sum of gathered rows per output row),
    2-4x faster than ``torch.sparse.mm`` on CPU; it runs on any device and dtype.
    """

    def __init__(self, rows: Tensor, columns: Tensor, weights: Tensor, num_columns: int):
        self.rows = rows  # (R + 1,) int64 row pointers
        self.columns = columns  # (nnz,) int64
        self.weights = weights  # (nnz,)
        self.num_rows = rows.numel() - 1
        self.num_columns = int(num_columns)
        self._converted = None  # weights in the dtype of the last values (lower precision)

    @property
    def nnz(self) -> int:
        return self.columns.numel()

    def __matmul__(self, values: Tensor) -> Tensor:
        # values: (K, c) -> (R, c)
        weights = self.weights
        if weights.dtype != values.dtype:
            if self._converted is None or self._converted.dtype != values.dtype:
                self._converted = weights.to(values.dtype)
            weights = self._converted
        return F.embedding_bag(
            self.columns, values, self.rows[:-1], mode="sum", per_sample_weights=weights
        )

    def to_dense(self) -> Tensor:
        counts = self.rows[1:] - self.rows[:-1]
        row_index = torch.repeat_interleave(
            torch.arange(self.num_rows, device=counts.device), counts
        )
        dense = self.weights.new_zeros(self.num_rows, self.num_columns)
        dense.index_put_((row_index, self.columns), self.weights, accumulate=True)
        return dense


def _stack_rows(top: _SparseRows, bottom: _SparseRows, *, column_shift: int) -> _SparseRows:
    """``[top; bottom]`` with the bottom's columns shifted by ``column_shift``."""
    rows = torch.cat([top.rows, bottom.rows[1:] + top.nnz])
    return _SparseRows(
        rows,
        torch.cat([top.columns, bottom.columns + column_shift]),
        torch.cat([top.weights, bottom.weights]),
        max(top.num_columns, bottom.num_columns + column_shift),
    )


def _merge_rows(left: _SparseRows, right: _SparseRows, *, column_shift: int, scale: float):
    """``scale * [left, right]`` (side by side: row r holds both rows r), right shifted."""
    device = left.rows.device
    R = left.num_rows
    left_counts = left.rows[1:] - left.rows[:-1]
    rows = left.rows + right.rows
    # entry k of row r goes to rows[r] + (k - left.rows[r]) (left), after the row's left part
    left_row = torch.repeat_interleave(torch.arange(R, device=device), left_counts)
    right_row = torch.repeat_interleave(
        torch.arange(R, device=device), right.rows[1:] - right.rows[:-1]
    )
    left_target = torch.arange(left.nnz, device=device) + right.rows[left_row]
    right_target = torch.arange(right.nnz, device=device) + left.rows[right_row + 1]
    columns = torch.empty(left.nnz + right.nnz, dtype=torch.int64, device=device)
    columns[left_target] = left.columns
    columns[right_target] = right.columns + column_shift
    weights = left.weights.new_empty(left.nnz + right.nnz)
    weights[left_target] = left.weights * scale
    weights[right_target] = right.weights * scale
    return _SparseRows(rows, columns, weights, left.num_columns + column_shift)


class _LatticeFilterFunction(torch.autograd.Function):
    """``values (M, C) -> lattice filter (M, C)``; backward applies the exact adjoint."""

    @staticmethod
    def forward(ctx, values: Tensor, lattice: PermutohedralLattice) -> Tensor:  # type: ignore[override]
        ctx.lattice = lattice
        return lattice._apply(values)

    @staticmethod
    def backward(ctx, grad_output: Tensor):  # type: ignore[override]
        return ctx.lattice._apply(grad_output.contiguous(), transpose=True), None


class PermutohedralLattice:
    """A permutohedral lattice built from per-pixel features, reusable for many filterings.

    Args:
        features: ``(B, F, H, W)`` float features already divided by their kernel widths (e.g.
            ``(x / theta_alpha, y / theta_alpha, 255 r / theta_beta, ...)``). ``F >= 1``.
        symmetric: average the blur in both direction orders (an exactly symmetric filter, ~2x
            the blur cost); False blurs in one order like Krähenbühl's code (the backward pass
            then applies the reverse order, the exact adjoint).
        value_dtype: dtype of the lattice buffers (splat, blur, slice), default the features'
            dtype. ``torch.float16`` and ``torch.bfloat16`` halve the buffers' memory traffic;
            sums still accumulate in float32, inputs and outputs keep the features' dtype.
            float16 rounds each stored value to ~5e-4 relative (bfloat16: ~4e-3); the Numba
            engine scales a float16 filtering by a power of two so that nothing overflows.
        max_chunk_elements: upper bound on ``V * channels`` for one pass of the blur; channels
            are processed in chunks so that the lattice buffers stay below it (PyTorch engine).
        engine: ``"auto"`` (default: the compiled Numba kernels on the CPU, PyTorch elsewhere,
            see :func:`resolve_lattice_engine`), ``"numba"`` or ``"torch"``. Both build the same
            lattice (the same vertices and weights; vertex numbering differs) and apply the
            same operator, to float rounding; the PyTorch engine is the reference and the CUDA
            path.
        block_channels: channels per pass of the Numba engine; default: the fewest equal
            blocks whose two (symmetric: three) ``(V, c)`` buffers fit in 1 GiB. The buffers
            are reused by every filtering of the lattice.

    Example:
        >>> import torch
        >>> ys, xs = torch.meshgrid(torch.arange(8.0), torch.arange(8.0), indexing="ij")
        >>> features = torch.stack([xs, ys])[None] / 2.0
        >>> lattice = PermutohedralLattice(features)
        >>> lattice.filter(torch.ones(1, 3, 8, 8)).shape
        torch.Size([1, 3, 8, 8])
    """

    def __init__(
        self,
        features: Tensor,
        *,
        symmetric: bool = True,
        value_dtype: torch.dtype | None = None,
        max_chunk_elements: int = 2**27,
        engine: str = "auto",
        block_channels: int | None = None,
    ) -> None:
        if not isinstance(features, Tensor) or features.ndim != 4:
            raise InputError(
                "expected features of shape (B, F, H, W), got "
                f"{getattr(features, 'shape', type(features).__name__)}; fix by stacking the "
                "scaled feature maps along dim 1"
            )
        if not features.is_floating_point():
            raise InputError(f"expected floating-point features, got {features.dtype}")
        if not bool(torch.isfinite(features).all()):
            raise InputError("expected finite features, got NaN or inf; fix by cleaning the input")
        B, F, H, W = features.shape
        self.batch_size, self.height, self.width = B, H, W
        self.dimension = F
        self.dtype = features.dtype
        self.device = features.device
        self.max_chunk_elements = int(max_chunk_elements)
        self.value_dtype = features.dtype if value_dtype is None else value_dtype
        if not self.value_dtype.is_floating_point:
            raise InputError(f"expected a floating-point value_dtype, got {self.value_dtype}")
        self.symmetric = bool(symmetric)
        self.engine = resolve_lattice_engine(engine, features.device, self.value_dtype)
        self._numba = None
        if self.engine == "numba":
            if block_channels is not None and block_channels < 1:
                raise InputError(f"expected block_channels >= 1, got {block_channels}")
            self._build_numba(features, block_channels)
            return
        with warnings.catch_warnings():
            # torch's "sparse CSR is beta" / "invariant checks disabled" notices
            warnings.filterwarnings("ignore", message=".*[Ss]parse.*", category=UserWarning)
            self._build(features)

    # ------------------------------------------------------------------ construction
    def _build(self, features: Tensor) -> None:
        B, F, H, W = features.shape
        d = F
        N = H * W
        device = features.device
        # (B, F, H, W) -> (B*N, F); the embedding is done in float64 so the integer keys are
        # reproducible whatever the value dtype.
        positions = features.permute(0, 2, 3, 1).reshape(B * N, F).to(torch.float64)
        M = positions.shape[0]

        # Elevate onto the hyperplane sum(x) = 0 of R^(d+1), scaled so that the lattice blur
        # approximates a unit-variance Gaussian in feature units (Adams et al., sec. 3.1).
        scaled = positions * _elevation_scale(d, device)  # (M, d)
        # elevated[i] = sum_{k >= i} c_k - i * c_{i-1}
        tail_sums = torch.flip(torch.cumsum(torch.flip(scaled, [1]), 1), [1])  # (M, d)
        elevated = torch.zeros(M, d + 1, device=device, dtype=torch.float64)
        elevated[:, :d] = tail_sums
        elevated[:, 1:] -= torch.arange(1, d + 1, device=device, dtype=torch.float64) * scaled

        # Nearest remainder-0 lattice point and the permutation (rank) of the residuals.
        down = torch.floor(elevated / (d + 1)) * (d + 1)
        up = down + (d + 1)
        rem0 = torch.where(up - elevated < elevated - down, up, down)
        coordinate_sum = torch.round(rem0.sum(1) / (d + 1)).to(torch.int64)  # (M,)
        residual = elevated - rem0
        # rank[i] = number of coordinates with a larger residual (ties broken by index)
        greater = residual[:, None, :] > residual[:, :, None]  # (M, i, j): r_j > r_i
        ties = (residual[:, None, :] == residual[:, :, None]) & (
            torch.arange(d + 1, device=device)[None, :]
            < torch.arange(d + 1, device=device)[:, None]
        )[None]
        rank = (greater | ties).sum(2).to(torch.int64)  # (M, d+1)
        del greater, ties
        rem0_int = torch.round(rem0).to(torch.int64)
        s = coordinate_sum[:, None]
        positive = s > 0
        negative = s < 0
        wrap_down = positive & (rank >= d + 1 - s)
        wrap_up = negative & (rank < -s)
        rem0_int = (
            rem0_int - (d + 1) * wrap_down.to(torch.int64) + (d + 1) * wrap_up.to(torch.int64)
        )
        rank = rank + s
        rank = rank - (d + 1) * wrap_down.to(torch.int64) + (d + 1) * wrap_up.to(torch.int64)
        residual = (elevated - rem0_int.to(torch.float64)) / (d + 1)

        # Barycentric weights of the d+1 simplex vertices.
        barycentric = torch.zeros(M, d + 2, device=device, dtype=torch.float64)
        barycentric.scatter_add_(1, d - rank, residual)
        barycentric.scatter_add_(1, d - rank + 1, -residual)
        barycentric[:, 0] += 1.0 + barycentric[:, d + 1]
        weights = barycentric[:, : d + 1]  # (M, d+1), vertex k has remainder k

        # Vertex keys: rem0 + canonical simplex offset of remainder k; only d coordinates are
        # stored since they sum to zero.
        remainders = torch.arange(d + 1, device=device)
        # (M, k, i): key_i = rem0_i + k - (d+1) * [rank_i > d - k]
        keys = (
            rem0_int[:, None, :d]
            + remainders[None, :, None]
            - (d + 1) * (rank[:, None, :d] > (d - remainders)[None, :, None]).to(torch.int64)
        )
        # Mixed-radix integer code, with a margin of d+1 so that neighbours stay in range and
        # the batch index in the most significant place.
        low = keys.amin(dim=(0, 1)) - (d + 1)
        high = keys.amax(dim=(0, 1)) + (d + 1)
        radix = (high - low + 1).tolist()
        strides = []
        total = 1
        for value in radix:
            strides.append(total)
            total *= int(value)
        if total * B >= _MAX_CODE:
            raise InputError(
                f"expected features spanning a lattice of fewer than 2^62 cells, got {total * B}; "
                "fix by using wider kernel widths or cropping the image"
            )
        stride_tensor = torch.tensor(strides, device=device, dtype=torch.int64)
        batch_index = torch.arange(B, device=device).repeat_interleave(N)  # (M,)
        codes = ((keys - low) * stride_tensor).sum(2) + (batch_index * total)[:, None]  # (M, d+1)
        unique_codes, inverse = torch.unique(codes.reshape(-1), sorted=True, return_inverse=True)
        V = unique_codes.shape[0]
        self.num_vertices = V

        # Lattice edges along the d+1 directions: (v, v + u_j) with u_j = (-1, ..., +d at j,
        # ..., -1), both vertices occupied; missing neighbours simply have no edge (contribute 0).
        edges = []
        for j in range(d + 1):
            offset = torch.full((d,), -1, device=device, dtype=torch.int64)
            if j < d:
                offset[j] = d
            delta = int((offset * stride_tensor).sum())
            target = unique_codes + delta
            position = torch.searchsorted(unique_codes, target).clamp_(max=V - 1)
            found = unique_codes[position] == target
            first = torch.nonzero(found).squeeze(1)
            second = position[found]
            # blur step: value[a] += value[b] / 2 and value[b] += value[a] / 2 for every edge
            edges.append((torch.cat([second, first]), torch.cat([first, second])))
        self._edges = edges
        self._passes_reverse = None
        self._build_blur_operators(V)

        # Sparse splat (V, M) and slice (M, V) matrices, built directly in CSR: the slice rows
        # are the pixels (d+1 distinct vertices each); the splat is its transpose, whose row
        # order comes from one stable sort of the vertex indices.
        dtype = features.dtype
        vertex = inverse.reshape(-1)  # (M*(d+1),) vertex of (pixel, k), pixel-major
        weight_values = weights.reshape(-1).to(dtype)
        alpha = 1.0 / (1.0 + 2.0 ** (-d))
        slice_rows = torch.arange(0, M * (d + 1) + 1, d + 1, device=device)
        self._slice = _SparseRows(slice_rows, vertex, weight_values * alpha, V)  # (M, V)
        order = torch.sort(vertex, stable=True).indices
        counts = torch.bincount(vertex, minlength=V)
        splat_rows = torch.zeros(V + 1, dtype=torch.int64, device=device)
        splat_rows[1:] = torch.cumsum(counts, 0)
        self._splat = _SparseRows(  # (V, M)
            splat_rows, torch.div(order, d + 1, rounding_mode="floor"), weight_values[order], M
        )

        self._set_self_weight(weights)

    def _set_self_weight(self, weights: Tensor) -> None:
        """``self_weight`` and ``constant_response`` ``(B, N, 1)`` from the barycentric
        ``weights`` ``(M, d + 1)`` (float64) of a built lattice."""
        B, N, d = self.batch_size, self.height * self.width, self.dimension
        M = B * N
        # Self weight: s_i^T B s_i * alpha assuming every intermediate vertex of the blur paths
        # exists; B between simplex vertices k, k' (|k - k'| = m) is 2^-m + 2^-(d+1-m), and
        # 1 + 2^-d on the diagonal (see docs/crf.md).
        remainders = torch.arange(d + 1, device=weights.device)
        m = (remainders[:, None] - remainders[None, :]).abs().to(torch.float64)
        blur_between = torch.where(
            m == 0, torch.full_like(m, 1.0 + 2.0 ** (-d)), 2.0 ** (-m) + 2.0 ** (-(d + 1 - m))
        )
        alpha = 1.0 / (1.0 + 2.0 ** (-d))
        self_weight = torch.einsum("mk,kl,ml->m", weights, blur_between, weights) * alpha
        # Where intermediate vertices are missing the true self weight is smaller; never let it
        # exceed the pixel's whole response to a constant field (its degree including self).
        degree = self._apply(torch.ones(M, 1, dtype=self.dtype, device=self.device)).reshape(M)
        self_weight = torch.minimum(self_weight.to(self.device, self.dtype), degree)
        self.self_weight = self_weight.reshape(B, N, 1)
        self.constant_response = degree.reshape(B, N, 1)  # filter of ones, self included

    def _build_numba(self, features: Tensor, block_channels: int | None) -> None:
        """The same lattice built by the compiled kernels (``engine="numba"``, CPU)."""
        from crfstereo.crf._permutohedral_numba import NumbaLattice
        from crfstereo.runtime import numba_threads

        B, F, H, W = features.shape
        # (B, F, H, W) -> (B*N, F), float64 so that the integer keys are reproducible
        positions = features.permute(0, 2, 3, 1).reshape(B * H * W, F).to(torch.float64)
        numba_threads()
        try:
            self._numba = NumbaLattice(
                np.ascontiguousarray(positions.numpy()),
                _elevation_scale(F).numpy(),
                H * W,
                symmetric=self.symmetric,
                weight_dtype=np.float64 if self.dtype == torch.float64 else np.float32,
                storage=_NUMBA_STORAGE.get(self.value_dtype, "native"),
                block_channels=block_channels,
                width=W,
            )
        except OverflowError as error:
            raise InputError(
                f"expected features spanning a lattice of fewer than 2^62 cells, got {error}; "
                "fix by using wider kernel widths or cropping the image"
            ) from None
        self.num_vertices = self._numba.num_vertices
        self._set_self_weight(torch.from_numpy(self._numba.barycentric))

    def _build_blur_operators(self, V: int) -> None:
        """Compose the ``d + 1`` blur steps into a few sparse passes (see ``docs/crf.md``).

        Directions are grouped by ``_BLUR_GROUP``; the product of a group's steps is one sparse
        matrix with at most ``3^group`` entries per row (paths through missing vertices drop
        out exactly as in the step-by-step blur). The symmetric blur runs both orders together:
        the first pass stacks both orders' first groups (``(2V, V)``), the last merges both
        orders' last groups with weight 1/2 (``(V, 2V)``).
        """
        device = self.device
        directions = len(self._edges)
        sentinel = V
        tables = []  # (V + 1, 3) = (self, +u_j, -u_j) neighbours, sentinel where missing
        for source, destination in self._edges:
            half = source.numel() // 2
            first, second = destination[:half], source[:half]  # second = first + u_j
            table = torch.full((V + 1, 3), sentinel, dtype=torch.int64, device=device)
            table[:V, 0] = torch.arange(V, device=device)
            table[first, 1] = second
            table[second, 2] = first
            tables.append(table)

        step_moves = torch.tensor([0, 1, 1], dtype=torch.int8, device=device)

        def compose(order: list[int]) -> _SparseRows:
            # rows of B_{order[-1]} ... B_{order[0]}: expand from the last-applied step inward,
            # dropping paths through missing vertices after every step; an entry's weight is
            # 2^-(number of non-self steps on its path)
            row_of = torch.arange(V, device=device)
            columns = row_of
            moves = torch.zeros(V, dtype=torch.int8, device=device)
            for j in reversed(order):
                expanded = tables[j][columns].reshape(-1)  # (entries * 3,)
                keep = torch.nonzero(expanded != sentinel).squeeze(1)
                parent = torch.div(keep, 3, rounding_mode="floor")
                columns = expanded[keep]
                row_of = row_of[parent]
                moves = moves[parent] + step_moves[keep - 3 * parent]
            rows = torch.zeros(V + 1, dtype=torch.int64, device=device)
            rows[1:] = torch.cumsum(torch.bincount(row_of, minlength=V), 0)
            weights = torch.pow(0.5, moves.to(self.dtype))
            return _SparseRows(rows, columns, weights, V)

        forward_order = list(range(directions))
        groups = [
            forward_order[start : start + _BLUR_GROUP]
            for start in range(0, directions, _BLUR_GROUP)
        ]
        forward = [compose(group) for group in groups]
        if not self.symmetric:
            self._passes_forward = forward
            # the adjoint (reverse order) is built on first use (backward pass only)
            self._compose_reverse = lambda: [compose(group[::-1]) for group in reversed(groups)]
            return
        reverse = [compose(group[::-1]) for group in reversed(groups)]
        if len(groups) == 1:
            self._passes_symmetric = [
                _merge_rows(forward[0], reverse[0], column_shift=0, scale=0.5)
            ]
            return
        passes = [_stack_rows(forward[0], reverse[0], column_shift=0)]
        for middle_forward, middle_reverse in zip(forward[1:-1], reverse[1:-1], strict=True):
            passes.append(_stack_rows(middle_forward, middle_reverse, column_shift=V))
        passes.append(_merge_rows(forward[-1], reverse[-1], column_shift=V, scale=0.5))
        self._passes_symmetric = passes

    # ------------------------------------------------------------------ filtering
    def _blur(self, buffer: Tensor, reverse: bool) -> Tensor:
        """Reference step-by-step ``[1/2, 1, 1/2]`` blur of ``buffer`` ``(V, c)``, in place.

        Not used by :meth:`filter` (which applies the composed passes); kept for tests.
        """
        order = range(len(self._edges))
        for j in reversed(order) if reverse else order:
            source, destination = self._edges[j]
            # gather every neighbour value before any update (each step reads the old values)
            gathered = buffer.index_select(0, source)
            buffer.index_add_(0, destination, gathered, alpha=0.5)
        return buffer

    def _apply(self, values: Tensor, *, transpose: bool = False) -> Tensor:
        """``(B*N, C)`` -> ``(B*N, C)``; no autograd (called inside the autograd function).

        ``transpose`` applies the adjoint (only differs from the forward when not symmetric).
        """
        M, C = values.shape
        if self._numba is not None:
            from crfstereo.runtime import numba_threads

            work = values.detach()
            if work.dtype != self.dtype or not work.is_contiguous():
                work = work.to(self.dtype).contiguous()
            out = torch.empty(M, C, dtype=self.dtype)
            numba_threads()
            self._numba.apply(work.numpy(), out.numpy(), transpose=transpose)
            return out.to(values.dtype)
        V = self.num_vertices
        chunk = max(1, min(C, self.max_chunk_elements // max(V, 1)))
        chunk = -(-C // -(-C // chunk))  # equal chunks: buffers of one size are reused
        out = None if chunk >= C else values.new_empty(M, C)
        for start in range(0, C, chunk):
            part = values[:, start : start + chunk]
            c = part.shape[1]
            part = part.to(self.value_dtype, memory_format=torch.contiguous_format)
            blurred = self._splat @ part  # (V, c)
            if self.symmetric:
                passes = self._passes_symmetric
            else:
                passes = self._passes_forward
                if transpose:
                    if self._passes_reverse is None:
                        self._passes_reverse = self._compose_reverse()
                    passes = self._passes_reverse
            for blur_pass in passes:
                blurred = blur_pass @ blurred
            sliced = self._slice @ blurred  # (M, c)
            if out is None:
                return sliced.to(values.dtype)
            out[:, start : start + c] = sliced
        return out

    def scaled(self, scale: Tensor) -> PermutohedralLattice:
        """The filter ``diag(scale) K diag(scale)`` as a lattice sharing this one's blur.

        ``scale`` ``(B, N, 1)`` (or anything with ``B * N`` elements, pixel-major) is folded into
        the splat and slice weights, so the symmetric normalisation ``n^-1/2 K n^-1/2`` of mean
        field costs nothing extra. The result is still exactly symmetric (``symmetric=True``)
        or has the exact adjoint in its backward pass.
        """
        flat = scale.reshape(-1).to(self.dtype)
        if flat.numel() != self.batch_size * self.height * self.width:
            raise InputError(
                f"expected a scale with one value per pixel ({self.batch_size} x "
                f"{self.height * self.width}), got {tuple(scale.shape)}"
            )
        other = copy.copy(self)
        if self._numba is not None:
            other._numba = self._numba.scaled(flat.detach().cpu().numpy())
            other.self_weight = self.self_weight * flat.reshape(self.self_weight.shape) ** 2
            other.constant_response = None
            return other
        splat, slice_ = self._splat, self._slice
        other._splat = _SparseRows(
            splat.rows, splat.columns, splat.weights * flat[splat.columns], splat.num_columns
        )
        counts = slice_.rows[1:] - slice_.rows[:-1]
        other._slice = _SparseRows(
            slice_.rows,
            slice_.columns,
            slice_.weights * torch.repeat_interleave(flat, counts),
            slice_.num_columns,
        )
        other.self_weight = self.self_weight * flat.reshape(self.self_weight.shape) ** 2
        other.constant_response = None  # not the scaled filter's; recompute if needed
        return other

    def filter_pixels(self, values: Tensor) -> Tensor:
        """Filter values laid out pixel-major: ``(B, N, C)`` -> ``(B, N, C)``, ``N = H * W``.

        This is the layout mean field uses internally (labels contiguous); self included.
        """
        self._check(values)
        B, N, C = values.shape
        flat = values.reshape(B * N, C)  # (B, N, C) -> (B*N, C)
        if values.requires_grad:
            out = _LatticeFilterFunction.apply(flat, self)
        else:
            out = self._apply(flat)
        return out.reshape(B, N, C)

    def filter(self, values: Tensor) -> Tensor:
        """Gaussian-filter ``values`` ``(B, C, H, W)`` -> ``(B, C, H, W)``, self included."""
        check_filter_values(values, self.batch_size, self.height, self.width)
        B, C, H, W = values.shape
        pixels = values.permute(0, 2, 3, 1).reshape(B, H * W, C)  # (B, C, H, W) -> (B, N, C)
        out = self.filter_pixels(pixels)
        return out.reshape(B, H, W, C).permute(0, 3, 1, 2).contiguous()

    def _check(self, values: Tensor) -> None:
        check_filter_pixels(
            values,
            self.batch_size,
            self.height,
            self.width,
            fix="; fix by building the lattice from features of the same image",
        )
        if values.device != self.device or values.dtype != self.dtype:
            raise InputError(
                f"expected values on {self.device} with dtype {self.dtype} (those of the "
                f"lattice's features), got {values.device} / {values.dtype}; fix by calling "
                ".to(features) on the values"
            )


def permutohedral_filter(values: Tensor, features: Tensor) -> Tensor:
    """Approximate dense Gaussian filter ``(B, C, H, W) -> (B, C, H, W)`` on a permutohedral
    lattice built from ``features`` ``(B, F, H, W)`` (already divided by the widths).

    Self included: ``out_i ~ sum_j exp(-|f_i - f_j|^2 / 2) v_j``.
    """
    return PermutohedralLattice(features).filter(values)
