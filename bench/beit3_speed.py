"""Images/second of the BEiT-3 vision tower (+ retrieval head) on CPU with random weights.

Usage: python bench/beit3_speed.py [--variant beit3_base_patch16_224] [--threads 2] [--batch-sizes 1 32]
Times ``model(images)`` under ``torch.inference_mode`` in float32 on already-preprocessed random inputs
(no JPEG decode or resize), after one warm-up pass per batch size.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from roboeye.models.beit3 import create_model  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", default="beit3_base_patch16_224", help="model variant")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (pinned)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 32], help="batch sizes to time")
    parser.add_argument(
        "--min-seconds", type=float, default=3.0, help="time each batch size at least this long"
    )
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    model = create_model(args.variant, seed=0).eval()
    size = model.cfg.img_size
    params = sum(p.numel() for p in model.parameters())
    print(
        f"{args.variant}: {params / 1e6:.1f}M params, {size}px, float32, torch {torch.__version__}, "
        f"threads={torch.get_num_threads()}, cpu={platform.processor() or platform.machine()}"
    )
    with torch.inference_mode():
        for bs in args.batch_sizes:
            x = torch.randn(bs, 3, size, size)
            model(x)  # warm-up
            n, start = 0, time.perf_counter()
            while True:
                model(x)
                n += 1
                elapsed = time.perf_counter() - start
                if elapsed >= args.min_seconds:
                    break
            rate, ms = n * bs / elapsed, elapsed / n * 1000
            print(f"batch {bs:>3}: {rate:8.2f} images/s ({ms:.0f} ms/batch, {n} runs)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
