"""Building the permutohedral lattice (Numba, CPU): the kernels :class:`NumbaLattice`
(``crfstereo.crf._permutohedral_numba``) builds a lattice with.

- :func:`embed`: per pixel, the enclosing simplex's ``d + 1`` vertex codes and barycentric
  weights (the PyTorch build's arithmetic, in float64, pixel by pixel);
- :func:`encode`: the vertex keys as mixed-radix codes (:func:`key_bounds`: their range,
  from the per-block bounds :func:`embed` writes);
- :func:`number_vertices`: a hash table of the codes, vertices numbered in tile order
  (:func:`tile_order`), so the same input always gives the same lattice;
- :func:`neighbour_table`: for every vertex and each of the ``d + 1`` lattice directions, the
  vertex one step forward and one step back (``-1`` where the lattice has none);
- :func:`splat_lists`: the vertex -> (pixel, weight) lists of the splat (CSR, pixel order).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

_EMPTY = -1
_BLOCK = 1024  # pixels or vertices per parallel task (scratch buffers are per block)
_KEY_MAX = np.int64(2**62)  # above any key coordinate (codes must stay below 2**62 anyway)


# ---------------------------------------------------------------------------- build
@njit(cache=True, parallel=True)
def embed(positions, elevation_scale, keys, weights, lows, highs):
    """Simplex vertices and barycentric weights of every pixel, and the keys' bounds per block.

    Args:
        positions: ``(M, d)`` float64 features (already divided by the widths).
        elevation_scale: ``(d,)`` float64 embedding factors (those of the PyTorch engine).
        keys: ``(M, d + 1, d)`` int64 output, vertex ``k``'s first ``d`` lattice coordinates.
        weights: ``(M, d + 1)`` float64 output, the barycentric weight of vertex ``k``.
        lows, highs: ``(embed_blocks(M), d)`` int64 outputs: the smallest and largest of
            every key coordinate over each block's pixels, reduced by :func:`key_bounds` (no
            second pass over the keys, and no kernel of its own to compile on a first run).
    """
    M, d = positions.shape
    for block in prange((M + _BLOCK - 1) // _BLOCK):
        low, high = lows[block], highs[block]
        for i in range(d):
            low[i] = _KEY_MAX
            high[i] = -_KEY_MAX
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
            # np.rint, not np.round: the same llvm.rint, without compiling np.round's decimals path
            coordinate_sum = np.int64(np.rint(total / (d + 1)))
            for i in range(d + 1):
                count = 0
                for j in range(d + 1):
                    if residual[j] > residual[i] or (residual[j] == residual[i] and j < i):
                        count += 1
                rank[i] = count
            for i in range(d + 1):
                value = np.int64(np.rint(rem0[i]))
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
                    key = rem0_int[i] + k - (d + 1) * (rank[i] > d - k)
                    keys[pixel, k, i] = key
                    low[i] = min(low[i], key)
                    high[i] = max(high[i], key)


def embed_blocks(pixels: int) -> int:
    """The number of :func:`embed`'s blocks of pixels (rows of its ``lows`` and ``highs``)."""
    return (pixels + _BLOCK - 1) // _BLOCK


def key_bounds(lows: np.ndarray, highs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)``, each ``(d,)`` int64: the smallest and largest of every coordinate of
    the vertex keys, from :func:`embed`'s per-block bounds (computed while the keys are
    written: one pass over the keys fewer than a reduction of its own; the whole build's time
    with a parallel reduction against NumPy's two serial ones:
    benchmarks/results/lattice_build_and_filtering_vs_d930104.json)."""
    return lows.min(axis=0), highs.max(axis=0)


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
