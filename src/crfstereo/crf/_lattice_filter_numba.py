"""Filtering on the permutohedral lattice (Numba, CPU): splat, blur and slice over
channels-last ``(V, c)`` value buffers, in float32, bfloat16 or float16 storage.

:func:`splat`, :func:`blur_chains` (:func:`chain_lists`: the lattice's lines along each
direction), :func:`slice_` and :func:`slice_message` are parallel over vertices (splat), chains
(blur, in place) or pixels (slice): no atomics, no allocation. :func:`blur_step` is the
two-buffer blur step, the reference of :func:`blur_chains` and the symmetrised blur's last
(averaging) step. Storage: bfloat16 as ``uint16`` (the top half of a float32, rounded to nearest
even on store), IEEE float16 as ``int16`` (converted by the CPU's own instructions, F16C on x86),
every sum accumulated in float32; reads and writes go through :func:`_get` / :func:`_put`,
which dispatch on the buffer's dtype, so one kernel serves every storage.
"""

from __future__ import annotations

import numpy as np
from llvmlite import binding, ir
from numba import njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic, overload

from crfstereo.crf._lattice_build_numba import _BLOCK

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
                duplicate = copy[vertex]
                for channel in range(c):  # an element loop: no shape-mismatch error path
                    duplicate[channel] = target[channel]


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


def blur_step(source, neighbours, direction, half, average, out):
    """One ``[1/2, 1, 1/2]`` step along ``direction``: ``out[v] = source[v] + (source[v + u] +
    source[v - u]) / 2``, missing neighbours contributing 0. ``source``, ``out``: ``(V, c)``;
    ``half`` is 0.5 in the accumulation dtype. With ``average``, the mean of that and what
    ``out[v]`` holds is written instead: the symmetrised blur's last step averages its two
    orders over the first one's result, so that the slice gathers from one buffer, not two.
    (The reference that :func:`blur_chains` is tested against, and that last step.) Two
    compiled kernels, one per ``average``: the pipelines run only the averaging one, so a first
    run compiles only it."""
    kernel = _blur_step_average if average else _blur_step_plain
    kernel(source, neighbours, direction, half, out)


@njit(cache=True, parallel=True)
def _blur_step_average(source, neighbours, direction, half, out):
    # blur_step with average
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


@njit(cache=True, parallel=True)
def _blur_step_plain(source, neighbours, direction, half, out):
    # blur_step without average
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
            if forward >= 0 and backward >= 0:
                ahead, behind = source[forward], source[backward]
                for channel in range(c):
                    value = _get(ahead, channel) + _get(behind, channel)
                    _put(target, channel, _get(centre, channel) + half * value)
            elif forward >= 0 or backward >= 0:
                side = source[max(forward, backward)]
                for channel in range(c):
                    _put(target, channel, _get(centre, channel) + half * _get(side, channel))
            else:
                for channel in range(c):
                    target[channel] = centre[channel]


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


def slice_(blurred, vertex_of, entry_weights, points_per_pixel, order, out, start):
    """``out[pixel, start + c] = sum_k w * blurred[v_k, c]`` (``entry_weights`` already hold the
    slice factor), the pixels visited in ``order`` ``(M,)``: :func:`slice_message` with no
    label weights (one compiled kernel for both: a first run compiles one fewer)."""
    slice_message(
        blurred, vertex_of, entry_weights, points_per_pixel, order, out, start, out,
        entry_weights, entry_weights[:0], False,
    )  # fmt: skip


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
    ``order`` ``(M,)``. With no label weights (``(0,)``) the plain slice:
    ``out[p, start + c] = slice[p, c]`` (:func:`slice_`; ``q`` and ``self_coefficient`` unread)."""
    M = out.shape[0]
    c = blurred.shape[1]
    message = label_weight.shape[0] > 0
    for block in prange((M + _BLOCK - 1) // _BLOCK):
        acc = np.empty(c, entry_weights.dtype)
        for index in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            pixel = order[index]
            _prefetch_slice(blurred, vertex_of, points_per_pixel, order[min(index + _AHEAD, M - 1)])
            _slice_pixel(blurred, vertex_of, entry_weights, points_per_pixel, pixel, acc)
            target = out[pixel, start : start + c]
            if not message:
                for channel in range(c):
                    target[channel] = acc[channel]
                continue
            marginal = q[pixel, start : start + c]
            weights = label_weight[start : start + c]
            own = self_coefficient[pixel]
            if accumulate:
                for channel in range(c):
                    target[channel] += weights[channel] * (acc[channel] - own * marginal[channel])
            else:
                for channel in range(c):
                    target[channel] = weights[channel] * (acc[channel] - own * marginal[channel])
