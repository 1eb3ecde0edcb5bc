"""The training stage: the only package that imports torch.

OpenMP's wait policy is left to the user: torch's default (threads spin while waiting) is 2× faster
on an idle machine (tiny preset, single-scan step: 0.87 s spinning vs 1.71 s with
``OMP_WAIT_POLICY=PASSIVE``, 2 cores), but 5–10× slower as soon as another process wants the same
cores (docs/results/notes/benchmarks.md). On a shared machine set ``OMP_WAIT_POLICY=PASSIVE`` before
starting sft3d (the tests do).
"""

from __future__ import annotations


def device_problem(device: str) -> str | None:
    """Why ``device`` cannot run training or inference here (None: it can). Imports torch."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError) as err:
        return f"not a device ({err}); use cpu or cuda"
    if dev.type == "cpu":
        return None
    if dev.type != "cuda":
        return f"{dev.type} is not supported; use cpu or cuda"
    if not torch.cuda.is_available():
        build = (
            "a CPU-only build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}, but no GPU is visible"
        )
        return f"this torch {torch.__version__} is {build}; use --device cpu"
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        return f"no such GPU (this machine has {torch.cuda.device_count()})"
    return None
