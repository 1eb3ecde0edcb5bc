"""What trusting a trained model costs per read: the checks every read of a model folder makes
(config.json validated, its sections' digest, the weights' size and sha256, shapes, finite values),
the store's own check of the train unit (blake2b of every file), and a checkpoint's digest on write
and on resume, for the tiny and the paper-sized model (fresh weights: the cost does not depend on
their values).

    python benchmarks/trust.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time
from pathlib import Path


def best_of(fn, repeat: int) -> float:
    """Median seconds of ``repeat`` calls (after one warm-up call)."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()

    import torch

    from sft3d.pipeline.digests import digest_files
    from sft3d.train.loop import read_checkpoint, write_checkpoint
    from sft3d.train.model import MODEL_PRESETS, build_model
    from sft3d.train.modelfile import WEIGHTS, load_model, read_model_config, save_model

    print(f"# {platform.node()}, {platform.processor() or platform.machine()}, torch {torch.__version__}")
    print(
        "| model | weights MB | config + sha256 (every read) | + build, shapes, finite (load_model) | "
        "store unit blake2b (export, infer, train) | checkpoint write with digest (plain torch.save) | checkpoint read + digest check |"
    )
    print("|---|---|---|---|---|---|---|")
    for preset in ("tiny", "paper"):
        model = build_model(MODEL_PRESETS[preset])
        opt = torch.optim.AdamW(model.parameters())
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp) / "model"
            save_model(model, d, {"preset": preset})
            mb = (d / WEIGHTS).stat().st_size / 1e6
            t_check = best_of(lambda: read_model_config(d), args.repeat)
            t_load = best_of(lambda: load_model(d), args.repeat)
            t_unit = best_of(lambda: digest_files(d), args.repeat)
            state = {"model": model.state_dict(), "optimizer": opt.state_dict(), "step": 1}
            ckpt = Path(tmp) / "checkpoint.pt"
            t_wr = best_of(lambda: write_checkpoint(ckpt, state), args.repeat)
            t_plain = best_of(lambda: torch.save(state, Path(tmp) / "plain.pt"), args.repeat)
            t_rd = best_of(lambda: read_checkpoint(ckpt), args.repeat)
        print(
            f"| {preset} | {mb:.1f} | {t_check * 1e3:.1f} ms | {t_load * 1e3:.0f} ms | {t_unit * 1e3:.1f} ms | "
            f"{t_wr * 1e3:.0f} ms (plain torch.save {t_plain * 1e3:.0f} ms) | {t_rd * 1e3:.0f} ms |"
        )


if __name__ == "__main__":
    main()
