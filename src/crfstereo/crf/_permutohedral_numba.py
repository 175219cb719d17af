"""Numba kernels of the permutohedral lattice (CPU engine of :mod:`crfstereo.crf.permutohedral`).

Plain functions over contiguous NumPy buffers, compiled once per signature and cached on disk
(``cache=True``); the caller (:class:`~crfstereo.crf.permutohedral.PermutohedralLattice` with
``engine="numba"``) sets the thread count from :mod:`crfstereo.runtime` before each call. They
compute exactly the operator the PyTorch engine defines (``docs/crf.md``), up to the order of
floating-point sums:

- :func:`embed`: per pixel, the enclosing simplex's ``d + 1`` vertex codes and barycentric
  weights (the PyTorch build's arithmetic, in float64, pixel by pixel);
- :func:`number_vertices`: a hash table of the codes, vertices numbered in order of first
  appearance (pixel-major, remainder-minor), so the same input always gives the same lattice;
- :func:`neighbour_table`: for every vertex and each of the ``d + 1`` lattice directions, the
  vertex one step forward and one step back (``-1`` where the lattice has none);
- :func:`splat_lists`: the vertex -> (pixel, weight) lists of the splat (CSR, pixel order);
- :func:`chain_lists`: for each direction, the lattice's lines along it (chains of vertices);
- :func:`splat`, :func:`blur_chains`, :func:`slice_`: the filter over channels-last ``(V, c)``
  blocks, parallel over vertices (splat), chains (blur, in place) or pixels (slice): no
  atomics, no allocation. :func:`blur_step` is the two-buffer blur step, the reference of
  :func:`blur_chains` and the symmetrised blur's last (averaging) step.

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
from llvmlite import binding, ir
from numba import njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic, overload

_EMPTY = -1
_BLOCK = 1024  # pixels or vertices per parallel task (scratch buffers are per block)
_WORKSPACE_BYTES = 1 << 30  # default bound on a lattice's value buffers (docs/crf.md)
_AHEAD = 2  # rows (vertices, pixels) ahead whose gathered rows are prefetched
# chain members ahead whose rows blur_chains prefetches: its loop does less work per gathered
# row than the slice's, so the row must be asked for earlier (docs/crf.md: 8 against 2 took
# one chain step at KITTI size from 0.039-0.041 to 0.022-0.027 s)
_CHAIN_AHEAD = 8
# The splat's: entries (pixel rows) ahead in the vertex lists. One splat at KITTI size against
# none (docs/crf.md, benchmarks/results/lattice_kernels_375x1242_splat_prefetch.json): 0.057
# against 0.079 s (float32, 114 channels), 0.064 against 0.086 s (bfloat16, 228); 2 to 12
# entries ahead were within this machine's noise of each other.
_SPLAT_AHEAD = 8
_TILE = 64  # pixels per side of the tiles in which vertices are numbered and pixels sliced
# float16 buffers: the bound of the largest stored value is scaled to just below 2^_FLOAT16_TOP
# (float16's largest is 65504 < 2^16), by at most 2^_FLOAT16_SHIFT either way
_FLOAT16_TOP = 15
_FLOAT16_SHIFT = 64


# ---------------------------------------------------------------------------- bfloat16
@njit(cache=True, inline="always")
def _to_bfloat16(value):
    bits = np.float32(value).view(np.uint32)
    # round to nearest even on the 16 dropped bits (finite inputs only: lattice values are)
    bits = np.uint32(bits + np.uint32(0x7FFF) + ((bits >> np.uint32(16)) & np.uint32(1)))
    return np.uint16(bits >> np.uint32(16))


@njit(cache=True, inline="always")
def _from_bfloat16(value):
    return np.uint32(np.uint32(value) << np.uint32(16)).view(np.float32)


# ---------------------------------------------------------------------------- float16
# LLVM's half type, converted by fpext / fptrunc: on x86 with F16C (every AVX2 CPU) these are
# vcvtph2ps / vcvtps2ph, vectorised with the loops around them. The bits live in int16 arrays
# (Numba has no float16 type on the CPU), which is how the kernels tell them from bfloat16.
def float16_supported() -> bool:
    """Whether this CPU converts float16 in hardware (x86: F16C; other architectures: their
    LLVM lowering, assumed native). Without it LLVM would call runtime helpers that Numba's
    JIT may not link, so the engine then leaves float16 buffers to PyTorch."""
    import platform

    if platform.machine().lower() not in ("x86_64", "amd64", "i386", "i686"):
        return True
    return bool(binding.get_host_cpu_features().get("f16c", False))


@intrinsic
def _from_float16(typingctx, bits):
    """int16 bits of an IEEE half -> float32 (exact)."""
    if bits != types.int16:
        return None

    def codegen(context, builder, signature, args):
        return builder.fpext(builder.bitcast(args[0], ir.HalfType()), ir.FloatType())

    return types.float32(types.int16), codegen


@intrinsic
def _to_float16(typingctx, value):
    """float32 -> int16 bits of the nearest IEEE half (ties to even; above 65504: inf)."""
    if value != types.float32:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(builder.fptrunc(args[0], ir.HalfType()), ir.IntType(16))

    return types.int16(types.float32), codegen


def _get(row, index):
    """``row[index]`` in its accumulation dtype (bfloat16 stored as uint16, float16 as int16
    -> float32)."""


def _put(row, index, value):
    """``row[index] = value`` (rounded to bfloat16 for a uint16 row, float16 for int16)."""


@overload(_get, inline="always")
def _get_typed(row, index):
    # chosen at compile time from the buffer's dtype
    if row.dtype == types.uint16:
        return lambda row, index: _from_bfloat16(row[index])
    if row.dtype == types.int16:
        return lambda row, index: _from_float16(row[index])
    return lambda row, index: row[index]


@overload(_put, inline="always")
def _put_typed(row, index, value):
    if row.dtype == types.uint16:

        def put_bfloat16(row, index, value):
            row[index] = _to_bfloat16(value)

        return put_bfloat16
    if row.dtype == types.int16:

        def put_float16(row, index, value):
            row[index] = _to_float16(np.float32(value))

        return put_float16

    def put(row, index, value):
        row[index] = value

    return put


# ---------------------------------------------------------------------------- prefetch
# llvm.prefetch is named for opaque pointers ("p0"), as in the LLVM of numba 0.68 (LLVM 22, the
# only one tested); with an older LLVM the hint is left out (same results, no prefetch).
_EMIT_PREFETCH = binding.llvm_version_info >= (16,)


@intrinsic
def _prefetch(typingctx, array, row, column):
    """Hint the CPU to load the cache line of ``array[row, column]`` (2-D, no bounds check:
    an address outside the array is harmless, prefetches never fault)."""
    if not isinstance(array, types.Array) or array.ndim != 2:
        return None

    def codegen(context, builder, signature, args):
        if not _EMIT_PREFETCH:
            return context.get_dummy_value()
        array_type = signature.args[0]
        data = context.make_array(array_type)(context, builder, args[0])
        indices = [
            context.cast(builder, value, kind, types.intp)
            for value, kind in zip(args[1:], signature.args[1:], strict=True)
        ]
        pointer = cgutils.get_item_pointer2(
            context,
            builder,
            data.data,
            cgutils.unpack_tuple(builder, data.shape),
            cgutils.unpack_tuple(builder, data.strides),
            array_type.layout,
            indices,
            wraparound=False,
            boundscheck=False,
        )
        i32 = ir.IntType(32)
        prefetch = cgutils.get_or_insert_function(
            builder.module,
            ir.FunctionType(ir.VoidType(), [pointer.type, i32, i32, i32]),
            "llvm.prefetch.p0",
        )
        # read, keep in all cache levels, data cache
        builder.call(prefetch, [pointer, i32(0), i32(3), i32(1)])
        return context.get_dummy_value()

    return types.void(array, row, column), codegen


@njit(cache=True, inline="always")
def _prefetch_row(array, row, start, count):
    # every cache line of array[row, start : start + count]
    step = max(1, 64 // array.itemsize)
    for column in range(start, start + count, step):
        _prefetch(array, row, column)
    _prefetch(array, row, start + count - 1)


# ---------------------------------------------------------------------------- build
@njit(cache=True, parallel=True)
def embed(positions, elevation_scale, keys, weights):
    """Simplex vertices and barycentric weights of every pixel.

    Args:
        positions: ``(M, d)`` float64 features (already divided by the widths).
        elevation_scale: ``(d,)`` float64 embedding factors (those of the PyTorch engine).
        keys: ``(M, d + 1, d)`` int64 output, vertex ``k``'s first ``d`` lattice coordinates.
        weights: ``(M, d + 1)`` float64 output, the barycentric weight of vertex ``k``.
    """
    M, d = positions.shape
    for block in prange((M + _BLOCK - 1) // _BLOCK):
        # scratch once per block of pixels, not per pixel
        scaled = np.empty(d)
        elevated = np.empty(d + 1)
        rem0 = np.empty(d + 1)
        residual = np.empty(d + 1)
        rank = np.empty(d + 1, np.int64)
        rem0_int = np.empty(d + 1, np.int64)
        barycentric = np.empty(d + 2)
        for pixel in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            barycentric[:] = 0.0
            for i in range(d):
                scaled[i] = positions[pixel, i] * elevation_scale[i]
            # elevated[i] = sum_{k >= i} scaled_k - i * scaled_{i-1}
            tail = 0.0
            for i in range(d - 1, -1, -1):
                tail += scaled[i]
                elevated[i] = tail
            elevated[d] = 0.0
            for i in range(1, d + 1):
                elevated[i] -= i * scaled[i - 1]
            total = 0.0
            for i in range(d + 1):
                down = np.floor(elevated[i] / (d + 1)) * (d + 1)
                up = down + (d + 1)
                rem0[i] = up if up - elevated[i] < elevated[i] - down else down
                total += rem0[i]
                residual[i] = elevated[i] - rem0[i]
            coordinate_sum = np.int64(np.round(total / (d + 1)))
            for i in range(d + 1):
                count = 0
                for j in range(d + 1):
                    if residual[j] > residual[i] or (residual[j] == residual[i] and j < i):
                        count += 1
                rank[i] = count
            for i in range(d + 1):
                value = np.int64(np.round(rem0[i]))
                r = rank[i]
                if coordinate_sum > 0 and r >= d + 1 - coordinate_sum:
                    value -= d + 1
                    r -= d + 1
                elif coordinate_sum < 0 and r < -coordinate_sum:
                    value += d + 1
                    r += d + 1
                rem0_int[i] = value
                rank[i] = r + coordinate_sum
            for i in range(d + 1):
                residual[i] = (elevated[i] - rem0_int[i]) / (d + 1)
            for i in range(d + 1):
                barycentric[d - rank[i]] += residual[i]
            for i in range(d + 1):
                barycentric[d - rank[i] + 1] -= residual[i]
            barycentric[0] += 1.0 + barycentric[d + 1]
            for k in range(d + 1):
                weights[pixel, k] = barycentric[k]
                for i in range(d):
                    keys[pixel, k, i] = rem0_int[i] + k - (d + 1) * (rank[i] > d - k)


@njit(cache=True, parallel=True)
def key_bounds(keys):
    """``(low, high)``, each ``(d,)`` int64: the smallest and largest of every coordinate of
    the vertex keys ``(M, d + 1, d)`` (per-block bounds in parallel, then their bounds: one
    pass over the keys instead of NumPy's two serial reductions; the whole build's time with
    it against without: benchmarks/results/lattice_build_and_filtering_vs_d930104.json)."""
    M, points, d = keys.shape
    blocks = (M + _BLOCK - 1) // _BLOCK
    lows = np.empty((blocks, d), np.int64)
    highs = np.empty((blocks, d), np.int64)
    for block in prange(blocks):
        low, high = lows[block], highs[block]
        low[:] = keys[block * _BLOCK, 0]
        high[:] = low
        for pixel in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            for k in range(points):
                key = keys[pixel, k]
                for i in range(d):
                    low[i] = min(low[i], key[i])
                    high[i] = max(high[i], key[i])
    low, high = lows[0].copy(), highs[0].copy()
    for block in range(1, blocks):
        for i in range(d):
            low[i] = min(low[i], lows[block, i])
            high[i] = max(high[i], highs[block, i])
    return low, high


@njit(cache=True)
def _hash(code, mask):
    # splitmix64 finaliser: spreads the mixed-radix codes over the table
    z = np.uint64(code) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return np.int64(z & np.uint64(mask))


@njit(cache=True)
def _find(table_codes, table_vertices, code, mask):
    slot = _hash(code, mask)
    while True:
        vertex = table_vertices[slot]
        if vertex == _EMPTY or table_codes[slot] == code:
            return vertex
        slot = (slot + 1) & mask


def tile_order(images: int, height: int, width: int, tile: int) -> np.ndarray:
    """``(B H W,)`` int64: the pixels image by image, tile by tile (``tile x tile`` tiles in
    row-major order), row-major inside a tile. The lattice numbers its vertices and slices in
    this order, so that the pixels one vertex's splat gathers and the vertices one pixel's
    slice gathers were visited close together (docs/crf.md)."""
    pixels = np.arange(height * width).reshape(height, width)
    tiles = [
        pixels[top : top + tile, left : left + tile].reshape(-1)
        for top in range(0, height, tile)
        for left in range(0, width, tile)
    ]
    within = np.concatenate(tiles)
    return (np.arange(images)[:, None] * (height * width) + within[None, :]).reshape(-1)


@njit(cache=True)
def number_vertices(codes, order, table_codes, table_vertices, vertex_codes):
    """Number the distinct ``codes`` ``(E,)`` (``E = M (d + 1)``, pixel-major) in order of
    first appearance, the pixels visited in ``order`` ``(M,)`` (:func:`tile_order`).

    ``table_codes`` / ``table_vertices`` (capacity a power of two > ``E``, vertices ``-1``) are
    the open-addressing hash table; ``vertex_codes`` ``(E,)`` receives each vertex's code.
    Returns ``(vertex (E,) int32, V)``.
    """
    mask = table_codes.shape[0] - 1
    vertex_of = np.empty(codes.shape[0], np.int32)
    points = codes.shape[0] // order.shape[0]
    count = 0
    for index in range(codes.shape[0]):
        entry = order[index // points] * points + index % points
        code = codes[entry]
        slot = _hash(code, mask)
        while True:
            vertex = table_vertices[slot]
            if vertex == _EMPTY:
                table_codes[slot] = code
                table_vertices[slot] = count
                vertex_codes[count] = code
                vertex = count
                count += 1
                break
            if table_codes[slot] == code:
                break
            slot = (slot + 1) & mask
        vertex_of[entry] = vertex
    return vertex_of, count


@njit(cache=True, parallel=True)
def neighbour_table(vertex_codes, table_codes, table_vertices, deltas, neighbours):
    """``neighbours (V, d + 1, 2)`` int32: the vertex at code ``+ deltas[j]`` and ``- deltas[j]``
    (``-1`` where absent) of every vertex ``(V,)``. Only the forward ones are looked up: ``w``
    is ``v``'s forward neighbour exactly when ``v`` is ``w``'s backward one, so each found
    forward link fills the backward entry of its target (every target has one source)."""
    mask = table_codes.shape[0] - 1
    V = vertex_codes.shape[0]
    for block in prange((V + _BLOCK - 1) // _BLOCK):
        for vertex in range(block * _BLOCK, min(V, (block + 1) * _BLOCK)):
            for j in range(deltas.shape[0]):
                neighbours[vertex, j, 1] = _EMPTY
    for block in prange((V + _BLOCK - 1) // _BLOCK):
        for vertex in range(block * _BLOCK, min(V, (block + 1) * _BLOCK)):
            code = vertex_codes[vertex]
            for j in range(deltas.shape[0]):
                forward = _find(table_codes, table_vertices, code + deltas[j], mask)
                neighbours[vertex, j, 0] = forward
                if forward >= 0:
                    neighbours[forward, j, 1] = vertex


@njit(cache=True)
def splat_lists(vertex_of, num_vertices, points_per_pixel):
    """CSR lists vertex -> entries (``entry = pixel * (d + 1) + k``), entries in pixel order.

    Returns ``(rows (V + 1,) int64, entries (E,) int32)``.
    """
    rows = np.zeros(num_vertices + 1, np.int64)
    for entry in range(vertex_of.shape[0]):
        rows[vertex_of[entry] + 1] += 1
    for vertex in range(num_vertices):
        rows[vertex + 1] += rows[vertex]
    fill = rows[:-1].copy()
    entries = np.empty(vertex_of.shape[0], np.int32)
    for entry in range(vertex_of.shape[0]):
        vertex = vertex_of[entry]
        entries[fill[vertex]] = entry
        fill[vertex] += 1
    return rows, entries


# ---------------------------------------------------------------------------- filter
# Every parallel loop runs over blocks of _BLOCK rows, handed out one at a time
# (crfstereo.runtime.numba_threads sets Numba's chunk size to 1): a thread that the OS
# deschedules on a busy machine holds up one block, not half the work. Inner loops run over
# 1-D row views (``buffer[row]``): LLVM then vectorises them without
# aliasing or negative-index checks: splat 0.37 -> 0.21 and slice 0.37 -> 0.15 CPU-s for
# 114 channels at KITTI size against 2-D indexing, measured in one process, bit-identical.
@njit(cache=True, parallel=True)
def splat(values, start, rows, entries, entry_weights, points_per_pixel, out, copy):
    """``out[v, c] = sum_(pixel, k) w * values[pixel, start + c]`` over vertex ``v``'s list.

    ``values`` ``(M, C)`` pixel-major (float32 or float64, the accumulation type);
    ``entry_weights`` ``(M * (d + 1),)`` of the same dtype; ``out`` ``(V, c)`` of the same dtype
    or bfloat16 / float16 stored as uint16 / int16. ``copy`` ``(V, c)`` (not ``(0, c)``) gets
    the same rows: the symmetrised blur's second order starts from the splat again.
    """
    V, c = out.shape
    E = entries.shape[0]
    twice = copy.shape[0] > 0
    for block in prange((V + _BLOCK - 1) // _BLOCK):
        accumulator = np.empty(c, entry_weights.dtype)
        for vertex in range(block * _BLOCK, min(V, (block + 1) * _BLOCK)):
            accumulator[:] = 0.0
            for index in range(rows[vertex], rows[vertex + 1]):
                # the entries' pixel rows are gathers: ask for a later one now
                later = entries[min(index + _SPLAT_AHEAD, E - 1)]
                _prefetch_row(values, later // points_per_pixel, start, c)
                entry = entries[index]
                weight = entry_weights[entry]
                source = values[entry // points_per_pixel, start : start + c]
                for channel in range(c):
                    accumulator[channel] += weight * source[channel]
            target = out[vertex]
            for channel in range(c):
                _put(target, channel, accumulator[channel])
            if twice:
                copy[vertex] = target


@njit(cache=True, parallel=True)
def chain_lists(neighbours, direction):
    """The lattice's lines along ``direction``: every maximal run ``v_0, v_1 = v_0 + u, ...`` of
    two or more vertices, heads in vertex order. Returns ``(starts (n + 1,) int64, members
    (starts[n],) int32)``; vertices without a neighbour along ``direction`` are in no chain."""
    V = neighbours.shape[0]
    blocks = (V + _BLOCK - 1) // _BLOCK
    heads = np.zeros(blocks + 1, np.int64)
    counts = np.zeros(blocks + 1, np.int64)
    for block in prange(blocks):
        for vertex in range(block * _BLOCK, min(V, (block + 1) * _BLOCK)):
            if neighbours[vertex, direction, 1] < 0 and neighbours[vertex, direction, 0] >= 0:
                heads[block + 1] += 1
                member = vertex
                while member >= 0:
                    counts[block + 1] += 1
                    member = neighbours[member, direction, 0]
    for block in range(blocks):
        heads[block + 1] += heads[block]
        counts[block + 1] += counts[block]
    starts = np.empty(heads[blocks] + 1, np.int64)
    members = np.empty(counts[blocks], np.int32)
    starts[heads[blocks]] = counts[blocks]
    for block in prange(blocks):
        chain, index = heads[block], counts[block]
        for vertex in range(block * _BLOCK, min(V, (block + 1) * _BLOCK)):
            if neighbours[vertex, direction, 1] < 0 and neighbours[vertex, direction, 0] >= 0:
                starts[chain] = index
                chain += 1
                member = vertex
                while member >= 0:
                    members[index] = member
                    index += 1
                    member = neighbours[member, direction, 0]
    return starts, members


@njit(cache=True, parallel=True)
def blur_chains(values, starts, members, half):
    """:func:`blur_step` along one direction, in place, by its chains (:func:`chain_lists`):
    each chain is walked forward keeping the old value of the vertex behind, so every member's
    row is read and written once and the vertices in no chain (their step is the identity) are
    not touched. Bit for bit what :func:`blur_step` writes into a second buffer."""
    chains = starts.shape[0] - 1
    total = members.shape[0]
    c = values.shape[1]
    for block in prange((chains + _BLOCK - 1) // _BLOCK):
        behind = np.full(c, half - half)  # the old row of the vertex behind
        for chain in range(block * _BLOCK, min(chains, (block + 1) * _BLOCK)):
            first, last = starts[chain], starts[chain + 1] - 1
            for index in range(first, last + 1):
                # the members' rows are random gathers: ask for a later one now
                _prefetch_row(values, members[min(index + _CHAIN_AHEAD, total - 1)], 0, c)
                centre = values[members[index]]
                if index == first:
                    ahead = values[members[index + 1]]
                    for channel in range(c):
                        old = _get(centre, channel)
                        behind[channel] = old
                        _put(centre, channel, old + half * _get(ahead, channel))
                elif index < last:
                    ahead = values[members[index + 1]]
                    for channel in range(c):
                        old = _get(centre, channel)
                        value = _get(ahead, channel) + behind[channel]
                        behind[channel] = old
                        _put(centre, channel, old + half * value)
                else:
                    for channel in range(c):
                        _put(centre, channel, _get(centre, channel) + half * behind[channel])


@njit(cache=True, parallel=True)
def blur_step(source, neighbours, direction, half, average, out):
    """One ``[1/2, 1, 1/2]`` step along ``direction``: ``out[v] = source[v] + (source[v + u] +
    source[v - u]) / 2``, missing neighbours contributing 0. ``source``, ``out``: ``(V, c)``;
    ``half`` is 0.5 in the accumulation dtype. With ``average``, the mean of that and what
    ``out[v]`` holds is written instead: the symmetrised blur's last step averages its two
    orders over the first one's result, so that the slice gathers from one buffer, not two.
    (The reference that :func:`blur_chains` is tested against, and that last step.)"""
    V, c = out.shape
    for block in prange((V + _BLOCK - 1) // _BLOCK):
        for vertex in range(block * _BLOCK, min(V, (block + 1) * _BLOCK)):
            # the neighbours' rows are random gathers: ask for those of a later vertex now
            later = min(vertex + _AHEAD, V - 1)
            for side in range(2):
                if neighbours[later, direction, side] >= 0:
                    _prefetch_row(source, neighbours[later, direction, side], 0, c)
            forward = neighbours[vertex, direction, 0]
            backward = neighbours[vertex, direction, 1]
            centre = source[vertex]
            target = out[vertex]
            if average:
                if forward >= 0 and backward >= 0:
                    ahead, behind = source[forward], source[backward]
                    for channel in range(c):
                        value = _get(ahead, channel) + _get(behind, channel)
                        step = _get(centre, channel) + half * value
                        _put(target, channel, half * (step + _get(target, channel)))
                elif forward >= 0 or backward >= 0:
                    side = source[max(forward, backward)]
                    for channel in range(c):
                        step = _get(centre, channel) + half * _get(side, channel)
                        _put(target, channel, half * (step + _get(target, channel)))
                else:
                    for channel in range(c):
                        step = _get(centre, channel) + _get(target, channel)
                        _put(target, channel, half * step)
            elif forward >= 0 and backward >= 0:
                ahead, behind = source[forward], source[backward]
                for channel in range(c):
                    value = _get(ahead, channel) + _get(behind, channel)
                    _put(target, channel, _get(centre, channel) + half * value)
            elif forward >= 0 or backward >= 0:
                side = source[max(forward, backward)]
                for channel in range(c):
                    _put(target, channel, _get(centre, channel) + half * _get(side, channel))
            else:
                target[:] = centre


@njit(cache=True, inline="always")
def _prefetch_slice(blurred, vertex_of, points_per_pixel, pixel):
    # the rows that _slice_pixel will gather for this pixel
    for k in range(points_per_pixel):
        _prefetch_row(blurred, vertex_of[pixel * points_per_pixel + k], 0, blurred.shape[1])


@njit(cache=True, inline="always")
def _slice_pixel(blurred, vertex_of, entry_weights, points_per_pixel, pixel, acc):
    # acc (c,) = sum_k w_k * blurred[v_k] for one pixel
    acc[:] = 0.0
    base = pixel * points_per_pixel
    for k in range(points_per_pixel):
        weight = entry_weights[base + k]
        row = blurred[vertex_of[base + k]]
        for channel in range(acc.shape[0]):
            acc[channel] += weight * _get(row, channel)


@njit(cache=True, parallel=True)
def slice_(blurred, vertex_of, entry_weights, points_per_pixel, order, out, start):
    """``out[pixel, start + c] = sum_k w * blurred[v_k, c]`` (``entry_weights`` already hold the
    slice factor), the pixels visited in ``order`` ``(M,)``."""
    M = out.shape[0]
    c = blurred.shape[1]
    for block in prange((M + _BLOCK - 1) // _BLOCK):
        acc = np.empty(c, entry_weights.dtype)
        for index in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            pixel = order[index]
            _prefetch_slice(blurred, vertex_of, points_per_pixel, order[min(index + _AHEAD, M - 1)])
            _slice_pixel(blurred, vertex_of, entry_weights, points_per_pixel, pixel, acc)
            out[pixel, start : start + c] = acc


@njit(cache=True, parallel=True)
def slice_message(
    blurred,
    vertex_of,
    entry_weights,
    points_per_pixel,
    order,
    out,
    start,
    q,
    self_coefficient,
    label_weight,
    accumulate,
):
    """The mean-field message of one kernel, fused into the slice (the fused mean field's
    forward, and its backward with the adjoint lattice):
    ``out[p, l] (+)= label_weight[l] * (slice[p, l] - self_coefficient[p] * q[p, l])`` for the
    labels ``l = start ... start + c - 1``; ``out``, ``q`` ``(M, D)``; the pixels visited in
    ``order`` ``(M,)``."""
    M = out.shape[0]
    c = blurred.shape[1]
    for block in prange((M + _BLOCK - 1) // _BLOCK):
        acc = np.empty(c, entry_weights.dtype)
        for index in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            pixel = order[index]
            _prefetch_slice(blurred, vertex_of, points_per_pixel, order[min(index + _AHEAD, M - 1)])
            _slice_pixel(blurred, vertex_of, entry_weights, points_per_pixel, pixel, acc)
            target = out[pixel, start : start + c]
            marginal = q[pixel, start : start + c]
            weights = label_weight[start : start + c]
            own = self_coefficient[pixel]
            if accumulate:
                for channel in range(c):
                    target[channel] += weights[channel] * (acc[channel] - own * marginal[channel])
            else:
                for channel in range(c):
                    target[channel] = weights[channel] * (acc[channel] - own * marginal[channel])


@njit(cache=True, parallel=True)
def encode(keys, low, strides, pixels_per_image, image_stride, codes):
    """Mixed-radix int64 code of every vertex key ``(M, d + 1, d)`` -> ``codes (M * (d + 1),)``,
    the image index in the most significant place (images never share vertices)."""
    M, points, d = keys.shape
    for block in prange((M + _BLOCK - 1) // _BLOCK):
        for pixel in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            image = pixel // pixels_per_image
            for k in range(points):
                code = image * image_stride
                for i in range(d):
                    code += (keys[pixel, k, i] - low[i]) * strides[i]
                codes[pixel * points + k] = code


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
        embed(positions, elevation_scale, keys, weights)
        self.barycentric = weights  # (M, d+1) float64, vertex k has remainder k
        # Mixed-radix codes with a margin of d+1 so that neighbours stay in range (as the
        # PyTorch engine); the image index is the most significant digit.
        low, high = key_bounds(keys)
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
