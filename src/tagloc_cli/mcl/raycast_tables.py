"""The beam model's ray caster's tables (:mod:`tagloc_cli.mcl.raycast`): per cell of the map's
free bounding box, in 8 orientations, the *cone skip* for slopes in ``[0, 1/q]`` (q in
``CONE_QS``), built once per map.

The cone obeys ``cone(c) = box(c) | cone(c + (q, 0)) | cone(c + (q, 1))``: one sweep along the
major axis per cone and orientation group (:func:`_cone_major`), over the boxes of
:func:`_box_major` (the major runs of :func:`_run_major`). :func:`_cone_reference` is the first,
int64 form the tests compare the sweep with. :mod:`tagloc_cli.mcl.raycast`'s docstring says how
a ray uses the tables.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import MapError
from tagloc_cli.maps import OccupancyMap

# Seven cones: dropping q = 32 and 128 left every ray's passes unchanged on the recorded
# updates of aces, jarvis and the corridor benchmark (3.702 -> 3.704 ray-passes per ray on aces,
# equal on the other two) and saves 2/9 of the table's bytes and of its cone sweeps.
CONE_QS = (1, 2, 4, 8, 16, 64, 256)
# Fewer cones when the table would be too large (8 orientations x cells x one byte per cone).
# (1, 2, 4, 16, 256): +2 % ray-passes on aces; (1, 4, 16, 64, 256) was +18 %
COARSE_QS = ((1, 2, 4, 16, 256), (1, 4, 16), (1,))
TABLE_BUDGET_BYTES = 128 * 2**20
_CAP = 255  # skips are stored as uint8; a capped skip is still a valid (shorter) skip


def _row_run(nonfree: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Per cell: smallest i >= 1 with ``nonfree[y, x + i]`` (capped); the tests' reference for
    :func:`_run_major`."""
    w = nonfree.shape[1]
    big = w + _CAP + 1
    cols = np.arange(w)
    idx = np.where(nonfree, cols[None, :], big)
    suffix_min = np.minimum.accumulate(idx[:, ::-1], axis=1)[:, ::-1]
    nxt = np.full_like(suffix_min, big)
    nxt[:, :-1] = suffix_min[:, 1:]
    return np.minimum(nxt - cols[None, :], _CAP)


def _cone_reference(nonfree: NDArray[np.bool_], run: NDArray[np.int64], q: int) -> NDArray[np.int64]:
    """Cone skip for slopes in [0, 1/q] towards +x (major) and +y (minor); 0 on non-free cells.

    As first written (int64, column blocks, [minor][major] layout): the reference that the tests
    compare :func:`_cone_major` with."""
    h, w = nonfree.shape
    far = _CAP + q
    s = np.full((h + 1, w + q), far, dtype=np.int64)
    r = np.minimum(run, q + 1)
    r_next_row = np.vstack([r[1:], np.full((1, w), q + 1)])
    box = np.minimum(r, r_next_row)
    box = np.where(box <= q, box, far)
    for x_end in range(w, 0, -q):
        x0 = max(0, x_end - q)
        a = s[:h, x0 + q:x_end + q]
        b = s[1:h + 1, x0 + q:x_end + q]
        s[:h, x0:x_end] = np.minimum(box[:, x0:x_end], np.minimum(a, b) + q)
    out = np.minimum(s[:h, :w], _CAP)
    out[nonfree] = 0
    return out


def _run_major(nonfree_t: NDArray[np.bool_]) -> NDArray[np.int16]:
    """:func:`_row_run` of ``nonfree_t.T``, transposed (major axis first): per cell, the smallest
    ``i >= 1`` with ``nonfree_t[x + i, y]`` (capped).

    By doubling on ``r(x) = x + i``: ``r_k(x)``, the first non-free index in ``(x, x + k]`` (else
    the dtype's maximum), gives ``r_2k(x) = min(r_k(x), r_k(x + k))``; eight steps reach
    ``k = 256 > _CAP``, and ``min(r(x) - x, _CAP)`` is the capped run (a first non-free cell
    further than 256 is capped either way). Each step is one minimum over contiguous memory
    (the rows shifted by k). PERF: a suffix minimum by ``np.minimum.accumulate`` down axis 0
    took 3 ns a cell, this ~0.15 (the corridor map's four runs 4.8 -> ~1.5 ms); int16 where the
    indices fit."""
    nonfree_t = np.ascontiguousarray(nonfree_t)
    w, h = nonfree_t.shape
    dt = _index_dtype(w)
    top = np.iinfo(dt).max
    xs = np.arange(w, dtype=dt)[:, None]
    cur = np.empty((w, h), dtype=dt)
    nxt = np.empty((w, h), dtype=dt)
    # r_1(x) = x + 1 where x + 1 is non-free, else top: (x + 1 - top) * nonfree + top
    np.multiply(nonfree_t[1:], xs[1:] - top, out=cur[:-1])
    cur[:-1] += top
    cur[-1] = top  # the rows past the grid are free
    fc, fn = cur.reshape(-1), nxt.reshape(-1)
    k = 1
    while k <= _CAP:  # to r_256
        m = max(0, w - k) * h  # rows x + k past the grid: r_k(x) stands
        np.minimum(fc[:m], fc[k * h:k * h + m], out=fn[:m])
        fn[m:] = fc[m:]
        fc, fn = fn, fc
        k += k
    r = fc.reshape(w, h)
    r -= xs
    out = np.empty((w, h), dtype=np.int16)
    np.minimum(r, _CAP, out=out, casting="unsafe")
    return out


def _index_dtype(major: int) -> type[np.signedinteger]:
    """int16 while :func:`_run_major`'s values fit it: the indices x < major, and ``top - x``
    (``top`` the dtype's maximum: no non-free cell within reach) must stay >= _CAP to be capped
    right, i.e. ``major - 1 + _CAP <= 32767``. The rule keeps a margin below that (int16 only
    while major < 2**15 - 2 * _CAP - 2 = 32256)."""
    return np.int16 if major + 2 * _CAP + 2 < 2**15 else np.int32


def _box_major(nonfree_t: NDArray[np.bool_], run_t: NDArray[np.int16] | None = None,
               out: NDArray[np.int16] | None = None) -> NDArray[np.int16]:
    """Per cell (major axis first): the smallest ``i >= 1`` with a non-free cell at ``(x + i, y)``
    or ``(x + i, y + 1)`` (capped; the row past the grid counts as free), 0 on non-free cells.
    The first term of every cone ``q`` (computed once for all cones; see :func:`_cone_major`).
    ``run_t``: :func:`_run_major` of ``nonfree_t`` if already known; ``out``: where to write it
    (a view of the caster's stacked boxes), else a new array."""
    if run_t is None:
        run_t = _run_major(nonfree_t)
    box = np.empty_like(run_t) if out is None else out
    np.minimum(run_t[:, :-1], run_t[:, 1:], out=box[:, :-1])
    box[:, -1] = run_t[:, -1]
    # 0 on non-free cells: times free (PERF: a boolean-mask assignment took 0.8 ms a table here,
    # the product 0.05)
    np.multiply(box, np.logical_not(nonfree_t), out=box)
    return box


def _sweep_elements(box_shape: tuple[int, ...], q: int) -> int:
    """The int16 elements :func:`_cone_major` takes of its scratch for a ``box`` of that shape:
    :func:`_cone_flat`'s w + q rows and one cell past them, and one block of q rows."""
    w, kh = box_shape[0], math.prod(box_shape[1:])
    return (w + q) * kh + 1 + q * kh


def _cone_major(box: NDArray[np.int16], q: int, out: NDArray[np.uint8],
                scratch: NDArray[np.int16] | None = None) -> None:
    """Cone skip for slopes in [0, 1/q] (module docstring) in the tables' layout, major axis first:
    ``out[x, y] = _cone_reference(nonfree, run, q)[y, x]`` (``box`` from :func:`_box_major`),
    written as uint8. ``box`` and ``out`` may also be ``(major, k, minor)``: k tables of one shape
    swept together (``out`` may be a strided view). Every table's last minor column must be
    non-free (box 0), as in the caster's crop with its ring of non-free cells
    (:func:`_flat_rows`); a ValueError otherwise.

    The recursion ``cone(c) = box(c) | cone(c + (q, 0)) | cone(c + (q, 1))`` swept from the far
    end in blocks of q major steps, which only depend on the steps >= q further: each block is q
    contiguous rows, so the sweep reads and writes whole cache lines; int16 values. Non-free cells
    get a box of 0 from the start (their cone is 0); that changes no other cell's cone (a non-free
    cell a sub-cone starts at lies in the box of the cell it bounds, which is then <= q already).
    Built where the table stores it: no transposes (building took 1.9x as long with them).

    The whole capped box serves as the cone's first term, not only its part ``<= q`` (which the
    reference takes): a box hit beyond ``q`` steps (minor offset 0 or 1) lies inside the cone too,
    so the sweep's cone is never above it, and a capped box (``_CAP``, no hit) is never below the
    capped cone. Every value then stays ``<= _CAP``, and the grid's far end is ``_CAP`` ("nothing
    within reach"). PERF: no np.where per cone and no clamping pass at the end (the corridor map's
    sweeps 64 -> 29 ms).
    PERF: for small q the sweep is a few thousand numpy calls on short rows, whose per-call cost
    outweighs their data: the four orientations of one major length share each call (the
    corridor map's tables: 0.075 -> 0.045 s).
    ``scratch``: a 1-D int16 array of at least :func:`_sweep_elements` elements, reused by the
    caller across cones. PERF: a fresh sweep buffer per cone is a fresh mapping of a few MB, each
    of its pages faulted in on first write (the corridor map's cold build: ~40 -> ~25 ms sweeping).
    """
    if not _flat_rows(box):
        raise ValueError(f"cone sweep of a box of shape {box.shape}: its last minor column must be "
                         "non-free (box 0), as in the caster's padded crop")
    if q > _CAP:
        # every sub-cone starts more than _CAP steps ahead: the capped cone is the box (<= _CAP)
        np.copyto(out, box, casting="unsafe")
        return
    # k tables as one of k * minor columns (a copy only if box is not contiguous: never in the caster)
    _cone_flat(box.reshape(-1), box.shape[0], math.prod(box.shape[1:]), q, out, scratch)


def _cone_flat(box: NDArray[np.int16], w: int, h: int, q: int, out: NDArray[np.uint8],
               scratch: NDArray[np.int16] | None) -> None:
    """:func:`_cone_major`'s sweep of :func:`_flat_rows` tables (``box``: w rows of h, 1-D; h is
    k tables' minor length), each block one contiguous 1-D span, with no padding column.

    A cell's sub-cones read cells j and j + 1 of the row q ahead; at a row's last cell (a
    table's last minor column, box 0) j + 1 is the next row's first cell, but the cell's cone
    is 0 whatever it reads, as with a padding column. PERF: a numpy call on a row-sliced 2-D
    view runs 3-5x slower than on the same elements as one contiguous span (int16 minimum of
    8 x 1367: 7.0 against 1.3 us here), and the wide cones' blocks are many rows each.
    """
    n = w * h
    n_s = (w + q) * h + 1  # the far end's q rows and one cell past them: _CAP
    if scratch is None or scratch.shape[0] < n_s + q * h:
        scratch = np.empty(n_s + q * h, dtype=np.int16)
    s = scratch[:n_s]
    s[n:] = _CAP
    tmp = scratch[n_s:n_s + q * h]
    step = np.int16(q)
    minimum = np.minimum
    # rows x .. x+q-1 only depend on rows >= x+q: sweep in blocks of q rows
    qh = q * h
    # full blocks from the far end (PERF: no per-block max / buffer slicing), then the near rest
    for a in range(n - qh, -1, -qh):
        minimum(s[a + qh:a + 2 * qh], s[a + qh + 1:a + 2 * qh + 1], out=tmp)
        tmp += step
        minimum(box[a:a + qh], tmp, out=s[a:a + qh])
    rest = n % qh
    if rest:
        t = tmp[:rest]
        minimum(s[qh:qh + rest], s[qh + 1:qh + rest + 1], out=t)
        t += step
        minimum(box[:rest], t, out=s[:rest])
    np.copyto(out, s[:n].reshape(out.shape), casting="unsafe")


def _flat_rows(box: NDArray[np.int16]) -> bool:
    """Whether every table of ``box`` (major, [k,] minor) has its last minor column non-free
    (box 0: the caster's padded crop), so that :func:`_cone_flat` may sweep its rows flat.

    Cell j's sub-cones read j and j + 1 of the row ahead; at a table's last minor column that
    pair straddles two tables (or two rows), but the cell's box is 0, so its cone is 0 whatever it
    reads. :func:`_cone_major` then sweeps k tables as one (major, k * minor) table, each block
    one contiguous 1-D span. PERF: 2-2.5x faster per sweep than the (major, k, minor + 1) form
    with a padding column, which this replaced (the corridor map's four steep orientations,
    q = 1: 6.8 -> 3.1 ms); the corridor map's whole construction 0.052 -> 0.046 s CPU.
    """
    return box.ndim >= 2 and not box[..., -1].any()


@dataclass(frozen=True)
class ConeTables:
    """A map's cone tables and the crop they live in (every array read-only).

    ``table`` is laid out [orientation][cone][major][minor], one byte per cell of the padded crop
    (``hp`` x ``wp`` cells from grid cell (``r0``, ``c0``)): a ray's cone is a fixed offset
    (``cone_offset_of_u[ceil(256 slope)]``) from its orientation's ``offsets[code]``, and one
    major step is ``major_stride[code]`` bytes."""

    r0: int
    c0: int
    hp: int
    wp: int
    nonfree_flat: NDArray[np.bool_]
    cone_qs: tuple[int, ...]
    cone_offset_of_u: NDArray[np.int32]
    table: NDArray[np.uint8]
    offsets: NDArray[np.int64]
    major_stride: NDArray[np.int32]


def build_cone_tables(occ_map: OccupancyMap) -> ConeTables:
    """The cone tables of ``occ_map`` (the budget TABLE_BUDGET_BYTES picks the cones)."""
    free = occ_map.free  # nav2: occ_state == -1 <=> value 0; anything else stops a ray
    # the free cells' bounding box from the rows and columns holding one (PERF: np.nonzero's
    # index arrays, MBs on a large map, were only needed for their extremes)
    in_rows, in_cols = np.flatnonzero(free.any(axis=1)), np.flatnonzero(free.any(axis=0))
    if in_rows.size == 0:
        # no free cell: every ray stops at once
        r0, c0, hp, wp = 0, 0, 3, 3
        nonfree = np.ones((3, 3), dtype=bool)
    else:
        r0, c0 = int(in_rows[0]) - 1, int(in_cols[0]) - 1
        hp = int(in_rows[-1]) - r0 + 2
        wp = int(in_cols[-1]) - c0 + 2
        nonfree = np.ones((hp, wp), dtype=bool)  # with a ring of non-free cells
        np.logical_not(free[r0 + 1:r0 + hp - 1, c0 + 1:c0 + wp - 1],
                       out=nonfree[1:-1, 1:-1])
    nonfree_flat = nonfree.ravel()
    qs: tuple[int, ...] = CONE_QS
    for cand in (CONE_QS, *COARSE_QS):
        qs = cand
        if 8 * hp * wp * len(cand) <= TABLE_BUDGET_BYTES:
            break
    if 8 * hp * wp * len(qs) >= 2**31:
        # the rays' flat indices into the table are int32
        raise MapError(f"map of {occ_map.rows} x {occ_map.cols} cells is too large for the beam "
                       "model's ray caster (its table would exceed 2^31 bytes)")
    # ceil(256 slope) (0..256) -> the narrowest usable cone: the largest q with q <= 1 / slope
    # (u = 0: the widest, len(qs) - 1; q = 1 always qualifies: u <= 256)
    fits = np.array(qs, dtype=np.int64)[None, :] * np.arange(257, dtype=np.int64)[:, None] <= 256
    cone_of_u = len(qs) - 1 - np.argmax(fits[:, ::-1], axis=1)
    # layout: [orientation][cone][major][minor], one byte per cell; a ray's cone is a fixed
    # offset (cone index * plane). Major-first, the tables are built where they are stored,
    # without transposes (the cone sweep runs along the major axis over whole rows).
    plane = hp * wp
    cone_offset_of_u = (cone_of_u * plane).astype(np.int32)
    nc = len(qs)
    table = np.empty(8 * nc * plane, dtype=np.uint8)
    offsets = np.zeros(8, dtype=np.int64)
    major_stride = np.zeros(8, dtype=np.int32)  # flat step of one major unit
    runs: dict[tuple[int, int], NDArray[np.int16]] = {}
    cones = table.reshape(8, nc, plane)
    # One major length at a time (not steep: major x, then steep: major y): the two groups'
    # boxes take turns in one buffer while their cones are swept (the build's peak scratch memory).
    # PERF: the build's buffers are made once, at the larger group's size, and shared: every fresh
    # buffer of a few MB is a fresh mapping, its pages faulted in on first write (about 2 ms per
    # 2 MB here)
    need = max([_sweep_elements((a, 4, b), q) for a, b in ((wp, hp), (hp, wp)) for q in qs if q <= _CAP],
               default=0)  # the larger group's flat sweep
    scratch = np.empty(need, dtype=np.int16)  # the cone sweeps' buffer, shared by every cone
    boxes = np.empty(4 * hp * wp, dtype=np.int16)  # both groups' stacked boxes, in turn
    for steep in (0, 1):
        major, minor = (wp, hp) if steep == 0 else (hp, wp)
        # the boxes of the four orientations of this major length, stacked [major][code][minor]
        box = boxes.reshape(major, 4, minor)
        for code in range(4 * steep, 4 * steep + 4):
            xneg, yneg = (code >> 1) & 1, code & 1
            v = nonfree  # v[minor, major] after the flips and the swap
            if xneg:
                v = v[:, ::-1]
            if yneg:
                v = v[::-1, :]
            if steep:
                v = v.T
            v_t = np.ascontiguousarray(v.T)  # [major, minor]
            # the run along the major axis does not change when the minor axis is flipped
            # (yneg when not steep, xneg when steep): computed for 2 of each group's 4
            minor_flip = xneg if steep else yneg
            key = (steep, yneg if steep else xneg)
            if minor_flip:
                run_t = runs.pop(key)[:, ::-1]
            else:
                run_t = runs[key] = _run_major(v_t)
            _box_major(v_t, run_t, out=box[:, code & 3])
            offsets[code] = code * nc * plane
            major_stride[code] = v_t.shape[1]
        for i, q in enumerate(qs):
            # codes 4 steep .. 4 steep + 3, cone i: a (major, 4, minor) view of the table
            planes = cones[4 * steep:4 * steep + 4, i].reshape(4, major, minor)
            _cone_major(box, q, planes.transpose(1, 0, 2), scratch)
    # shared by every model (and, through a worker's map cache, every case) on this map: a
    # write would change later casts, so it fails instead (the caster's own workspace stays writable)
    for a in (nonfree_flat, cone_offset_of_u, table, offsets, major_stride):
        a.setflags(write=False)
    return ConeTables(r0=r0, c0=c0, hp=hp, wp=wp, nonfree_flat=nonfree_flat, cone_qs=qs,
                      cone_offset_of_u=cone_offset_of_u, table=table, offsets=offsets,
                      major_stride=major_stride)
