"""The online tracker: a scan's query masks → sequence-long instance ids, scan by scan, over plain
arrays (what the online model's inference does after each forward; sft3d/train/online.py runs the model).

Ids (``OnlineOptions.ids``): "query" — a query keeps one id while its centroid (sequence frame) moves at
most ``jump`` metres from one scan where it has points to the next, and gets a new id when it jumps
further (the paper's rule; :class:`QueryTracker`); the query most frequent on the sequence's first scan
is ground (0) for the whole sequence. "link" (sft3d's; :class:`LinkingTracker`) — with ``merge``, the
segments of queries whose masks claim each other are first one (:func:`merge_queries`); with
``split``, each query's voxels are first split into their parts connected within that distance (the
heaviest keeps the query, the others are segments of their own: a mask logit is a feature match minus
a distance term, so one query can win patches far apart; :func:`query_parts`); with ``join``, segments
that lie on the BEV cells of one id of the previous scan are then one (:func:`join_segments`); each
segment is then linked to one of the previous scan's by the IoU of their BEV convex hulls, one to
one, each previous hull also tried moved by its own last step, as the "++" rule links windows
(:func:`~sft3d.ops.linking.boundary_links`); what is left, by BEV centroid distance
(< ``link_radius``) to where each id seen on the last ``link_memory`` + 1 scans would be at its last
step per scan (small segments' hulls barely overlap from scan to scan; objects missed for a few scans
come back); a segment still unlinked keeps its query's id when no linked segment took it and its
centroid did not jump, else gets a new id. An object handed from one query to another then keeps its
id (the hand-over does that on about one scan in eight).

:class:`ScanLabeler` holds one sequence's tracker and turns each scan's decoded arrays into labels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .linking import Hull, boundary_links, centroid_links, segment_hulls

CARRY_MODES = ("chain", "hop")
ID_RULES = ("query", "link")


@dataclass(frozen=True)
class OnlineOptions:
    """How the online model runs over a sequence and how its masks become ids (``infer.*``'s names
    but ``join`` / ``join_cell`` for ``link_join`` / ``link_join_cell``; distances in metres).

    ``carry``: "chain" (scan t's output queries feed scan t + 1, the paper's rule) or "hop" (scan t + 1
    gets scan t's queries decoded from the learned ones); ``reseed``: FPS-seeded slots that own no voxel
    start over on the scan; the rest as in the module's docstring. ``split``, ``merge`` and ``join``
    act with ids "link" only (split-off parts have no query to keep an id by)."""

    jump: float = 10.0
    carry: str = "chain"
    reseed: bool = True
    ids: str = "link"
    link_iou: float = 0.3
    link_radius: float = 1.0
    link_memory: int = 5
    split: float = 1.0
    merge: float = 0.7
    join: float = 0.3
    join_cell: float = 0.5

    def __post_init__(self) -> None:
        if self.carry not in CARRY_MODES:
            raise ValueError(f"carry must be one of {CARRY_MODES}, got {self.carry!r}")
        if self.ids not in ID_RULES:
            raise ValueError(f"ids must be one of {ID_RULES}, got {self.ids!r}")


def _means(labels: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sorted unique ``labels`` (N,), each point's row in them (N,), and each label's mean of ``xyz`` (N, 3)."""
    uniq, inv, counts = np.unique(labels, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inv, weights=xyz[:, d], minlength=len(uniq)) for d in range(3)], 1)
    return uniq, inv, sums / counts[:, None]


class QueryTracker:
    """Query slots → sequence-long ids."""

    def __init__(self, jump: float):
        self.jump = jump
        self.ground_query: int | None = None
        self.ids: dict[int, int] = {}
        self.centroids: dict[int, np.ndarray] = {}
        self.next_id = 1

    def release(self, slots: list[int]) -> None:
        """Forget the ids of re-seeded query slots: their next points get new ids."""
        for q in slots:
            self.ids.pop(q, None)
            self.centroids.pop(q, None)

    def assign(self, point_query: np.ndarray, xyz_seq: np.ndarray) -> np.ndarray:
        """(N,) int32 labels from each point's query (N,) and the points in the sequence frame (N, 3)."""
        if self.ground_query is None:
            self.ground_query = int(np.bincount(point_query).argmax())
        queries, inv, cent = _means(point_query, xyz_seq)
        lut = np.zeros(len(queries), dtype=np.int32)
        for j, q in enumerate(queries.tolist()):
            if q == self.ground_query:
                continue
            prev = self.centroids.get(q)
            if prev is None or float(np.linalg.norm(cent[j] - prev)) > self.jump:
                self.ids[q] = self.next_id
                self.next_id += 1
            self.centroids[q] = cent[j]
            lut[j] = self.ids[q]
        return lut[inv]


PART_BASE = 1 << 30  # segment labels of the parts split off a query's mask (the main parts are query + 1)


class LinkingTracker(QueryTracker):
    """Segments → sequence-long ids, linked scan to scan by BEV hull IoU first (``ids`` "link" in the
    module's docstring); a query's main part falls back on the query's own id, a part split off it
    (``split``) on a new one."""

    def __init__(
        self,
        jump: float,
        iou: float = 0.3,
        radius: float = 1.0,
        memory: int = 5,
        min_points: int = 5,
        join: float = 0.0,
        join_cell: float = 0.5,
    ):
        super().__init__(jump)
        self.iou = iou
        self.radius = radius
        self.memory = memory
        self.min_points = min_points
        self.join = join
        self.join_cell = join_cell
        self.recent: list[tuple[np.ndarray, np.ndarray]] = []  # (BEV (N, 2), labels (N,)) of the last 2 scans
        # the BEV hulls of the last scan's ids (None: not computed): its segments' hulls, renamed
        self.recent_hulls: dict[int, Hull] | None = None
        # id → (BEV centroid (2,) where last seen, its step per scan (2,), the scan it was last seen on)
        self.tracks: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}
        self.scan = 0

    def assign(self, point_query: np.ndarray, xyz_seq: np.ndarray, point_part: np.ndarray | None = None) -> np.ndarray:
        """(N,) int32 labels from each point's query (N,), the points in the sequence frame (N, 3) and
        (``split``) each point's part of its query's mask (N,): 0 the main part, k ≥ 1 the scan's k-th
        part split off a mask."""
        if self.ground_query is None:
            self.ground_query = int(np.bincount(point_query).argmax())
        xy = np.ascontiguousarray(xyz_seq[:, :2])
        seg = point_query.astype(np.int64) + 1
        if point_part is not None:
            seg = np.where(point_part > 0, PART_BASE + point_part, seg)
        seg[point_query == self.ground_query] = 0
        if self.join > 0 and self.recent:
            seg = join_segments(seg, xy, *self.recent[-1], self.join, self.join_cell)
        segs, inv, cent = _means(seg, xyz_seq)
        # BEV centroids of this scan's segments (ground left out), for the centroid links
        seg_xy = {int(sg): cent[j, :2] for j, sg in enumerate(segs.tolist()) if sg != 0}
        linked, hull_of = self._links(xy, seg, seg_xy)
        taken = set(linked.values())
        lut = np.zeros(len(segs), dtype=np.int32)
        for j, sg in enumerate(segs.tolist()):
            if sg == 0:
                continue
            q = sg - 1 if sg < PART_BASE else None
            new = linked.get(sg)
            if new is None:
                new = self._own_or_new_id(q, cent[j], taken)
                taken.add(new)
            if q is not None:
                self.ids[q] = new
                self.centroids[q] = cent[j]
            lut[j] = new
        labels = lut[inv]
        self.recent = (self.recent + [(xy, labels)])[-2:]
        # an id's points are its segment's, in the same order (ids are one-to-one with segments): the
        # same hull, so the next scan's links need not recompute it
        fg = lut[segs != 0]
        self.recent_hulls = None  # recomputed from the labels on the next scan
        if hull_of is not None and len(np.unique(fg)) == len(fg):
            self.recent_hulls = {int(lut[j]): hull_of[sg] for j, sg in enumerate(segs.tolist()) if sg in hull_of}
        self._update_tracks({int(lut[j]): cent[j, :2] for j, sg in enumerate(segs.tolist()) if sg != 0})
        return labels

    def _update_tracks(self, now: dict[int, np.ndarray]) -> None:
        """Remember where each id was last seen and how it moved; forget ids missing > ``memory`` scans."""
        for i, c in now.items():
            last = self.tracks.get(i)
            step = (c - last[0]) / (self.scan - last[2]) if last is not None else np.zeros(2)
            self.tracks[i] = (c, step, self.scan)
        self.tracks = {i: t for i, t in self.tracks.items() if self.scan - t[2] <= self.memory}
        self.scan += 1

    def _links(
        self, xy: np.ndarray, seg: np.ndarray, seg_xy: dict[int, np.ndarray]
    ) -> tuple[dict[int, int], dict[int, Hull] | None]:
        """This scan's segment → an earlier id: BEV hulls against the previous scan first, then centroids
        (``seg_xy``: each segment's BEV centroid) against every id seen on the last ``memory`` + 1 scans;
        with this scan's BEV hulls by segment (None on the first scan, which links nothing)."""
        linked: dict[int, int] = {}
        if not self.recent:
            return linked, None
        before = self.recent[0] if len(self.recent) == 2 else None
        seg_hulls = segment_hulls(xy, seg, self.min_points)
        hulls = (self.recent_hulls, seg_hulls)
        for prev_id, b, _ in boundary_links(*self.recent[-1], xy, seg, self.iou, self.min_points, before, hulls=hulls):
            linked[b] = prev_id
        if self.radius > 0:  # small segments' hulls barely overlap from one scan to the next
            taken = set(linked.values())
            expected = {
                i: c + step * (self.scan - last) for i, (c, step, last) in self.tracks.items() if i not in taken
            }
            unlinked = {b: c for b, c in seg_xy.items() if b not in linked}
            for prev_id, b, _ in centroid_links(expected, unlinked, self.radius):
                linked[b] = prev_id
        return linked, seg_hulls

    def _own_or_new_id(self, q: int | None, centroid: np.ndarray, taken: set[int]) -> int:
        """An unlinked segment's id: its query's (q; None for a split-off part) when no segment took it
        and the query's centroid did not jump, else a new one."""
        own = self.ids.get(q) if q is not None else None
        if own is not None and own not in taken and float(np.linalg.norm(centroid - self.centroids[q])) <= self.jump:
            return own
        self.next_id += 1
        return self.next_id - 1


def _cell_keys(xy: np.ndarray, size: float) -> np.ndarray:
    """(N,) int64 a key of each point's BEV cell of ``size`` metres (``xy`` (N, 2), sequence frame;
    within 2**20 cells of the origin: ±500 km at 0.5 m)."""
    cell = np.floor(xy / size).astype(np.int64) + (1 << 20)
    return (cell[:, 0] << 21) | cell[:, 1]


def most_frequent_partner(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each distinct value of ``a`` ((N,) int64, sorted in the output): the value of ``b`` ((N,)
    int64) it is paired with most often (ties: the smallest), and how often.

    ``np.unique(axis=0)`` of the (N, 2) pairs gives the same but sorts them as opaque bytes, several
    times slower: in :func:`join_segments` it was a third of the online linking's time."""
    if len(a) == 0:
        return a, b, np.zeros(0, dtype=np.int64)
    if min(a.min(), b.min()) >= 0 and a.max() < 1 << 42 and b.max() < 1 << 21:
        # one int64 per pair (a cell key has 42 bits), one sort: as fast again as the lexsort
        pairs, n = np.unique((a << 21) | b, return_counts=True)
        pa, pb = pairs >> 21, pairs & ((1 << 21) - 1)
    else:
        order = np.lexsort((b, a))
        a, b = a[order], b[order]
        starts = np.flatnonzero(np.r_[True, (a[1:] != a[:-1]) | (b[1:] != b[:-1])])
        pa, pb, n = a[starts], b[starts], np.diff(np.r_[starts, len(a)])
    best = np.lexsort((-n, pa))  # stable: of equal counts, the smallest b (pairs are sorted by b) first
    pa, pb, n = pa[best], pb[best], n[best]
    first = np.r_[True, pa[1:] != pa[:-1]]
    return pa[first], pb[first], n[first]


def join_segments(
    seg: np.ndarray, xy: np.ndarray, prev_xy: np.ndarray, prev_labels: np.ndarray, share: float, cell: float = 0.5
) -> np.ndarray:
    """(N,) ``seg`` (this scan's segment of each point, 0 ground) with the segments that lie on one id
    of the previous scan joined: each BEV cell (``cell`` metres) takes the id most of the previous scan's
    points in it have (``prev_xy`` (P, 2), ``prev_labels`` (P,), sequence frame; ground cells none);
    segments with at least ``share`` of their points (``xy`` (N, 2)) on the cells of the same id are one
    segment, the lowest-numbered one's (a query's main part before a split-off part).

    One large object is often won by several queries, each on a part, and the parts change from scan
    to scan: on the scan before, where it was one id, its parts lie on that id's cells. Two objects
    side by side lie on two ids' cells and stay apart; an object that was part of a larger id stays
    joined to it (the join never undoes the previous scan's errors)."""
    fg = prev_labels > 0
    rows = np.flatnonzero(seg != 0)
    if not fg.any() or len(rows) == 0:
        return seg
    # each previous cell's majority id (sorted by cell key)
    cell_key, cell_id, _ = most_frequent_partner(_cell_keys(prev_xy[fg], cell), prev_labels[fg].astype(np.int64))
    keys = _cell_keys(xy[rows], cell)
    at = np.minimum(np.searchsorted(cell_key, keys), len(cell_key) - 1)
    under = np.where(cell_key[at] == keys, cell_id[at], 0)  # the previous id under each point, 0: none
    segs, seg_row, size = np.unique(seg[rows], return_inverse=True, return_counts=True)
    # each segment's most frequent previous id under its points (cells of no id aside), and that id's
    # share of all its points
    hit = under > 0
    if not hit.any():
        return seg
    hit_row, hit_id, hit_count = most_frequent_partner(seg_row[hit].astype(np.int64), under[hit])
    top_id = np.zeros(len(segs), dtype=np.int64)
    top_share = np.zeros(len(segs))
    top_id[hit_row] = hit_id
    top_share[hit_row] = hit_count / size[hit_row]
    on = (top_id > 0) & (top_share >= share)
    if np.unique(top_id[on]).size == on.sum():  # no two segments on one id
        return seg
    # each id's segments → the lowest-numbered of them (segs are sorted: the first of each id)
    keeper = segs.copy()
    ids_on, first_of = np.unique(top_id[on], return_index=True)
    keeper[on] = segs[on][first_of][np.searchsorted(ids_on, top_id[on])]
    out = seg.copy()
    out[rows] = keeper[seg_row]
    return out


def query_parts(voxel_query: np.ndarray, xyz: np.ndarray, weight: np.ndarray, radius: float, ground: int) -> np.ndarray:
    """(M,) int64 each voxel's part of its query's mask: 0 in the heaviest part (``weight`` (M,), points
    per voxel) of the voxels that query owns, connected through voxels of the same query closer than
    ``radius`` metres (``xyz`` (M, 3), sensor frame); k ≥ 1 numbers the scan's other parts. Ground
    voxels: 0.

    A mask logit is a feature match minus a distance term, so one query can win the argmax on patches
    far apart; split, each patch is a segment of its own."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    out = np.zeros(len(voxel_query), dtype=np.int64)
    rows = np.flatnonzero(voxel_query != ground)
    if len(rows) < 2:
        return out
    q = voxel_query[rows]
    pairs = cKDTree(xyz[rows]).query_pairs(radius, output_type="ndarray")
    pairs = pairs[q[pairs[:, 0]] == q[pairs[:, 1]]]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(rows), len(rows)))
    n_parts, part = connected_components(graph, directed=False)
    size = np.bincount(part, weights=weight[rows], minlength=n_parts)
    part_query = np.zeros(n_parts, dtype=np.int64)
    part_query[part] = q
    order = np.lexsort((-size, part_query))  # by query, heaviest first
    main = np.zeros(n_parts, dtype=bool)
    main[order[np.r_[True, part_query[order][1:] != part_query[order][:-1]]]] = True
    number = np.zeros(n_parts, dtype=np.int64)
    number[~main] = np.arange(1, int((~main).sum()) + 1)
    out[rows] = number[part]
    return out


def merge_queries(logits: np.ndarray, voxel_query: np.ndarray, ground: int, share: float) -> np.ndarray:
    """(M,) int64 ``voxel_query`` (each voxel's argmax query) with the segments of queries that claim
    each other merged into the lowest-numbered query among them: queries a and b are one segment when
    each has a positive mask logit (``logits`` (M, Q)) on at least ``share`` of the other's voxels;
    merging is transitive. The ground query is never merged.

    One large object is often won by several queries, each on a part (their locality terms split it);
    their masks then overlap far more than those of two objects side by side. The lowest-numbered
    query, not the heaviest, keeps the segment: slots keep their numbers from scan to scan, while
    which part is heavier can change, and with it, under the query id rule, the object's id."""
    from scipy.sparse import coo_matrix, csr_matrix
    from scipy.sparse.csgraph import connected_components

    n_v, n_q = logits.shape
    owned = np.bincount(voxel_query, minlength=n_q).astype(np.float64)
    # claims[a, b]: voxels of query a's segment where query b's logit is positive
    owner = csr_matrix((np.ones(n_v), (voxel_query, np.arange(n_v))), shape=(n_q, n_v))
    claims = np.asarray((owner @ csr_matrix(logits > 0, dtype=np.float64)).todense())
    with np.errstate(invalid="ignore", divide="ignore"):
        claimed = claims / owned[:, None]  # share of a's voxels that b claims
    mutual = np.minimum(claimed, claimed.T) >= share
    live = owned > 0
    live[ground] = False
    mutual &= live[:, None] & live[None, :]
    np.fill_diagonal(mutual, False)
    if not mutual.any():
        return voxel_query
    a, b = np.nonzero(mutual)
    n_comp, comp = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(n_q, n_q)), directed=False)
    keeper = np.full(n_comp, n_q, dtype=np.int64)
    np.minimum.at(keeper, comp, np.arange(n_q))
    return keeper[comp][voxel_query]


class ScanLabeler:
    """One sequence's ids, scan by scan, from what the model decoded for each scan (plain arrays): the
    tracker of ``options.ids`` and, with ids "link", the merge and split before it."""

    def __init__(self, options: OnlineOptions):
        o = options
        self.linking = (
            LinkingTracker(o.jump, o.link_iou, o.link_radius, o.link_memory, join=o.join, join_cell=o.join_cell)
            if o.ids == "link"
            else None
        )
        self.tracker: QueryTracker = self.linking or QueryTracker(o.jump)
        self.split = o.split if o.ids == "link" else 0.0  # split-off parts have no query to keep an id by
        self.merge = o.merge if o.ids == "link" else 0.0  # sft3d's, as split: the paper's rule stays the paper's

    def label(
        self,
        voxel_query: np.ndarray,
        point_to_voxel: np.ndarray,
        xyz_seq: np.ndarray,
        ground: int,
        logits: np.ndarray | None = None,
        voxel_xyz: np.ndarray | None = None,
        released: list[int] | tuple[int, ...] = (),
    ) -> np.ndarray:
        """(N,) int32 labels of a scan's points from each voxel's query (M,) (argmax of the mask logits),
        each point's voxel (N,), the points in the sequence frame (N, 3) and the ground query; the final
        mask ``logits`` (M, Q) when ``merge`` > 0, the voxels' centres (M, 3, sensor frame) when
        ``split`` > 0. ``released``: query slots re-seeded on this scan, which get new ids from the next."""
        vq = voxel_query
        if self.merge > 0:  # labels only: the hand-over keeps every query
            if logits is None:
                raise ValueError("merge > 0 needs the scan's mask logits")
            vq = merge_queries(logits, vq, ground, self.merge)
        point_query = vq[point_to_voxel]
        if self.split > 0:
            if voxel_xyz is None or self.linking is None:
                raise ValueError("split > 0 needs the voxels' centres")
            weight = np.bincount(point_to_voxel, minlength=len(vq)).astype(np.float64)
            parts = query_parts(vq, voxel_xyz, weight, self.split, ground)
            labels = self.linking.assign(point_query, xyz_seq, parts[point_to_voxel])
        else:
            labels = self.tracker.assign(point_query, xyz_seq)
        self.tracker.release(list(released))
        return labels
