"""Windows of consecutive scans over a sequence, as the reference cuts them."""

from __future__ import annotations


def window_bounds(n_scans: int, window: int, stride: int) -> list[tuple[int, int]]:
    """[start, end) scan index ranges: starts every ``stride`` scans; the window that reaches the end
    of the sequence is the last one (it may be shorter)."""
    if window < 1 or stride < 1:
        raise ValueError("window and stride must be at least 1")
    out = []
    start = 0
    while start < n_scans:
        end = min(start + window, n_scans)
        out.append((start, end))
        if end == n_scans:
            break
        start += stride
    return out


def nearest_window(bounds: list[tuple[int, int]], scan_index: int) -> int:
    """The window whose centre is nearest to the scan (ties: the earlier window)."""
    best, best_d = -1, float("inf")
    for k, (s, e) in enumerate(bounds):
        if s <= scan_index < e:
            d = abs(scan_index - (s + e - 1) / 2)
            if d < best_d:
                best, best_d = k, d
    return best
