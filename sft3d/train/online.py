"""Online inference: scan by scan, each scan's output queries are the next scan's input queries, so
scan t's labels depend only on scans ≤ t. The model's side lives here (the forward with its query
hand-over, :func:`forward_handing_over`, which stage 2 of training runs too); how masks become
sequence-long ids is the tracker's, over plain arrays (sft3d/ops/tracking.py).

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
:class:`HandOver` holds this rule (stage 2 of training hands queries over with it, re-seeding none)."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Iterator, Sequence

import numpy as np
import torch

from ..ops.frames import to_frame
from ..ops.tracking import OnlineOptions, ScanLabeler
from .data import make_input
from .model import OnlineSegmenter, ScanPrediction, VoxelBatch


class HandOver:
    """A sequence's queries from one scan to the next as the online model runs — what inference does
    over a whole sequence, and what stage 2 of training does over its pairs (or chains).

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


def forward_handing_over(
    model: OnlineSegmenter,
    vb: VoxelBatch,
    hands: Sequence[HandOver] | None = None,
    poses: Sequence[np.ndarray] = (),
    hop: bool = False,
) -> list[ScanPrediction]:
    """The online model's forward over a batch of scans: the backbone once, then each scan b decoded
    from ``hands[b]``'s input queries (None: the model's initial queries for every scan) and handed
    over at its ``poses[b]`` (4, 4): its output queries — with ``hop``, those decoded from the learned
    queries, where the scan had carried ones — go to its hand-over, which re-seeds on the scan what it
    re-seeds. Inference and stage 2 of training run this one forward."""
    feats = model.encode(vb)
    if not hands:
        return model.decode(vb, feats, None)
    inputs = [h.inputs(pose) for h, pose in zip(hands, poses)]
    preds = model.decode(vb, feats, inputs)
    learned = model.decode(vb, feats, [None] * len(hands)) if hop and any(q is not None for q in inputs) else None
    for b, h in enumerate(hands):
        out = learned[b].queries if learned is not None and inputs[b] is not None else preds[b].queries
        reseed = functools.partial(model.reseed, vb, feats, b=b)
        h.update(preds[b].layers[-1], out, poses[b], vb.point_to_voxel[b], reseed)
    return preds


@torch.no_grad()
def segment_sequence(
    model: OnlineSegmenter,
    scans: Iterable[tuple[np.ndarray, np.ndarray]],
    options: OnlineOptions | None = None,
    device: torch.device | str = "cpu",
) -> Iterator[np.ndarray]:
    """Yield (N,) int32 labels per scan of ``scans`` = ((N, 4) points in the sensor frame, (4, 4) pose),
    run with ``options`` (default: :class:`OnlineOptions`' defaults, ``infer``'s)."""
    options = options or OnlineOptions()
    if options.carry == "hop" and model.decoder.cfg.query_init != "learned":
        # FPS-seeded slots stand for other places on every scan: hop would renumber every object
        raise ValueError("carry 'hop' needs learned queries (train.decoder=unit); this model seeds them by FPS")
    device = torch.device(device)
    model.eval()
    labeler = ScanLabeler(options)
    hand = HandOver(model, options.reseed)
    for points, pose in scans:
        vb = model.batch([make_input(points, pose)], device)
        # every module call under the same autocast as training (bf16 on CUDA: carried queries are bf16)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            pred = forward_handing_over(model, vb, [hand], [pose], hop=options.carry == "hop")[0]
        logits = pred.layers[-1].detach().float()
        yield labeler.label(
            logits.argmax(1).cpu().numpy(),  # (M,) each voxel's query, copied off the device once
            vb.point_to_voxel[0].cpu().numpy(),
            to_frame(points[:, :3], pose),
            int(hand.ground),
            logits.cpu().numpy() if labeler.merge > 0 else None,
            vb.xyz.detach().cpu().double().numpy() if labeler.split > 0 else None,
            hand.dead,  # re-seeded on this scan (they owned none of it): new ids from the next
        )
