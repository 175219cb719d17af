"""The Numba engine of the permutohedral lattice (CPU engine of :mod:`crfstereo.crf.permutohedral`).

:class:`NumbaLattice` builds a lattice with the kernels of ``_lattice_build_numba`` (embed,
encode, number the vertices in tile order, neighbour table, splat lists) and filters on it with
those of ``_lattice_filter_numba`` (splat, blur along the chains, slice, the message slice of
the fused mean field). Both are plain functions over contiguous NumPy buffers, compiled once per
signature and cached on disk (``cache=True``); the caller
(:class:`~crfstereo.crf.permutohedral.PermutohedralLattice` with ``engine="numba"``) sets the
thread count from :mod:`crfstereo.runtime` before each call. They compute exactly the operator
the PyTorch engine defines (``docs/crf.md``), up to the order of floating-point sums.

Value buffers are float32; bfloat16 stored as ``uint16`` (the top half of a float32, rounded
to nearest even on store); or IEEE float16 stored as ``int16`` (converted by the CPU's own
instructions, F16C on x86, round to nearest even), with every sum accumulated in float32.
float16 holds at most 65504, so :class:`NumbaLattice` scales a float16 filtering by a power of
two chosen from an exact bound on every value the buffers will hold (:meth:`NumbaLattice.apply`).
"""

from __future__ import annotations

import copy
import math

import numpy as np

from crfstereo.crf._lattice_build_numba import (
    _EMPTY,
    embed,
    embed_blocks,
    encode,
    key_bounds,
    neighbour_table,
    number_vertices,
    splat_lists,
    tile_order,
)
from crfstereo.crf._lattice_filter_numba import (
    _from_bfloat16,
    _from_float16,
    _to_bfloat16,
    _to_float16,
    blur_chains,
    blur_step,
    chain_lists,
    float16_supported,
    slice_,
    slice_message,
    splat,
)

__all__ = [
    "NumbaLattice",
    "blur_chains",
    "blur_step",
    "chain_lists",
    "embed",
    "embed_blocks",
    "encode",
    "float16_supported",
    "key_bounds",
    "neighbour_table",
    "number_vertices",
    "slice_",
    "slice_message",
    "splat",
    "splat_lists",
    "tile_order",
    "_from_bfloat16",
    "_from_float16",
    "_to_bfloat16",
    "_to_float16",
]

_WORKSPACE_BYTES = 1 << 30  # default bound on a lattice's value buffers (docs/crf.md)
_TILE = 64  # pixels per side of the tiles in which vertices are numbered and pixels sliced
# float16 buffers: the bound of the largest stored value is scaled to just below 2^_FLOAT16_TOP
# (float16's largest is 65504 < 2^16), by at most 2^_FLOAT16_SHIFT either way
_FLOAT16_TOP = 15
_FLOAT16_SHIFT = 64


# ---------------------------------------------------------------------------- engine
class NumbaLattice:
    """The lattice of one batch of feature maps, built and applied by the kernels above.

    Built from ``positions`` ``(M, d)`` float64 (``M = B * N``, pixel-major, image-major) and
    the embedding's ``elevation_scale`` ``(d,)``;
    :meth:`apply` filters ``(M, C)`` values in channel blocks of ``block_channels``.
    ``weight_dtype`` (float32 or float64) is the accumulation dtype, ``storage`` the dtype of
    the lattice buffers: the same (``"native"``), ``"bfloat16"`` or ``"float16"`` (float32
    accumulation; float16 filterings are scaled by a power of two so that no buffer value
    exceeds ``2^15``, see :meth:`apply`). With the images'
    ``width``, vertices are numbered and pixels sliced tile by tile (``tile`` pixels square,
    :func:`tile_order`); without it, or with ``tile=0``, in row-major order. Either way the
    filter's output is the same bit for bit (only the vertices' places in the buffers move).
    """

    def __init__(
        self,
        positions: np.ndarray,
        elevation_scale: np.ndarray,
        pixels_per_image: int,
        *,
        symmetric: bool,
        weight_dtype: np.dtype,
        storage: str,
        block_channels: int | None,
        width: int | None = None,
        tile: int = _TILE,
    ) -> None:
        M, d = positions.shape
        if width is None or tile <= 0:
            self.order = np.arange(M, dtype=np.int64)
        else:
            images, height = M // pixels_per_image, pixels_per_image // width
            self.order = tile_order(images, height, width, tile)
        self.dimension = d
        self.points = d + 1
        self.symmetric = symmetric
        self.weight_dtype = np.dtype(weight_dtype)
        self.storage = storage
        self.block_channels = block_channels
        keys = np.empty((M, d + 1, d), np.int64)
        weights = np.empty((M, d + 1), np.float64)
        lows = np.empty((embed_blocks(M), d), np.int64)
        highs = np.empty((embed_blocks(M), d), np.int64)
        embed(positions, elevation_scale, keys, weights, lows, highs)
        self.barycentric = weights  # (M, d+1) float64, vertex k has remainder k
        # Mixed-radix codes with a margin of d+1 so that neighbours stay in range (as the
        # PyTorch engine); the image index is the most significant digit.
        low, high = key_bounds(lows, highs)
        low, high = low - (d + 1), high + (d + 1)
        strides = np.ones(d, np.int64)
        total = 1
        for i in range(d):
            strides[i] = total
            total *= int(high[i] - low[i] + 1)
        images = M // pixels_per_image
        if total * images >= 2**62:
            raise OverflowError(total * images)
        codes = np.empty(M * (d + 1), np.int64)
        encode(keys, low, strides, pixels_per_image, total, codes)
        del keys
        capacity = 1 << max(4, int(codes.shape[0] * 2 - 1).bit_length())
        table_codes = np.empty(capacity, np.int64)
        table_vertices = np.full(capacity, _EMPTY, np.int32)
        vertex_codes = np.empty(codes.shape[0], np.int64)
        self.vertex_of, V = number_vertices(
            codes, self.order, table_codes, table_vertices, vertex_codes
        )
        del codes
        self.num_vertices = V
        # u_j = (-1, ..., +d at j, ..., -1) restricted to the first d coordinates
        deltas = np.empty(d + 1, np.int64)
        for j in range(d + 1):
            offset = np.full(d, -1, np.int64)
            if j < d:
                offset[j] = d
            deltas[j] = int((offset * strides).sum())
        self.neighbours = np.empty((V, d + 1, 2), np.int32)
        neighbour_table(vertex_codes[:V], table_codes, table_vertices, deltas, self.neighbours)
        del table_codes, table_vertices, vertex_codes
        self.chains = [chain_lists(self.neighbours, j) for j in range(d + 1)]
        self.splat_rows, self.splat_entries = splat_lists(self.vertex_of, V, d + 1)
        flat = weights.reshape(-1).astype(self.weight_dtype)
        self.splat_weights = flat
        self.slice_weights = flat * self.weight_dtype.type(1.0 / (1.0 + 2.0 ** (-d)))
        self._buffers: list[np.ndarray] = []
        self._reset_float16()

    def _reset_float16(self) -> None:
        # per set of weights: the bound of the buffers' values per unit input (_value_bound)
        # and the weights scaled by 2^-k / 2^k, per exponent k (_float16_weights)
        self._bound: float | None = None
        self._scaled_weights: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def scaled(self, scale: np.ndarray) -> NumbaLattice:
        """The filter ``diag(scale) K diag(scale)`` (``scale`` ``(M,)``), sharing the lattice."""
        other = copy.copy(self)
        per_entry = np.repeat(scale.astype(self.weight_dtype), self.points)
        other.splat_weights = self.splat_weights * per_entry
        other.slice_weights = self.slice_weights * per_entry
        other._buffers = self._buffers  # the same workspace: one filtering at a time
        other._reset_float16()
        return other

    def _value_bound(self) -> float:
        """A bound on every value the buffers hold, in splat, blur or either order, when every
        input is at most 1 in absolute value: ``2^(d + 1)`` times the largest splat mass
        ``sum |w|`` of a vertex. The splat puts at most its mass on a vertex, and a blur step
        ``v + (v_- + v_+) / 2`` at most doubles the largest value (the symmetrised blur's mean
        is below the larger order), so a filtering of ``x`` stores at most ``max|x|`` times
        this. Looser than the buffers' true maximum (12-33x on a KITTI image), which costs no
        precision: the scaled values stay far above float16's subnormals. One pass over the
        splat weights per set of weights (:meth:`scaled` makes its own)."""
        if self._bound is None:
            mass = np.bincount(
                self.vertex_of, weights=np.abs(self.splat_weights), minlength=self.num_vertices
            )
            self._bound = float(mass.max(initial=0.0)) * 2.0**self.points * (1.0 + 1e-4)
        return self._bound

    def _float16_weights(self, values: np.ndarray, value_bound: float | None):
        """``(splat weights * 2^-k, slice weights * 2^k)`` for a float16 filtering of
        ``values``: ``k`` puts the bound of the largest stored value (``max|values|``, or
        ``value_bound`` when the caller knows one, times :meth:`_value_bound`) just below
        ``2^15``, well inside float16's 65504 and as far above its subnormals as it goes.
        Scaling by a power of two is exact, so only the stores round."""
        if value_bound is None:  # max |values| without an |values| temporary
            value_bound = max(float(values.max(initial=0.0)), -float(values.min(initial=0.0)))
        top = value_bound * self._value_bound()
        exponent = 0
        if top > 0.0 and math.isfinite(top):
            exponent = min(max(math.frexp(top)[1] - _FLOAT16_TOP, -_FLOAT16_SHIFT), _FLOAT16_SHIFT)
        if exponent not in self._scaled_weights:
            down = self.weight_dtype.type(2.0**-exponent)
            up = self.weight_dtype.type(2.0**exponent)
            self._scaled_weights[exponent] = (self.splat_weights * down, self.slice_weights * up)
        return self._scaled_weights[exponent]

    def _storage_dtype(self) -> np.dtype:
        if self.storage == "float16":
            return np.dtype(np.int16)
        return np.dtype(np.uint16) if self.storage == "bfloat16" else self.weight_dtype

    def _block_width(self, channels: int) -> int:
        """Channels per pass: ``block_channels``, or by default the fewest equal blocks whose
        buffers stay within ``_WORKSPACE_BYTES`` (one pass over all channels amortises the
        per-vertex index work; smaller blocks were measured slower, docs/crf.md)."""
        if self.block_channels is not None:
            width = max(1, min(channels, self.block_channels))
        else:
            per_channel = self.num_vertices * self._storage_dtype().itemsize * self._buffer_count
            width = max(1, min(channels, _WORKSPACE_BYTES // max(per_channel, 1)))
        blocks = -(-channels // width)
        return -(-channels // blocks)  # equal blocks: one workspace size

    @property
    def _buffer_count(self) -> int:
        # the blur runs in place; the symmetric one keeps the splat for its second order
        return 2 if self.symmetric else 1

    def _workspace(self, channels: int) -> list[np.ndarray]:
        # (V, c) buffers reused by every filtering of this lattice (fresh pages cost more than
        # the arithmetic on them on this project's VM: docs/crf.md)
        shape = (self.num_vertices, channels)
        if not self._buffers or self._buffers[0].shape != shape:
            self._buffers[:] = []  # free the old ones first
            self._buffers[:] = [
                np.empty(shape, self._storage_dtype()) for _ in range(self._buffer_count)
            ]
        return self._buffers

    def message(
        self,
        q: np.ndarray,
        out: np.ndarray,
        self_coefficient: np.ndarray,
        label_weight: np.ndarray,
        *,
        accumulate: bool,
        value_bound: float | None = None,
    ) -> None:
        """Mean-field message fused into the slice: ``out (M, D) (+)= label_weight * (K q -
        self_coefficient * q)`` (``self_coefficient`` ``(M,)``, ``label_weight`` ``(D,)``)."""
        self.apply(
            q, out, epilogue=(q, self_coefficient, label_weight, accumulate),
            value_bound=value_bound,
        )  # fmt: skip

    def apply(
        self,
        values: np.ndarray,
        out: np.ndarray,
        *,
        transpose: bool = False,
        epilogue: tuple | None = None,
        value_bound: float | None = None,
    ) -> None:
        """``out (M, C) = S^T B S values (M, C)``; ``transpose`` applies the adjoint (the
        reverse blur order; only differs when not symmetric). ``value_bound``: an upper bound
        on ``|values|`` (1 for marginals), which spares float16 buffers a pass over the values
        to find it; unused by the other storages."""
        M, C = values.shape
        splat_weights, slice_weights = self.splat_weights, self.slice_weights
        if self.storage == "float16":
            splat_weights, slice_weights = self._float16_weights(values, value_bound)
        width = self._block_width(C)
        directions = list(range(self.points))
        half = self.weight_dtype.type(0.5)
        workspace = self._workspace(width)
        V = self.num_vertices
        for start in range(0, C, width):
            c = min(width, C - start)
            # (V, width) storage seen as a contiguous (V, c) block
            views = [b.reshape(-1)[: V * c].reshape(V, c) for b in workspace]
            first = views[0]
            second = views[1] if self.symmetric else first[:0]
            splat(
                values,
                start,
                self.splat_rows,
                self.splat_entries,
                splat_weights,
                self.points,
                first,
                second,
            )
            steps = directions[::-1] if transpose and not self.symmetric else directions
            for direction in steps:
                blur_chains(first, *self.chains[direction], half)
            if self.symmetric:
                # the second order, on the splat's copy; its last step writes the mean of both
                # orders over the first one's result
                for direction in directions[:0:-1]:
                    blur_chains(second, *self.chains[direction], half)
                blur_step(second, self.neighbours, directions[0], half, True, first)
            common = (first, self.vertex_of, slice_weights, self.points, self.order)
            if epilogue is None:
                slice_(*common, out, start)
            else:
                slice_message(*common, out, start, *epilogue)
