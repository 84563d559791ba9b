"""Spatial, temporal and semantic indices of one project, and the catalog of all projects.

:meth:`ProjectIndex.build` turns a :class:`~recorder.model.Summary` (a few numpy tables) into
columnar arrays, one row per datum, rows sorted by uuid (so "order by uuid" is "order by
row"):

* spatial: every datum's extent in the project frame (an image's view pyramid from K, width,
  height and ``max_viewing_distance``; a cloud's bounding box corners), transformed with the
  tf at its stamp (batched per frame, :meth:`server.tf.TfTree.quat_at`). A packed R-tree
  (:class:`server.boxtree.BoxTree`, numpy, bulk loaded by sorting) over the extents'
  axis-aligned boxes gives candidates; the exact tests of ``server.geometry`` decide. The
  tree's boxes carry their stamps (packed in stamp groups, every node with its stamp range),
  so a query with a polygon and intervals searches only the nodes of those times. A
  second tree holds the sensor origins (built on the first sensor-polygon query).
* temporal: the stamps sorted once (numpy); an interval is two binary searches.
* semantic: (category, label) -> sorted row array; instance uuid -> rows.

A query (semantics in ``server.query``) lets one filter generate candidates (the non-spatial
filter with the fewest, unless all have more than ``_SPATIAL_FIRST`` -- an eighth of it when
the R-tree search is pruned by intervals too -- and an R-tree search is possible) and tests
the others on those candidates, vectorized; the exact geometric test runs last, in result
order and only as far as ``max_results`` needs.

Before a query runs, :meth:`Catalog.query_within` can bound its work (:class:`WorkBound`:
rows of vectorized passes, exact tests, results) from the filters' counts and, for an R-tree
search, the tree's node levels (whose hit leaves the search then goes on from), and run it
only when within a limit: the server runs such small queries in place on its event loop.

Data whose tf cannot be resolved at its stamp are listed in :attr:`ProjectIndex.missing_tf`;
images without usable intrinsics and clouds without a finite bounding box are listed in
:attr:`ProjectIndex.no_extent`. Neither ever matches a ``polygon`` filter (data without tf
never match ``sensor_polygon`` either); both match queries without a spatial filter.

Pure: no file I/O, no gRPC.
"""

from __future__ import annotations

import bisect
import heapq
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from recorder import layout
from recorder.model import Label, Summary
from recorder.summary_codec import Coded, row_dtype
from server import geometry
from server.boxtree import FAN, LEAF, BoxTree
from server.errors import NotFound
from server.query import DataKind, LabelFilter, Query
from server.tf import TfTree, quat_to_matrix

KIND_CODE = {DataKind.IMAGE: layout.SUMMARY_KIND_IMAGE,
             DataKind.POINTCLOUD: layout.SUMMARY_KIND_POINTCLOUD}
KIND_OF_CODE = {v: k for k, v in KIND_CODE.items()}
_TF_CHUNK = 16_384  # rows per tf batch: its temporaries fit in reused heap memory
_EXACT_CHUNK = 4096
_LEAF_HITS_KEPT = 64  # tree bounds whose hit leaves await their search (<= 64 KB each)
# query_within: rows charged per project for its planning, records and merge (Python work),
# and the most intervals + label filters it plans at all (each a Python loop of planning)
_PLAN_ROWS = 64
_PLANNED_TERMS = 32
# A non-spatial filter with at most this many candidates generates them; above it an
# R-tree search does (then every other filter is a vectorized test on its candidates).
_SPATIAL_FIRST = 20_000


@dataclass(slots=True)
class DatumRecord:
    """One datum's metadata as the index holds it (extent etc. in the project frame)."""

    uuid: str
    project: str
    kind: DataKind
    stamp_ns: int
    frame_id: str
    labels: list[Label]
    intrinsics_uuid: str
    extent: np.ndarray | None  # (5, 3) pyramid or (8, 3) box corners; None: no tf / no extent
    aabb: np.ndarray | None  # float64[6] min xyz, max xyz of the extent
    sensor_position: np.ndarray | None  # float64[3] sensor origin; None without tf
    has_tf: bool = True


@dataclass(slots=True)
class IndexStats:
    image_count: int
    pointcloud_count: int
    time_range: tuple[int, int] | None
    bbox: np.ndarray | None  # float64[6] over all extents
    categories: dict[str, set[str]]
    missing_tf_count: int
    no_extent_count: int


def _factorize(values: np.ndarray | Sequence[object]) -> tuple[np.ndarray, list[str]]:
    """Integer codes and the sorted distinct values of an array of strings (or bytes)."""
    arr = np.asarray(values)
    if arr.dtype == object:  # a dict pass is much faster than sorting Python strings
        table: dict[object, int] = {}
        codes = np.fromiter((table.setdefault(v, len(table)) for v in arr.tolist()),
                            dtype=np.int64, count=arr.size)
        distinct = [str(k.decode() if isinstance(k, bytes) else k) for k in table]
        order = np.argsort(np.asarray(distinct, dtype=str)) if distinct else np.zeros(0, int)
        remap = np.empty(len(distinct), dtype=np.int64)
        remap[order] = np.arange(len(distinct))
        return (remap[codes] if codes.size else codes), [distinct[i] for i in order]
    uniq, inv = np.unique(arr, return_inverse=True)
    names = [u.decode() if isinstance(u, bytes) else str(u) for u in uniq.tolist()]
    return inv.reshape(-1).astype(np.int64), names


_HEX = np.full(256, 255, dtype=np.uint8)
_HEX[np.frombuffer(b"0123456789abcdef", dtype=np.uint8)] = np.arange(16, dtype=np.uint8)
_DASHES = np.array([8, 13, 18, 23])
_DIGITS = np.array([i for i in range(36) if i not in (8, 13, 18, 23)])
_KEY_CHUNK = 32_768


def _uuid_key(
    uuids: np.ndarray | Sequence[np.ndarray],
) -> tuple[np.ndarray, np.ndarray] | None:
    """(high, low) uint64 words of canonical lowercase uuid strings (S36), ordered like the
    strings; None when any entry is not canonical (then the strings themselves are used).
    ``uuids`` may be several arrays (table columns): the keys of their concatenation.

    Works in blocks of rows, so its temporaries are small reused memory rather than fresh
    pages (first-touching ~100 MB of temporaries per million uuids cost more than the
    arithmetic)."""
    parts = [uuids] if isinstance(uuids, np.ndarray) else list(uuids)
    cols = [np.asarray(p, dtype=layout.UUID_DTYPE).reshape(-1) for p in parts]  # views
    n = sum(c.shape[0] for c in cols)
    hi, lo = np.empty(n, dtype=np.uint64), np.empty(n, dtype=np.uint64)
    at = 0
    for u in cols:
        for start in range(0, u.shape[0], _KEY_CHUNK):
            blk = np.ascontiguousarray(u[start:start + _KEY_CHUNK]).view(np.uint8)
            blk = blk.reshape(-1, 36)
            if not bool(np.all(blk[:, _DASHES] == ord("-"))):
                return None
            nib = _HEX[blk[:, _DIGITS]]
            if int(nib.max()) == 255:
                return None
            byte = (nib[:, 0::2] << 4) | nib[:, 1::2]  # (rows, 16) big-endian bytes
            words = np.ascontiguousarray(byte).view(">u8")  # (rows, 2)
            hi[at:at + blk.shape[0]] = words[:, 0]
            lo[at:at + blk.shape[0]] = words[:, 1]
            at += blk.shape[0]
    return hi, lo


# the two lowercase hex digits of every byte value, as one uint16 each (bytes in order)
_HEXPAIRS = np.frombuffer(b"".join(b"%02x" % i for i in range(256)), dtype=np.uint16)


def _uuid_strings(hi: np.ndarray, lo: np.ndarray) -> np.ndarray:
    """Canonical lowercase uuid strings (S36) of (high, low) uint64 words (``_uuid_key``'s
    inverse)."""
    m = hi.shape[0]
    words = np.empty((m, 2), dtype=">u8")
    words[:, 0], words[:, 1] = hi, lo
    digits = _HEXPAIRS.take(words.view(np.uint8).reshape(m, 16)).view(np.uint8)  # (m, 32)
    out = np.empty((m, 36), dtype=np.uint8)
    out[:, _DASHES] = ord("-")
    for d0, d1, at in ((0, 8, 0), (8, 12, 9), (12, 16, 14), (16, 20, 19), (20, 32, 24)):
        out[:, at:at + d1 - d0] = digits[:, d0:d1]  # the 8-4-4-4-12 digit groups
    return out.view(layout.UUID_DTYPE).reshape(m)


def _first_sorted(
    uuids: np.ndarray | Sequence[np.ndarray],
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    """Positions of the first occurrence of each distinct uuid, in uuid order (as
    ``np.unique(..., return_index=True)``), and the sorted rows' integer keys when the high
    words alone are distinct (then a searchsorted on them finds a uuid). ``uuids`` may be
    several arrays: positions are then in their concatenation (made only when the strings
    are not canonical)."""
    key = _uuid_key(uuids)
    if key is not None:
        hi, lo = key
        order = np.argsort(hi)
        hs = hi[order]
        if bool(np.all(hs[1:] != hs[:-1])):  # no ties: the order is the uuid order
            return order, (hs, lo[order])
        del hs
        order = np.lexsort((lo, hi))  # stable: first occurrences lead each run
        hs, ls = hi[order], lo[order]
        first = np.r_[True, (hs[1:] != hs[:-1]) | (ls[1:] != ls[:-1])]
        return order[first], None
    whole = uuids if isinstance(uuids, np.ndarray) else np.concatenate(
        [np.asarray(u, dtype=layout.UUID_DTYPE).reshape(-1) for u in uuids])
    _, first_idx = np.unique(whole, return_index=True)
    return first_idx, None


def _gather_rows(cols: Sequence[np.ndarray], order: np.ndarray) -> np.ndarray:
    """``np.concatenate(cols)[order]`` without the concatenation (in blocks of rows)."""
    out = np.empty(order.shape[0], dtype=cols[0].dtype)
    bounds = np.cumsum([0] + [c.shape[0] for c in cols])
    for start in range(0, order.shape[0], _KEY_CHUNK):
        o = order[start:start + _KEY_CHUNK]
        dst = out[start:start + _KEY_CHUNK]
        part = np.searchsorted(bounds, o, side="right") - 1
        for k, c in enumerate(cols):
            sel = part == k
            dst[sel] = c[o[sel] - bounds[k]]
    return out


_TABLE_FIELDS = {layout.SUMMARY_IMAGES: "images", layout.SUMMARY_POINTCLOUDS: "pointclouds",
                 layout.SUMMARY_INTRINSICS: "intrinsics", layout.SUMMARY_LABELS: "labels"}


def _release(summary: Summary, tables: Sequence[str]) -> None:
    """Replace ``tables`` of ``summary`` by empty ones of the same dtype and drop their
    codes (which are views of them), so their memory can go."""
    for name in tables:
        attr = _TABLE_FIELDS[name]
        setattr(summary, attr, np.zeros(0, dtype=getattr(summary, attr).dtype))
        for key in [k for k in summary.coded if k.startswith(name + ".")]:
            del summary.coded[key]


def _column(summary: Summary, table_name: str, table: np.ndarray, col: str,
            rows: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Codes and sorted distinct values of string column ``col`` of ``table`` at ``rows``:
    from the codes the reader returned (dictionary-coded summary) when present, else by
    factorizing the strings."""
    if rows.size == 0:
        return np.zeros(0, dtype=np.int64), []
    coded = summary.coded.get(f"{table_name}.{col}")
    if isinstance(coded, Coded) and coded.codes.shape[0] == len(table):
        return Coded(coded.codes[rows], coded.strings).factorized()
    values = np.asarray(table[col])
    if values.dtype.kind in "ui":
        raise ValueError(f"summary column {table_name}.{col} holds codes without their strings")
    return _factorize(values.astype(object)[rows])


def _apply(r: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """``r[n] @ pts[n, p] + t[n]`` for (n, 3, 3), (n, 3), (n, p, 3) arrays (written out:
    about twice as fast as einsum for these tiny matrices)."""
    out = np.empty(pts.shape)
    x, y, z = pts[..., 0], pts[..., 1], pts[..., 2]
    for i in range(3):
        out[..., i] = (r[:, i, 0, None] * x + r[:, i, 1, None] * y + r[:, i, 2, None] * z
                       + t[:, i, None])
    return out


def _points_bounds(world: np.ndarray) -> np.ndarray:
    """(n, 6) min xyz, max xyz of points (n, p, 3) (element-wise, no short-axis reduce)."""
    out = np.empty((world.shape[0], 6))
    for i in range(3):
        lo = hi = world[:, 0, i]
        for k in range(1, world.shape[1]):
            lo, hi = np.minimum(lo, world[:, k, i]), np.maximum(hi, world[:, k, i])
        out[:, i], out[:, 3 + i] = lo, hi
    return out


def _box_bounds(r: np.ndarray, t: np.ndarray, bb: np.ndarray) -> np.ndarray:
    """(n, 6) min xyz, max xyz of the 8 corners of boxes ``bb`` (n, 6) transformed by
    ``r``, ``t``, exactly as the min/max of :func:`_apply` on the corners but without them.

    Each world coordinate is ``((r0 x + r1 y) + r2 z) + t`` with x, y, z chosen from the box's
    bounds; rounded products and sums are monotonic in each operand, so the minimum over
    the corners is the same expression of the smaller product of each term (and likewise
    the maximum). A row whose result is not finite (overflow) takes the corners' way.
    """
    out = np.empty((bb.shape[0], 6))
    for i in range(3):
        lo = hi = None
        for k in range(3):
            a = r[:, i, k] * bb[:, k]
            b = r[:, i, k] * bb[:, 3 + k]
            mn, mx = np.minimum(a, b), np.maximum(a, b)
            lo = mn if lo is None else lo + mn
            hi = mx if hi is None else hi + mx
        assert lo is not None and hi is not None
        out[:, i] = lo + t[:, i]
        out[:, 3 + i] = hi + t[:, i]
    if not np.isfinite(out).all():
        bad = np.flatnonzero(~np.all(np.isfinite(out), axis=1))
        out[bad] = _points_bounds(_apply(r[bad], t[bad], geometry.boxes_corners(bb[bad])))
    return out


def _member(cands: np.ndarray, sorted_rows: np.ndarray) -> np.ndarray:
    """Mask of ``cands`` found in the sorted array ``sorted_rows``."""
    if sorted_rows.size == 0 or cands.size == 0:
        return np.zeros(cands.shape[0], dtype=bool)
    pos = np.searchsorted(sorted_rows, cands)
    pos[pos >= sorted_rows.size] = 0
    return np.asarray(sorted_rows[pos] == cands)


def _union(arrays: Sequence[np.ndarray]) -> np.ndarray:
    """Sorted distinct values of sorted arrays (a stable sort merges their runs: cheaper than
    ``np.unique``'s hashing and full sort)."""
    if len(arrays) == 1:
        return np.asarray(arrays[0], dtype=np.int64)
    c = np.concatenate(arrays).astype(np.int64, copy=False)
    if c.size < 2:
        return c
    c.sort(kind="stable")
    keep = np.empty(c.size, dtype=bool)
    keep[0] = True
    np.not_equal(c[1:], c[:-1], out=keep[1:])
    return c[keep]


def _tree_ids(tree: BoxTree, bounds: Sequence[float],
              spans: Sequence[tuple[int, int]] | None = None) -> np.ndarray:
    return tree.search(np.asarray(bounds[:3], dtype=np.float64),
                       np.asarray(bounds[3:], dtype=np.float64), spans)


@dataclass(frozen=True, slots=True)
class WorkBound:
    """Upper bounds of the work of a query, known before it runs (:meth:`Catalog.query_within`):
    ``rows``: rows touched by vectorized passes (planning lookups, the candidates'
    generation and tests); ``exact``: candidates of the exact geometric tests; ``results``:
    records made. Each bound holds whatever the data; the real work is often far less."""

    rows: int
    exact: int
    results: int

    def __add__(self, other: WorkBound) -> WorkBound:
        return WorkBound(self.rows + other.rows, self.exact + other.exact,
                         self.results + other.results)

    def within(self, limit: WorkBound) -> bool:
        return (self.rows <= limit.rows and self.exact <= limit.exact
                and self.results <= limit.results)


NO_WORK = WorkBound(0, 0, 0)


@dataclass(slots=True)
class _Filter:
    estimate: int  # the rows it passes at most (exact for most); -1: unknown (a tree search)
    produce: Callable[[], np.ndarray]
    test: Callable[[np.ndarray], np.ndarray]
    cost: int = 1  # order of the tests: cheap first
    narrow: bool = False  # a spatial search that the stamp intervals prune as well
    # estimate -1: bound(limit) is (nodes tested, at most how many candidates produce()
    # yields), from the tree's node levels (the leaf level only when it has at most
    # ``limit`` nodes to test)
    bound: Callable[[int], tuple[int, int]] | None = None
    scans: bool = False  # produce() reads a whole column (not only the rows it yields)
    passes: int = 1  # vectorized passes of test() per row: one per interval / label filter


@dataclass(slots=True)
class _Plan:
    """The filters of a query on one project and the one generating its candidates."""

    q: Query
    filters: list[_Filter]
    gen: _Filter | None  # None: no filter, every row is a candidate
    planning_rows: int  # rows the planning lookups touched (bounded before they ran)


def _set_filter(rows: np.ndarray) -> _Filter:
    def produce() -> np.ndarray:
        return rows

    def test(c: np.ndarray) -> np.ndarray:
        return _member(c, rows)

    return _Filter(int(rows.size), produce, test)


class ProjectIndex:
    """All indices of one project; build with :meth:`build`."""

    def __init__(self) -> None:  # use build()
        self.project = ""
        self.project_frame = ""
        self.tf = TfTree([], "")
        self.n = 0
        # uuid strings by row; None while the integer keys stand for them (see ``uuids``)
        self._uuids: np.ndarray | None = np.zeros(0, dtype=layout.UUID_DTYPE)
        self._ukey: tuple[np.ndarray, np.ndarray] | None = None  # uint64 words of uuids
        self.kind = np.zeros(0, dtype=np.uint8)
        self.stamp = np.zeros(0, dtype=np.int64)
        self.frame_code = np.zeros(0, dtype=np.int64)
        self.frame_names: list[str] = []
        self.intr_code = np.zeros(0, dtype=np.int64)
        self.intr_names: list[str] = []
        self.kidx = np.zeros(0, dtype=np.int64)  # position among the rows of its kind
        self._local_pyr = np.zeros((0, 5, 3))  # the distinct local view pyramids
        self._pyr_id = np.zeros(0, dtype=np.int64)  # image position -> _local_pyr row
        self._bb = np.zeros((0, 6), dtype=np.float32)  # cloud position -> local bounding box
        self._quat = np.zeros((0, 4))
        self._quat_pos = np.zeros(0, dtype=np.int64)
        self._pyramids_all: np.ndarray | None = None
        self._boxes_all: np.ndarray | None = None
        self.has_tf = np.zeros(0, dtype=bool)
        self.has_extent = np.zeros(0, dtype=bool)
        self.aabb = np.zeros((0, 6))
        self.sensor = np.zeros((0, 3))
        self._t_order = np.zeros(0, dtype=np.int64)
        self._t_sorted = np.zeros(0, dtype=np.int64)
        self._label_rows: dict[tuple[str, str], np.ndarray] = {}
        self._name_cats: dict[str, set[str]] = {}
        self._cat_labels: dict[str, set[str]] = {}  # category -> names, kept by add_labels
        self._fixed_stats: IndexStats | None = None  # all but categories; data never change
        self._inst_sorted = np.zeros(0, dtype=np.int64)  # instance codes of labels, sorted
        self._inst_names: list[str] = []  # sorted distinct instance uuids ("" left out)
        self._inst_rows = np.zeros(0, dtype=np.int64)
        self._inst_extra: dict[str, set[int]] = {}
        self._lab_off = np.zeros(1, dtype=np.int64)
        self._lab_cat = np.zeros(0, dtype=np.int64)
        self._lab_name = np.zeros(0, dtype=np.int64)
        self._lab_inst = np.zeros(0, dtype=np.int64)  # code into _inst_names; -1: none
        self._lab_conf = np.zeros(0, dtype=np.float32)
        self._cat_names: list[str] = []
        self._name_names: list[str] = []
        self._extra_labels: dict[int, list[Label]] = {}
        self._rt = BoxTree(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
        self._rt_sensor: BoxTree | None = None
        self._kind_counts: dict[int, int] | None = None  # rows per kind code (never change)
        # hit leaves of tree bounds awaiting their search (see _box_filter), oldest first
        self._leaf_hits: dict[tuple[object, ...], np.ndarray] = {}

    # ------------------------------------------------------------ build
    @classmethod
    def build(cls, summary: Summary, project_frame: str | None = None, *,
              release_tables: bool = False) -> ProjectIndex:
        """Index one project's summary tables (pure, vectorized).

        ``release_tables``: each table of ``summary`` is replaced by an empty one (and its
        codes dropped) once the build has taken what it needs from it, so a caller that
        holds ``summary`` only to build does not keep ~150 MB per 1e6 data alive through
        the rest of the build (the loader; counts must be taken before)."""
        self = cls()
        self.project = summary.info.uuid
        self.project_frame = layout.normalize_frame(project_frame or summary.info.frame_id)
        self.tf = TfTree(summary.transforms, self.project_frame)
        img, pc = summary.images, summary.pointclouds
        ni, npc = len(img), len(pc)
        # the two uuid columns (views of the tables) as if concatenated, never copied whole
        cols = [np.asarray(img[layout.COL_UUID], dtype=layout.UUID_DTYPE),
                np.asarray(pc[layout.COL_UUID], dtype=layout.UUID_DTYPE)]
        order, self._ukey = _first_sorted(cols)  # sorted by uuid, duplicates dropped
        self.n = n = order.size
        # canonical uuids are their keys: the strings are made for the rows asked for only
        self._uuids = _gather_rows(cols, order) if self._ukey is None else None
        is_img = order < ni
        self.kind = np.full(n, layout.SUMMARY_KIND_POINTCLOUD, dtype=np.uint8)
        self.kind[is_img] = layout.SUMMARY_KIND_IMAGE
        self._kind_counts = {layout.SUMMARY_KIND_IMAGE: int(np.count_nonzero(is_img)),
                             layout.SUMMARY_KIND_POINTCLOUD: int(n - np.count_nonzero(is_img))}
        img_src = order[is_img]
        pc_src = order[~is_img]
        pc_src -= ni
        del order
        rd = row_dtype(n)  # row numbers and codes: int32 below 2**31 rows (half the memory)
        self.kidx = np.zeros(n, dtype=rd)
        self.kidx[is_img] = np.arange(img_src.size)
        self.kidx[~is_img] = np.arange(pc_src.size)
        stamps = np.zeros(n, dtype=np.int64)
        if ni:
            stamps[is_img] = layout.summary_stamps_ns(img)[img_src]
        if npc:
            stamps[~is_img] = layout.summary_stamps_ns(pc)[pc_src]
        self.stamp = stamps
        icodes, inames = _column(summary, layout.SUMMARY_IMAGES, img, layout.COL_FRAME_ID,
                                 img_src)
        pcodes, pnames = _column(summary, layout.SUMMARY_POINTCLOUDS, pc, layout.COL_FRAME_ID,
                                 pc_src)
        names = sorted(set(inames) | set(pnames))
        codes = np.zeros(n, dtype=rd)
        if names:
            table = np.asarray(names, dtype=str)
            if inames:
                codes[is_img] = np.searchsorted(table, np.asarray(inames, dtype=str))[icodes]
            if pnames:
                codes[~is_img] = np.searchsorted(table, np.asarray(pnames, dtype=str))[pcodes]
        norm = [layout.normalize_frame(f) for f in names]
        ncodes, self.frame_names = _factorize(norm)
        self.frame_code = ncodes.astype(rd)[codes] if n else np.zeros(0, dtype=np.int64)
        del codes
        # ties in any order: users sort rows again
        self._t_order = np.argsort(self.stamp).astype(rd, copy=False)
        self._t_sorted = self.stamp[self._t_order]
        self._build_extents(summary, is_img, img_src, pc_src)
        del img, pc, cols  # views of the tables
        if release_tables:
            _release(summary, (layout.SUMMARY_IMAGES, layout.SUMMARY_POINTCLOUDS,
                               layout.SUMMARY_INTRINSICS))
        self._build_labels(summary)
        if release_tables:
            _release(summary, (layout.SUMMARY_LABELS,))
        # rows without an extent have NaN boxes, which the tree leaves out
        # with the stamps: a query with intervals searches only the nodes of those times
        self._rt = BoxTree.from_boxes(self.aabb, stamps=self.stamp)
        self._rt_sensor = None  # built on the first sensor-polygon query (rarely needed)
        return self

    def _sensor_tree(self) -> BoxTree:
        if self._rt_sensor is None:
            tf_rows = np.flatnonzero(self.has_tf)
            self._rt_sensor = BoxTree(tf_rows, self.sensor[tf_rows], self.sensor[tf_rows])
        return self._rt_sensor

    def _build_extents(self, summary: Summary, is_img: np.ndarray, img_src: np.ndarray,
                       pc_src: np.ndarray) -> None:
        n = self.n
        rd = row_dtype(n)
        pc = summary.pointclouds
        # --- local (sensor frame) extents (a method of their own: its temporaries go first)
        local_pyr, pyr_id, img_ok = self._image_pyramids(summary, is_img, img_src)
        npc = pc_src.size
        # kept as stored (float32: exact, half the memory of float64); made float64 where used
        bb = (np.asarray(pc[layout.COL_BOUNDINGBOX]).reshape(-1, 6)[pc_src] if npc
              else np.zeros((0, 6), dtype=np.float32))
        pc_ok = np.all(np.isfinite(bb), axis=1) & np.all(bb[:, :3] <= bb[:, 3:], axis=1)
        # the local extents stay; world extents are made from them on demand (_world)
        self._local_pyr, self._pyr_id, self._bb = local_pyr, pyr_id, bb
        self._pyramids_all = self._boxes_all = None
        # --- transform per frame, in chunks small enough that the temporaries are reused
        # memory; only each datum's axis-aligned box and sensor origin are kept
        self.has_tf = np.zeros(n, dtype=bool)
        self.sensor = np.empty((n, 3))  # the translation of the datum's tf
        self._quat = np.empty((n, 4))  # its rotation, at _quat_pos[row]
        self._quat_pos = np.empty(n, dtype=rd)
        self.aabb = np.empty((n, 6))
        usable = np.zeros(n, dtype=bool)  # a local extent exists (intrinsics / bbox)
        usable[is_img] = img_ok[self.kidx[is_img]]
        usable[~is_img] = pc_ok[self.kidx[~is_img]]
        # rows by frame, each frame's by stamp: the tf lookups then walk the samples in order
        by_frame = self._t_order[np.argsort(self.frame_code[self._t_order], kind="stable")]
        bounds = np.searchsorted(self.frame_code[by_frame], np.arange(len(self.frame_names) + 1))
        for code, frame in enumerate(self.frame_names):
            rows_f = by_frame[bounds[code]:bounds[code + 1]]
            for start in range(0, rows_f.size, _TF_CHUNK):
                rows = rows_f[start:start + _TF_CHUNK]
                q, t, ok = self.tf.quat_at(frame, self.stamp[rows])
                m = rows.size
                r = np.broadcast_to(quat_to_matrix(q), (m, 3, 3))
                t = np.broadcast_to(t, (m, 3))
                self.has_tf[rows] = ok
                self.sensor[rows] = t
                base = int(bounds[code]) + start  # rotations in this walk's order (no scatter)
                self._quat[base:base + m] = q
                self._quat_pos[rows] = np.arange(base, base + m)
                krow = self.kidx[rows]
                ri = is_img[rows]
                good = ok & usable[rows]
                for want_img in (True, False):
                    sel = good & (ri if want_img else ~ri)
                    if sel.all():  # the usual case: one kind per frame, all with tf
                        rw, rr, tt, kr = rows, r, t, krow
                    else:
                        idx = np.flatnonzero(sel)
                        if idx.size == 0:
                            continue
                        rw, rr, tt, kr = rows[idx], r[idx], t[idx], krow[idx]
                    self.aabb[rw] = (_points_bounds(_apply(rr, tt, local_pyr[pyr_id[kr]]))
                                     if want_img else
                                     _box_bounds(rr, tt, bb[kr].astype(np.float64)))
        self.has_extent = self.has_tf & usable
        self.sensor[~self.has_tf] = np.nan
        self.aabb[~self.has_extent] = np.nan

    def _image_pyramids(self, summary: Summary, is_img: np.ndarray, img_src: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The distinct local view pyramids of the images, each image's one (by image
        position; -1: none) and whether it is usable; sets ``intr_code``/``intr_names``."""
        n = self.n
        img, intr = summary.images, summary.intrinsics
        ni = img_src.size
        # images share a few local pyramids: pyr_id (per image) indexes local_pyr
        local_pyr = np.zeros((0, 5, 3))
        rd = row_dtype(n)
        pyr_id = np.full(ni, -1, dtype=rd)
        img_ok = np.zeros(ni, dtype=bool)
        self.intr_code = np.full(n, -1, dtype=rd)
        self.intr_names = []
        if ni:
            iu = np.asarray(np.asarray(img[layout.COL_INTRINSICS_UUID])[img_src],
                            dtype=layout.UUID_DTYPE)  # gather first: one copy
            if len(intr):
                tu = np.asarray(intr[layout.COL_UUID], dtype=layout.UUID_DTYPE)
                self.intr_names = [u.decode() for u in tu.tolist()]
                tord = np.argsort(tu)
                pos = np.searchsorted(tu[tord], iu)
                pos = np.clip(pos, 0, len(tu) - 1)
                found = tu[tord][pos] == iu
                irow = tord[pos]
                # an image referring to intrinsics the file does not hold gets no reference
                self.intr_code[is_img] = np.where(found, irow, -1)
                w = np.asarray(img[layout.COL_WIDTH], dtype=np.float64)[img_src]
                h = np.asarray(img[layout.COL_HEIGHT], dtype=np.float64)[img_src]
                w = np.where(w > 0, w, np.asarray(intr[layout.COL_WIDTH], np.float64)[irow])
                h = np.where(h > 0, h, np.asarray(intr[layout.COL_HEIGHT], np.float64)[irow])
                # K and the distance are per intrinsics row: test those once, not per image
                kk = np.asarray(intr[layout.COL_INTRINSIC_MATRIX], np.float64).reshape(-1, 9)
                dist_i = np.asarray(intr[layout.COL_MAX_VIEWING_DISTANCE], dtype=np.float64)
                dist_i = np.where(np.isfinite(dist_i) & (dist_i > 0), dist_i,
                                  layout.DEFAULT_MAX_VIEWING_DISTANCE)
                k_ok = np.all(np.isfinite(kk), axis=1) & (kk[:, 0] != 0) & (kk[:, 4] != 0)
                with np.errstate(all="ignore"):
                    k_ok &= np.abs(np.linalg.det(kk.reshape(-1, 3, 3))) > 0
                good = found & (w > 0) & (h > 0) & k_ok[irow]
                sel = np.flatnonzero(good)
                if sel.size:
                    # one pyramid per distinct (intrinsics, width, height); dist follows irow
                    iw, ih = w[sel].astype(np.int64), h[sel].astype(np.int64)
                    if iw.max() < (1 << 21) and ih.max() < (1 << 21) and len(intr) < (1 << 21):
                        key = (irow[sel] << 42) | (iw << 21) | ih
                        _, first, inv = np.unique(key, return_index=True, return_inverse=True)
                    else:
                        _, first, inv = np.unique(np.column_stack([irow[sel], iw, ih]), axis=0,
                                                  return_index=True, return_inverse=True)
                    u = sel[first]
                    local_pyr = geometry.view_pyramids(kk[irow[u]], w[u], h[u], dist_i[irow[u]])
                    pyr_id[sel] = inv.reshape(-1)
                    img_ok[sel] = np.all(np.isfinite(local_pyr), axis=(1, 2))[pyr_id[sel]]
        return local_pyr, pyr_id, img_ok

    def _world(self, rows: np.ndarray) -> np.ndarray:
        """World extents of ``rows`` (all images or all clouds, all with an extent): (m, 5, 3)
        pyramids or (m, 8, 3) box corners, from the same rotation, translation and local
        extent (and so the same values) the build's boxes came from."""
        rows = np.asarray(rows, dtype=np.int64)
        img = bool(rows.size) and int(self.kind[rows[0]]) == layout.SUMMARY_KIND_IMAGE
        if rows.size == 0:
            return np.empty((0, 5 if img else 8, 3))
        k = self.kidx[rows]
        local = self._local_pyr[self._pyr_id[k]] if img else geometry.boxes_corners(
            self._bb[k].astype(np.float64))
        r = quat_to_matrix(self._quat[self._quat_pos[rows]])
        return _apply(r, self.sensor[rows], local)

    def _all_world(self, code: int) -> np.ndarray:
        """World extents of every datum of one kind by its position ``kidx`` (NaN where
        there is none), made once on first use."""
        rows = np.flatnonzero(self.kind == code)
        out = np.full((rows.size, 5 if code == layout.SUMMARY_KIND_IMAGE else 8, 3), np.nan)
        ext = rows[self.has_extent[rows]]
        out[self.kidx[ext]] = self._world(ext)
        return out

    @property
    def pyramids(self) -> np.ndarray:
        """(images, 5, 3) world view pyramids by image position (NaN: no extent); made on
        first use (the queries make only the ones they test)."""
        if self._pyramids_all is None:
            self._pyramids_all = self._all_world(layout.SUMMARY_KIND_IMAGE)
        return self._pyramids_all

    @property
    def boxes(self) -> np.ndarray:
        """(clouds, 8, 3) world box corners by cloud position (NaN: no extent), made on
        first use."""
        if self._boxes_all is None:
            self._boxes_all = self._all_world(layout.SUMMARY_KIND_POINTCLOUD)
        return self._boxes_all

    def _build_labels(self, summary: Summary) -> None:
        labels = summary.labels
        if len(labels) == 0 or self.n == 0:
            self._lab_off = np.zeros(self.n + 1, dtype=np.int64)
            return
        du = np.asarray(labels[layout.COL_DATA_UUID], dtype=layout.UUID_DTYPE)
        dkey = _uuid_key(du) if self._ukey is not None else None
        if self._ukey is not None and dkey is not None:  # integer keys: much faster
            # labels in key order (stable: a datum's labels keep their order), so the
            # search walks the data keys once and the rows come out sorted
            dhi, dlo = dkey
            del dkey
            lord = np.argsort(dhi, kind="stable")
            hs = dhi[lord]
            del dhi  # temporaries go as soon as they are used: less memory touched
            pos, m = self._rows_of_keys(hs, dlo[lord])
            del hs, dlo
            hit = np.flatnonzero(m)
            del m
            rows, keep = pos[hit], lord[hit]  # the data's high words are distinct
            del pos, lord, hit
        else:
            pos = np.clip(np.searchsorted(self.uuids, du), 0, self.n - 1)
            keep = np.flatnonzero(self.uuids[pos] == du)
            rows = pos[keep]
            order = np.argsort(rows, kind="stable")
            rows, keep = rows[order], keep[order]
        table = layout.SUMMARY_LABELS
        cat_codes, self._cat_names = _column(summary, table, labels, layout.COL_CATEGORY, keep)
        name_codes, self._name_names = _column(summary, table, labels, layout.COL_LABEL, keep)
        self._lab_cat, self._lab_name = cat_codes, name_codes
        inst_codes, inst_names = _column(summary, table, labels, layout.COL_INSTANCE_UUID, keep)
        if inst_names and inst_names[0] == "":  # "" sorts first: no instance
            inst_codes -= 1  # a fresh array of _column
            inst_names = inst_names[1:]
        self._lab_inst, self._inst_names = inst_codes, inst_names
        self._lab_conf = np.asarray(labels[layout.COL_CONFIDENCE], dtype=np.float32)[keep]
        self._lab_off = np.searchsorted(rows, np.arange(self.n + 1)).astype(np.int64,
                                                                          copy=False)
        nn = max(1, len(self._name_names))
        key = cat_codes.astype(np.int64)  # codes may be int32: the product must not wrap
        key *= nn
        key += name_codes
        korder = np.argsort(key, kind="stable")
        ks = key[korder]
        del key
        starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
        ends = np.r_[starts[1:], ks.size]
        rs = rows[korder]  # ascending within each key: both sorts are stable
        first = np.ones(rs.size, dtype=bool)  # a datum labelled twice alike counts once
        first[1:] = (rs[1:] != rs[:-1]) | (ks[1:] != ks[:-1])
        for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
            kv = int(ks[s])
            cat, name = self._cat_names[kv // nn], self._name_names[kv % nn]
            self._label_rows[(cat, name)] = rs[s:e][first[s:e]]
            self._name_cats.setdefault(name, set()).add(cat)
            self._cat_labels.setdefault(cat, set()).add(name)
        has = inst_codes >= 0
        if has.any():
            iord = np.argsort(inst_codes[has], kind="stable")
            self._inst_sorted = inst_codes[has][iord]
            self._inst_rows = rows[has][iord]

    # ------------------------------------------------------------ records
    def _labels_of_rows(self, rows: np.ndarray) -> list[list[Label]]:
        """The labels of each of ``rows`` (summary labels, then those added since), with the
        label columns gathered once for all of them."""
        starts = self._lab_off[rows]
        counts = self._lab_off[rows + 1] - starts
        lens = counts.tolist()
        total = int(sum(lens))
        if total:
            at = np.repeat(starts - (np.cumsum(counts) - counts), counts) + np.arange(
                total, dtype=np.int64)
            cats, names, cat_names, name_names = (self._lab_cat[at].tolist(),
                                                  self._lab_name[at].tolist(),
                                                  self._cat_names, self._name_names)
            insts, confs, inst_names = (self._lab_inst[at].tolist(),
                                        self._lab_conf[at].astype(np.float64).tolist(),
                                        self._inst_names)
            flat = [Label(category=cat_names[c], name=name_names[nm],
                          instance_uuid=inst_names[i] if i >= 0 else "", confidence=cf)
                    for c, nm, i, cf in zip(cats, names, insts, confs, strict=True)]
        else:
            flat = []
        out: list[list[Label]] = []
        pos = 0
        extra = self._extra_labels
        for r, ln in zip(rows.tolist(), lens, strict=True):
            labels = flat[pos:pos + ln]
            pos += ln
            if extra:
                labels.extend(extra.get(r, ()))
            out.append(labels)
        return out

    def record(self, row: int) -> DatumRecord:
        kind = KIND_OF_CODE[int(self.kind[row])]
        extent: np.ndarray | None = None
        aabb: np.ndarray | None = None
        if self.has_extent[row]:
            extent = self._world(np.asarray([row]))[0]
            aabb = self.aabb[row].copy()
        ic = int(self.intr_code[row])
        return DatumRecord(
            uuid=self._uuid_text(np.asarray([row]))[0].decode(),
            project=self.project,
            kind=kind,
            stamp_ns=int(self.stamp[row]),
            frame_id=self.frame_names[int(self.frame_code[row])],
            labels=self._labels_of_rows(np.asarray([row]))[0],
            intrinsics_uuid=self.intr_names[ic] if ic >= 0 else "",
            extent=extent,
            aabb=aabb,
            sensor_position=self.sensor[row].copy() if self.has_tf[row] else None,
            has_tf=bool(self.has_tf[row]),
        )

    @property
    def uuids(self) -> np.ndarray:
        """The uuid of every row (S36, sorted); made from the integer keys on first use when
        the build kept only those."""
        if self._uuids is None:
            self._uuids = self._uuid_text(np.arange(self.n))
        return self._uuids

    def _uuid_text(self, rows: np.ndarray) -> np.ndarray:
        """The uuids (S36) of ``rows``."""
        if self._uuids is not None or self._ukey is None:
            return self.uuids[rows]
        return _uuid_strings(self._ukey[0][rows], self._ukey[1][rows])

    def _find_rows(self, keys: np.ndarray) -> np.ndarray:
        """The row of each uuid of ``keys`` (S36), -1 where there is none."""
        keys = np.asarray(keys, dtype=layout.UUID_DTYPE).reshape(-1)
        out = np.full(keys.shape[0], -1, dtype=np.int64)
        if self.n == 0 or keys.size == 0:
            return out
        if self._uuids is not None or self._ukey is None:
            pos = np.clip(np.searchsorted(self.uuids, keys), 0, self.n - 1)
            hit = self.uuids[pos] == keys
        else:  # every row's uuid is canonical: a string that is not matches none
            kk = _uuid_key(keys)
            if kk is not None:
                hi, lo, valid = kk[0], kk[1], np.ones(keys.size, dtype=bool)
            else:
                hi, lo = np.zeros(keys.size, np.uint64), np.zeros(keys.size, np.uint64)
                valid = np.zeros(keys.size, dtype=bool)
                for i in range(keys.size):
                    one = _uuid_key(keys[i:i + 1])
                    if one is not None:
                        hi[i], lo[i], valid[i] = one[0][0], one[1][0], True
            pos, hit = self._rows_of_keys(hi, lo)
            hit &= valid
        out[hit] = pos[hit]
        return out

    def _rows_of_keys(self, hi: np.ndarray, lo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For uuid keys (high, low words): the row each would be at, and whether it is
        there (the rows' high words are sorted and distinct, see _first_sorted; call with
        ``_ukey`` set, n > 0)."""
        assert self._ukey is not None
        pos = np.searchsorted(self._ukey[0], hi)
        np.minimum(pos, self.n - 1, out=pos)
        hit = self._ukey[0][pos] == hi
        hit &= self._ukey[1][pos] == lo
        return pos, hit

    def row_of(self, uuid: str) -> int | None:
        row = int(self._find_rows(np.asarray([uuid.encode()], dtype=layout.UUID_DTYPE))[0])
        return None if row < 0 else row

    def get(self, uuid: str) -> DatumRecord | None:
        row = self.row_of(uuid)
        return None if row is None else self.record(row)

    @property
    def missing_tf(self) -> list[str]:
        """Uuids of data whose tf cannot be resolved at their stamp (sorted)."""
        return [u.decode() for u in self._uuid_text(np.flatnonzero(~self.has_tf))]

    @property
    def no_extent(self) -> list[str]:
        """Uuids of data with tf but no extent (image without intrinsics, cloud without bbox)."""
        return [u.decode() for u in
                self._uuid_text(np.flatnonzero(self.has_tf & ~self.has_extent))]

    # ------------------------------------------------------------ metadata
    def stats(self) -> IndexStats:
        """Counts, time range, bbox (computed once: the data never change) and the label
        categories (kept up to date by add_labels); a fresh object each call."""
        fixed = self._fixed_stats
        if fixed is None:
            ext = self.aabb[self.has_extent]
            bbox = (np.concatenate([ext[:, :3].min(axis=0), ext[:, 3:].max(axis=0)])
                    if ext.size else None)
            fixed = self._fixed_stats = IndexStats(
                image_count=int(np.count_nonzero(self.kind == layout.SUMMARY_KIND_IMAGE)),
                pointcloud_count=int(
                    np.count_nonzero(self.kind == layout.SUMMARY_KIND_POINTCLOUD)
                ),
                time_range=(int(self._t_sorted[0]), int(self._t_sorted[-1])) if self.n else None,
                bbox=bbox,
                categories={},
                missing_tf_count=int(np.count_nonzero(~self.has_tf)),
                no_extent_count=int(np.count_nonzero(self.has_tf & ~self.has_extent)),
            )
        return replace(
            fixed,
            bbox=None if fixed.bbox is None else fixed.bbox.copy(),
            categories={c: set(names) for c, names in self._cat_labels.items()},
        )

    def frames(self) -> list[str]:
        """Frames of the tf tree and of the data, sorted."""
        return sorted(set(self.tf.frames()) | set(self.frame_names))

    def lookup_transform(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        return self.tf.lookup(target, source, int(stamp_ns))

    # ------------------------------------------------------------ labels
    def add_labels(self, uuid: str, labels: Sequence[Label]) -> None:
        """Add labels to a datum; queryable at once. NotFound for an unknown uuid."""
        row = self.row_of(uuid)
        if row is None:
            raise NotFound(f"project {self.project} holds no datum {uuid}")
        for lb in labels:
            self._extra_labels.setdefault(row, []).append(lb)
            key = (lb.category, lb.name)
            old = self._label_rows.get(key, np.zeros(0, dtype=np.int64))
            self._label_rows[key] = np.union1d(old, np.asarray([row], dtype=np.int64))
            self._name_cats.setdefault(lb.name, set()).add(lb.category)
            self._cat_labels.setdefault(lb.category, set()).add(lb.name)
            if lb.instance_uuid:
                self._inst_extra.setdefault(lb.instance_uuid, set()).add(row)

    # ------------------------------------------------------------ queries
    def _rows_of_label(self, lf: LabelFilter) -> np.ndarray:
        if lf.category:
            return self._label_rows.get((lf.category, lf.name), np.zeros(0, dtype=np.int64))
        parts = [self._label_rows[(c, lf.name)] for c in sorted(self._name_cats.get(lf.name, ()))]
        if not parts:
            return np.zeros(0, dtype=np.int64)
        return _union(parts)

    def _rows_of_instances(self, instances: Sequence[str]) -> np.ndarray:
        parts = []
        for inst in instances:
            lo, hi = self._instance_span(inst)
            if hi > lo:
                parts.append(self._inst_rows[lo:hi])
            parts.append(np.fromiter(self._inst_extra.get(inst, ()), dtype=np.int64))
        if not parts:
            return np.zeros(0, dtype=np.int64)
        return np.unique(np.concatenate(parts))

    def _rows_of_uuids(self, uuids: Sequence[str]) -> np.ndarray:
        if self.n == 0 or not uuids:
            return np.zeros(0, dtype=np.int64)
        rows = self._find_rows(np.asarray([u.encode() for u in uuids], dtype=layout.UUID_DTYPE))
        return np.unique(rows[rows >= 0]).astype(np.int64)

    def _kind_count(self, code: int) -> int:
        if self._kind_counts is None:  # (an index not made by build; build counts them)
            self._kind_counts = {int(c): int(k) for c, k in enumerate(np.bincount(self.kind))}
        return self._kind_counts.get(code, 0)

    def _instance_span(self, inst: str) -> tuple[int, int]:
        """Positions ``lo:hi`` of ``inst``'s rows in ``_inst_rows`` (0, 0: none)."""
        c = bisect.bisect_left(self._inst_names, inst)
        if self._inst_sorted.size and c < len(self._inst_names) and self._inst_names[c] == inst:
            return (int(np.searchsorted(self._inst_sorted, c, side="left")),
                    int(np.searchsorted(self._inst_sorted, c, side="right")))
        return 0, 0

    def planning_rows(self, q: Query) -> int | None:
        """At most how many rows :meth:`_filters` touches for ``q`` (uuid and instance
        lookups, unions of a label's categories), from counts alone; None when it would
        build the sensor-origin tree first (every row)."""
        if q.projects and self.project not in q.projects:
            return 0
        if q.sensor_polygon is not None and self._rt_sensor is None:
            return None
        rows = len(q.uuids)
        for inst in q.instance_uuids:
            lo, hi = self._instance_span(inst)
            rows += 1 + hi - lo + len(self._inst_extra.get(inst, ()))
        for lf in q.labels:
            if not lf.category:
                rows += sum(self._label_rows[(c, lf.name)].size
                            for c in self._name_cats.get(lf.name, ()))
        return rows

    def _filters(self, q: Query) -> list[_Filter]:
        fl: list[_Filter] = []
        if q.uuids:
            ur = self._rows_of_uuids(q.uuids)
            fl.append(_set_filter(ur))
        if q.kind is not None:
            code = KIND_CODE[q.kind]
            fl.append(_Filter(self._kind_count(code), lambda: np.flatnonzero(self.kind == code),
                              lambda c: self.kind[c] == code, scans=True))
        if q.intervals:
            spans = [(int(np.searchsorted(self._t_sorted, iv.start_ns, side="left")),
                      int(np.searchsorted(self._t_sorted, iv.end_ns, side="right")))
                     for iv in q.intervals]
            ivs = [(iv.start_ns, iv.end_ns) for iv in q.intervals]

            def t_produce() -> np.ndarray:
                parts = [self._t_order[a:b] for a, b in spans if b > a]
                if not parts:
                    return np.zeros(0, dtype=np.int64)
                return np.unique(np.concatenate(parts))

            def t_test(c: np.ndarray) -> np.ndarray:
                s = self.stamp[c]
                m = np.zeros(c.shape[0], dtype=bool)
                for lo, hi in ivs:
                    m |= (s >= lo) & (s <= hi)
                return m

            fl.append(_Filter(sum(max(0, b - a) for a, b in spans), t_produce, t_test,
                              passes=len(ivs)))
        if q.labels:
            arrays = [self._rows_of_label(lf) for lf in q.labels]
            if q.must_have_all_labels:
                smallest = min(arrays, key=len)

                def all_produce() -> np.ndarray:
                    c = smallest
                    for a in arrays:
                        if a is not smallest:
                            c = c[_member(c, a)]
                    return c

                def all_test(c: np.ndarray) -> np.ndarray:
                    m = np.ones(c.shape[0], dtype=bool)
                    for a in arrays:
                        m &= _member(c, a)
                    return m

                fl.append(_Filter(int(smallest.size), all_produce, all_test,
                                  passes=len(arrays)))
            else:

                def any_produce() -> np.ndarray:
                    return _union(arrays)

                def any_test(c: np.ndarray) -> np.ndarray:
                    m = np.zeros(c.shape[0], dtype=bool)
                    for a in arrays:
                        m |= _member(c, a)
                    return m

                fl.append(_Filter(sum(a.size for a in arrays), any_produce, any_test,
                                  passes=len(arrays)))
        if q.instance_uuids:
            ir = self._rows_of_instances(q.instance_uuids)
            fl.append(_set_filter(ir))
        if q.polygon is not None:
            # the stamp intervals prune the tree's nodes too (the time filter is then
            # also tested on the candidates; that costs little)
            stamp_spans = ([(iv.start_ns, iv.end_ns) for iv in q.intervals]
                           if q.intervals and self._rt.has_stamps else None)
            fl.append(self._box_filter(self._rt, geometry.prism_of(q.polygon).bounds,
                                       self.aabb[:, :3], self.aabb[:, 3:], self.has_extent,
                                       stamp_spans))
        if q.sensor_polygon is not None:
            b = geometry.prism_of(q.sensor_polygon).bounds
            fl.append(self._box_filter(self._sensor_tree(), b, self.sensor, self.sensor,
                                       self.has_tf))
        return fl

    def _box_filter(self, tree: BoxTree, b: tuple[float, ...], mins: np.ndarray,
                    maxs: np.ndarray, valid: np.ndarray,
                    spans: Sequence[tuple[int, int]] | None = None) -> _Filter:
        lo, hi = np.asarray(b[:3]), np.asarray(b[3:])

        def test(c: np.ndarray) -> np.ndarray:
            return np.asarray(valid[c] & np.all(mins[c] <= hi, axis=1)
                              & np.all(maxs[c] >= lo, axis=1))

        # The estimate is unknown (an R-tree count costs about as much as the search);
        # bound() looks at the node levels only and leaves the hit leaves for produce() (the
        # trees never change), which goes on from them and takes them: in this plan, or in
        # the next plan of the same search (a query too large to run in place is planned
        # again in a worker thread).
        key = (tree, tuple(b), None if spans is None else tuple(spans))

        def bound(limit: int) -> tuple[int, int]:
            leaves = self._leaf_hits.get(key)
            tops = tree.tops(lo, hi, spans) if leaves is None else None
            nodes = tree.top_count + (int(tops.size) * FAN if tops is not None else 0)
            if tops is not None:
                if tops.size * FAN > limit:  # the boxes under the tops, leaves untested
                    return nodes, min(int(tops.size) * FAN * LEAF, len(tree))
                leaves = tree.leaves(tops, lo, hi, spans)
                if len(self._leaf_hits) >= _LEAF_HITS_KEPT:
                    del self._leaf_hits[next(iter(self._leaf_hits))]  # the oldest
                self._leaf_hits[key] = leaves
            assert leaves is not None
            return nodes, tree.leaf_boxes(leaves)

        def produce() -> np.ndarray:
            leaves = self._leaf_hits.pop(key, None)
            if leaves is not None:
                return tree.boxes(leaves, lo, hi, spans)
            return _tree_ids(tree, b, spans)

        return _Filter(-1, produce, test, cost=2, narrow=spans is not None, bound=bound)

    def _exact(self, rows: np.ndarray, q: Query) -> np.ndarray:
        """Mask of ``rows`` passing the exact polygon / sensor-polygon tests."""
        m = np.ones(rows.shape[0], dtype=bool)
        if q.sensor_polygon is not None:
            m &= self.has_tf[rows]
            sel = np.flatnonzero(m)
            m[sel] = geometry.points_in_prism(self.sensor[rows[sel]], q.sensor_polygon)
        if q.polygon is not None:
            m &= self.has_extent[rows]
            test = geometry.solids_inside_prism if q.fully_inside else \
                geometry.solids_intersect_prism
            for code, kind in ((layout.SUMMARY_KIND_IMAGE, "pyramid"),
                               (layout.SUMMARY_KIND_POINTCLOUD, "box")):
                sel = np.flatnonzero(m & (self.kind[rows] == code))
                if sel.size:
                    m[sel] = test(self._world(rows[sel]), q.polygon, kind)
        return m

    def _plan(self, q: Query, planning_rows: int = 0) -> _Plan | None:
        """The filters of ``q`` (validated) and the generating one; None when ``q`` selects
        other projects only."""
        if q.projects and self.project not in q.projects:
            return None
        fl = self._filters(q)
        gen = None
        if fl:
            plain = [f for f in fl if f.estimate >= 0]
            spatial = [f for f in fl if f.estimate < 0]
            # a tree search pruned by stamp spans yields few candidates: then only a much
            # smaller non-spatial filter is the cheaper generator
            first = _SPATIAL_FIRST // 8 if any(f.narrow for f in spatial) else _SPATIAL_FIRST
            if plain and (not spatial or min(f.estimate for f in plain) <= first):
                gen = min(plain, key=lambda f: f.estimate)
            else:
                gen = spatial[0]
        return _Plan(q, fl, gen, planning_rows)

    def _work(self, plan: _Plan, limit: WorkBound) -> WorkBound:
        """Upper bounds of the work of running ``plan`` (``limit``: how far a tree bound
        may look: its leaf level only when that has at most ``limit.rows`` nodes)."""
        q, gen = plan.q, plan.gen
        if gen is None:
            produced = scanned = self.n
        elif gen.bound is not None:
            nodes, produced = gen.bound(limit.rows)
            # the tree's stamp pruning: a pass per interval at each level
            scanned = (nodes + produced) * (1 + (len(q.intervals) if gen.narrow else 0))
        else:
            produced = gen.estimate
            scanned = (self.n if gen.scans else produced) * gen.passes
        # every candidate passes every filter: at most the smallest count of any of them
        cands = min([produced, *(f.estimate for f in plan.filters if f.estimate >= 0)])
        tests = produced * sum(f.passes for f in plan.filters if f is not gen)
        results = min(cands, q.max_results) if q.max_results > 0 else cands
        polygons = (q.polygon is not None) + (q.sensor_polygon is not None)
        return WorkBound(_PLAN_ROWS + plan.planning_rows + scanned + tests + cands,
                         cands * polygons, results)

    def query_rows(self, q: Query) -> np.ndarray:
        """Rows matching ``q`` (validated), in result order, cut to ``max_results``."""
        plan = self._plan(q)
        return np.zeros(0, dtype=np.int64) if plan is None else self._rows(plan)

    def _rows(self, plan: _Plan) -> np.ndarray:
        """The rows of :meth:`query_rows` for ``plan``."""
        q, fl, gen = plan.q, plan.filters, plan.gen
        if gen is not None:
            cands = np.asarray(gen.produce(), dtype=np.int64)
            for f in sorted((f for f in fl if f is not gen), key=lambda f: f.cost):
                if cands.size == 0:
                    break
                cands = cands[f.test(cands)]
        else:
            cands = np.arange(self.n, dtype=np.int64)
        if cands.size == 0:  # (most small queries: no sort, no exact tests)
            return cands
        order = np.lexsort((cands, self.stamp[cands])) if q.sort_by_time else np.argsort(cands)
        cands = cands[order]
        limit = q.max_results if q.max_results > 0 else cands.size
        if not q.is_spatial:
            return cands[:limit]
        out: list[np.ndarray] = []
        got = 0
        step = max(_EXACT_CHUNK, 2 * limit) if q.max_results else max(cands.size, 1)
        for start in range(0, cands.size, step):
            chunk = cands[start:start + step]
            keep = chunk[self._exact(chunk, q)]
            out.append(keep)
            got += keep.size
            if got >= limit:
                break
        res = np.concatenate(out) if out else np.zeros(0, dtype=np.int64)
        return res[:limit]

    def query(self, q: Query) -> list[DatumRecord]:
        """The records matching ``q`` in the documented order (see ``server.query``)."""
        return self.query_validated(q.validate())

    def query_validated(self, q: Query) -> list[DatumRecord]:
        """:meth:`query` for a query that went through :meth:`Query.validate` already."""
        return self.records(self.query_rows(q))

    def records(self, rows: np.ndarray) -> list[DatumRecord]:
        """``[record(r) for r in rows]``, with the columns gathered once (vectorized)."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size == 0:
            return []
        kinds = self.kind[rows]
        ext = self.has_extent[rows]
        has_tf = self.has_tf[rows]
        img = kinds == layout.SUMMARY_KIND_IMAGE
        pyr = self._world(rows[img & ext])  # fresh arrays: the records own them
        box = self._world(rows[~img & ext])
        aabb = self.aabb[rows]
        sensor = self.sensor[rows]
        pi = bi = 0
        out: list[DatumRecord] = []
        intr_names, frame_names, project = self.intr_names, self.frame_names, self.project
        labels = self._labels_of_rows(rows)
        for k, (u, kind, st, fc, ic, e, tf) in enumerate(zip(
                self._uuid_text(rows).tolist(), kinds.tolist(), self.stamp[rows].tolist(),
                self.frame_code[rows].tolist(), self.intr_code[rows].tolist(), ext.tolist(),
                has_tf.tolist(), strict=True)):
            extent: np.ndarray | None = None
            if e:
                if kind == layout.SUMMARY_KIND_IMAGE:
                    extent, pi = pyr[pi], pi + 1
                else:
                    extent, bi = box[bi], bi + 1
            out.append(DatumRecord(
                uuid=u.decode(),
                project=project,
                kind=KIND_OF_CODE[kind],
                stamp_ns=st,
                frame_id=frame_names[fc],
                labels=labels[k],
                intrinsics_uuid=intr_names[ic] if ic >= 0 else "",
                extent=extent,
                aabb=aabb[k] if e else None,
                sensor_position=sensor[k] if tf else None,
                has_tf=tf,
            ))
        return out


@dataclass(slots=True)
class Catalog:
    """The indices of many projects; a query runs over the selected ones and is merged."""

    indices: dict[str, ProjectIndex] = field(default_factory=dict)

    def add(self, project: str, index: ProjectIndex) -> None:
        self.indices[project] = index

    def remove(self, project: str) -> None:
        self.indices.pop(project, None)

    def query(self, q: Query) -> list[DatumRecord]:
        """Merged results in the documented order; NotFound for an unknown project."""
        q = q.validate()
        return self._run(q, [(index, index._plan(q)) for index in self._selected(q)])

    def query_within(self, q: Query, limit: WorkBound) -> list[DatumRecord] | None:
        """:meth:`query` of a validated ``q`` if its work is bounded by ``limit`` (see
        :class:`WorkBound`; bounded from counts and the trees' node levels before it runs),
        else None, having done no more than planning. The same results as :meth:`query`."""
        if len(q.intervals) + len(q.labels) > _PLANNED_TERMS:
            return None
        selected = self._selected(q)
        if len(selected) * _PLAN_ROWS > limit.rows:
            return None
        counts = [index.planning_rows(q) for index in selected]
        if any(c is None for c in counts) or sum(c or 0 for c in counts) > limit.rows:
            return None
        plans: list[tuple[ProjectIndex, _Plan | None]] = []
        work = NO_WORK
        for index, rows in zip(selected, counts, strict=True):
            plan = index._plan(q, rows or 0)
            if plan is not None:
                work = work + index._work(plan, limit)
                if not work.within(limit):
                    return None
            plans.append((index, plan))
        return self._run(q, plans)

    def _selected(self, q: Query) -> list[ProjectIndex]:
        """The indices ``q`` runs over, in project order; NotFound for an unknown project."""
        if q.projects:
            for p in q.projects:
                if p not in self.indices:
                    raise NotFound(f"unknown project {p}")
            return [self.indices[p] for p in sorted(set(q.projects))]
        return [self.indices[p] for p in sorted(self.indices)]

    def _run(self, q: Query, plans: Sequence[tuple[ProjectIndex, _Plan | None]]
             ) -> list[DatumRecord]:
        per: list[list[DatumRecord]] = [
            index.records(index._rows(plan)) if plan is not None else []
            for index, plan in plans]

        def key(r: DatumRecord) -> tuple[int, str, str] | tuple[str, str]:
            return (r.stamp_ns, r.uuid, r.project) if q.sort_by_time else (r.uuid, r.project)

        merged = list(heapq.merge(*per, key=key))
        return merged[: q.max_results] if q.max_results > 0 else merged
