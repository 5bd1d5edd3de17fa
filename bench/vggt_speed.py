"""Cost per query/reference pair of the VGGT matcher (aggregator + track head), random weights.

    python bench/vggt_speed.py                       # tiny config, CPU, 70 px
    python bench/vggt_speed.py --variant vggt_1b --device cuda --size 518 --pairs 16   # real size, GPU

Scores K pairs in one batched forward (as the ``vggt`` backend does) and reports seconds per pair
and per forward. bf16 autocast on CUDA unless ``--fp32``. Random weights (PyTorch init) give the
same cost as the real checkpoint.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from roboeye.models.vggt.builder import build_matcher, config_for  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", default="vggt_tiny", help="vggt_tiny (default) or vggt_1b")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--size", type=int, help="padded image side (default: the variant's img_size)")
    p.add_argument("--pairs", type=int, default=4, help="K pairs per forward")
    p.add_argument("--points", type=int, default=20, help="query keypoints N")
    p.add_argument("--repeats", type=int, default=5, help="timed forwards (after one warm-up)")
    p.add_argument("--threads", type=int, default=2, help="CPU threads")
    p.add_argument("--adapters", action="store_true", help="build with the 26 RoboEye adapters")
    p.add_argument("--fp32", action="store_true", help="no bf16 autocast on CUDA")
    a = p.parse_args(argv)
    if a.device.startswith("cuda") and not torch.cuda.is_available():
        print("CUDA requested but not available", file=sys.stderr)
        return 2
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    cfg = config_for(a.variant, adapters=a.adapters)
    size = a.size or cfg.aggregator.img_size
    model = build_matcher(cfg, device=a.device)
    dev = torch.device(a.device)
    images = torch.rand(a.pairs, 2, 3, size, size, device=dev)
    points = torch.rand(a.pairs, a.points, 2, device=dev) * (size - 1)
    amp = (
        torch.autocast("cuda", dtype=torch.bfloat16)
        if dev.type == "cuda" and not a.fp32
        else contextlib.nullcontext()
    )

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize()

    with torch.no_grad(), amp:
        model(images, points)  # warm-up
        sync()
        times = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            model(images, points)
            sync()
            times.append(time.perf_counter() - t0)
    best, median = min(times), sorted(times)[len(times) // 2]
    report = {
        "variant": a.variant,
        "device": str(dev) if dev.type == "cpu" else torch.cuda.get_device_name(dev),
        "threads": a.threads,
        "size": size,
        "pairs_per_forward": a.pairs,
        "points": a.points,
        "adapters": a.adapters,
        "precision": "bf16 autocast" if dev.type == "cuda" and not a.fp32 else "fp32",
        "forward_s_median": round(median, 5),
        "forward_s_best": round(best, 5),
        "per_pair_s_median": round(median / a.pairs, 5),
        "per_pair_s_best": round(best / a.pairs, 5),
    }
    if dev.type == "cuda":
        report["peak_mem_gib"] = round(torch.cuda.max_memory_allocated(dev) / 2**30, 2)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
