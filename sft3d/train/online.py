"""Online inference: scan by scan, each scan's output queries are the next scan's input queries, so
scan t's labels depend only on scans ≤ t.

Labels: point id = the query with the highest mask logit; the query most frequent on the sequence's
first scan is ground (0) for the whole sequence; each other query keeps one id while its centroid
(sequence frame) moves at most ``jump`` metres from one scan where it has points to the next, and gets
a new id when it jumps further (10 m SemanticKITTI / PandaSet, 5 m nuScenes).

Query hand-over (``carry``): "chain" — scan t's output queries are scan t+1's input queries, over the
whole sequence (the paper's rule); "hop" — scan t+1's input queries are the output queries of scan t
decoded from the learned queries, so every scan sees exactly what stage-2 training showed the model
(one hop from the learned queries); it costs a second decoder pass per scan, not a second backbone
pass, and needs learned queries (FPS-seeded slots mean other places on every scan). Both are causal:
scan t's labels depend on scans ≤ t only. Carried queries' centres move into the next scan's sensor
frame with the two poses.

Re-seeding (FPS-seeded models, ``reseed``): a slot that owns no voxel of scan t — neither a global slot
nor the ground slot — starts over on scan t itself, on its coarse voxel farthest from the other
queries' centres, and is carried into scan t+1 like the others, with a new id from then on.
:class:`HandOver` holds this rule; stage 2 of training runs it too with ``train.reseed``.

Ids (``ids``): "query" — a query's id, as above (the paper's rule); "link" (sft3d's) — each scan's
segments (a query's points) are first linked to the previous scan's by the IoU of their BEV convex
hulls, one to one, with each previous segment also tried moved by its own last step, as the "++" rule
links windows (:func:`~sft3d.ops.linking.boundary_links`); a segment left unlinked keeps its query's
id when no linked segment took it and its centroid did not jump, else gets a new id. An object handed
from one query to another then keeps its id (the hand-over does that on about one scan in eight)."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Iterator

import numpy as np
import torch

from ..ops.frames import to_frame
from ..ops.linking import boundary_links
from .data import make_input
from .model import OnlineSegmenter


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
        queries, inv, counts = np.unique(point_query, return_inverse=True, return_counts=True)
        cent = np.zeros((len(queries), 3))
        for d in range(3):
            cent[:, d] = np.bincount(inv, weights=xyz_seq[:, d], minlength=len(queries)) / counts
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


class LinkingTracker(QueryTracker):
    """Query slots → sequence-long ids, segments linked scan to scan by BEV hull IoU first (``ids``
    "link" in the module's docstring); the query's own id is the fallback."""

    def __init__(self, jump: float, iou: float = 0.3, min_points: int = 5):
        super().__init__(jump)
        self.iou = iou
        self.min_points = min_points
        self.recent: list[tuple[np.ndarray, np.ndarray]] = []  # (BEV (N, 2), labels (N,)) of the last 2 scans

    def assign(self, point_query: np.ndarray, xyz_seq: np.ndarray) -> np.ndarray:
        if self.ground_query is None:
            self.ground_query = int(np.bincount(point_query).argmax())
        xy = np.ascontiguousarray(xyz_seq[:, :2])
        slot = point_query.astype(np.int64) + 1  # segment labels: slot + 1, ground 0
        slot[point_query == self.ground_query] = 0
        linked: dict[int, int] = {}  # slot + 1 → id
        if self.recent:
            before = self.recent[0] if len(self.recent) == 2 else None
            for prev_id, b, _ in boundary_links(*self.recent[-1], xy, slot, self.iou, self.min_points, before):
                linked[b] = prev_id
        queries, inv, counts = np.unique(point_query, return_inverse=True, return_counts=True)
        cent = np.stack([np.bincount(inv, weights=xyz_seq[:, d], minlength=len(queries)) for d in range(3)], 1)
        cent /= counts[:, None]
        taken = set(linked.values())
        lut = np.zeros(len(queries), dtype=np.int32)
        for j, q in enumerate(queries.tolist()):
            if q == self.ground_query:
                continue
            new = linked.get(q + 1)
            if new is None:
                own, prev = self.ids.get(q), self.centroids.get(q)
                if own is not None and own not in taken and float(np.linalg.norm(cent[j] - prev)) <= self.jump:
                    new = own
                else:
                    new = self.next_id
                    self.next_id += 1
                taken.add(new)
            self.ids[q] = new
            self.centroids[q] = cent[j]
            lut[j] = new
        labels = lut[inv]
        self.recent = (self.recent + [(xy, labels)])[-2:]
        return labels


CARRY_MODES = ("chain", "hop")
ID_RULES = ("query", "link")


class HandOver:
    """A sequence's queries from one scan to the next as the online model runs — what inference does
    over a whole sequence, and what stage 2 of training does over its burn-in scans and its pairs.

    After each scan (:meth:`update`): its output queries are kept, and, with ``reseed``, the
    FPS-seeded slots that own no voxel of it (not the global slots, not the ground slot: the query
    most frequent on the first scan's points) start over on it. Before the next scan
    (:meth:`inputs`): the kept queries move into its sensor frame."""

    def __init__(self, model: OnlineSegmenter, reseed: bool = True):
        self.model = model
        self.reseed = reseed and model.decoder.cfg.query_init == "fps"
        self.queries: torch.Tensor | None = None
        self.pose: np.ndarray | None = None
        self.ground: int | None = None
        self.dead: list[int] = []  # the slots re-seeded on the last scan

    def inputs(self, pose: np.ndarray) -> torch.Tensor | None:
        """Input queries (Q, 2D + 3) of the scan at ``pose`` (4, 4) sensor → sequence frame; None before
        the first scan (the model's initial queries)."""
        if self.queries is None:
            return None
        return self.model.carry(self.queries, self.pose, pose)

    def update(
        self,
        logits: torch.Tensor,
        queries: torch.Tensor,
        pose: np.ndarray,
        point_to_voxel: torch.Tensor,
        reseed_on_scan: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Take a decoded scan: final mask ``logits`` (M, Q), output ``queries`` (Q, 2D + 3), its
        ``pose`` and ``point_to_voxel`` (N,); ``reseed_on_scan(queries, slots)`` re-seeds slots on this
        scan (:meth:`OnlineSegmenter.reseed`). Returns (M,) the query of each voxel (argmax)."""
        voxel_query = logits.detach().float().argmax(1)
        n_q = logits.shape[1]
        if self.ground is None:
            self.ground = int(torch.bincount(voxel_query[point_to_voxel], minlength=n_q).argmax())
        self.dead = []
        if self.reseed and reseed_on_scan is not None:
            owned = torch.bincount(voxel_query, minlength=n_q)
            owned[: self.model.decoder.n_global] = 1
            owned[self.ground] = 1
            dead = torch.nonzero(owned == 0).squeeze(1)
            if len(dead):
                queries = reseed_on_scan(queries, dead)
                self.dead = dead.tolist()
        self.queries, self.pose = queries, pose
        return voxel_query


@torch.no_grad()
def segment_sequence(
    model: OnlineSegmenter,
    scans: Iterable[tuple[np.ndarray, np.ndarray]],
    jump: float,
    device: torch.device | str = "cpu",
    carry: str = "chain",
    reseed: bool = True,
    ids: str = "query",
    link_iou: float = 0.3,
) -> Iterator[np.ndarray]:
    """Yield (N,) int32 labels per scan of ``scans`` = ((N, 4) points in the sensor frame, (4, 4) pose)."""
    if carry not in CARRY_MODES:
        raise ValueError(f"carry must be one of {CARRY_MODES}, got {carry!r}")
    if ids not in ID_RULES:
        raise ValueError(f"ids must be one of {ID_RULES}, got {ids!r}")
    if carry == "hop" and model.decoder.cfg.query_init != "learned":
        # FPS-seeded slots stand for other places on every scan: hop would renumber every object
        raise ValueError("carry 'hop' needs learned queries (train.decoder=unit); this model seeds them by FPS")
    device = torch.device(device)
    model.eval()
    tracker = QueryTracker(jump) if ids == "query" else LinkingTracker(jump, link_iou)
    hand = HandOver(model, reseed)
    for points, pose in scans:
        inp = make_input(points, pose)
        vb = model.batch([inp], device)
        # every module call under the same autocast as training (bf16 on CUDA: carried queries are bf16)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            queries = hand.inputs(pose)
            feats = model.encode(vb)
            pred = model.decode(vb, feats, [queries])[0]
            out_queries = pred.queries
            if carry == "hop" and queries is not None:
                out_queries = model.decode(vb, feats, [None])[0].queries
            voxel_query = hand.update(
                pred.layers[-1], out_queries, pose, vb.point_to_voxel[0], functools.partial(model.reseed, vb, feats)
            )
        point_query = voxel_query[vb.point_to_voxel[0]].cpu().numpy()
        labels = tracker.assign(point_query, to_frame(points[:, :3], pose))
        tracker.release(hand.dead)  # re-seeded on this scan (they owned none of it): new ids from the next
        yield labels
