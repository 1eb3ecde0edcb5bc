"""The pseudo-label run's summary: what each stage produced, what it cost, and how good it is."""

from __future__ import annotations

from ..pipeline import Pipeline

STAGES = ("ground", "aggregate", "cluster", "link")


def stage_costs(pipe: Pipeline, name: str) -> dict:
    """Units, summed unit wall time and the largest worker peak RSS from a complete stage's manifest."""
    m = pipe.artifact(name).manifest() or {}
    timings = [u.get("timing", {}) for u in m.get("units", {}).values()]
    return {
        "units": m.get("n_units", 0),
        "unit_wall_s": round(sum(t.get("wall_s", 0.0) for t in timings), 2),
        "peak_rss_mb": max((t.get("worker_peak_rss_mb", 0.0) for t in timings), default=0.0),
    }


def pseudolabel_summary(pipe: Pipeline, scores: dict | None) -> dict:
    summaries = {n: (pipe.artifact(n).manifest() or {}).get("summary", {}) for n in STAGES}
    out = {
        "scans": summaries["ground"].get("n_scans"),
        "windows": summaries["aggregate"].get("n_windows"),
        "segments": summaries["cluster"].get("n_segments"),
        "tracks": summaries["link"].get("n_tracks"),
        "links": summaries["link"].get("n_links"),
        "stages": {n: stage_costs(pipe, n) for n in STAGES},
    }
    if scores:
        out["scores"] = {k: scores[k] for k in ("s_assoc_temp", "iou_star", "s_assoc", "n_gt")}
    return out
