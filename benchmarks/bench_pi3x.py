"""Benchmark: one window through the full-size Pi3X and Glob3R matching head (random weights).

Measures wall time and peak memory of (1) the Pi3X pass on N frames, (2) the matching head's
per-window features, (3) warps from K keyframes to every other frame. On CUDA it runs under
bfloat16 autocast (heads in float32) and reports ``torch.cuda.max_memory_allocated``; on CPU it
runs float32 and reports the process's peak resident memory (weights included). Prints a table
and the ratio of each stage to the backbone pass measured in the same run.

    python benchmarks/bench_pi3x.py                 # 20 frames, 518 x 392, 1 keyframe
    python benchmarks/bench_pi3x.py --device cuda --keyframes 2
"""

from __future__ import annotations

import argparse
import resource
import time
from contextlib import nullcontext

import torch

from glob3r_ns.models.matching_head import MatchingHead
from glob3r_ns.models.pi3x import Pi3X


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_gib(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**30
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="frames in the window")
    parser.add_argument("--width", type=int, default=518, help="input width (multiple of 14)")
    parser.add_argument("--height", type=int, default=392, help="input height (multiple of 14)")
    parser.add_argument("--keyframes", type=int, default=1, help="reference frames warped to all others")
    parser.add_argument("--pair-chunk", type=int, default=4, help="pairs decoded at once")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    backbone = Pi3X().to(device).eval()
    head = MatchingHead().to(device).eval()
    build = time.perf_counter() - t0
    n_bb = sum(p.numel() for p in backbone.parameters()) / 1e6
    n_hd = sum(p.numel() for p in head.parameters()) / 1e6
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else nullcontext()
    x = torch.rand(1, args.frames, 3, args.height, args.width, device=device)
    rows = []
    with torch.inference_mode(), autocast:
        if device.type == "cuda":  # warm-up of kernels, not timed
            backbone(x[:, :2])
            torch.cuda.reset_peak_memory_stats(device)
        _sync(device)
        t = time.perf_counter()
        out = backbone(x)
        _sync(device)
        rows.append(("Pi3X pass", time.perf_counter() - t, _peak_gib(device)))
        t = time.perf_counter()
        feats = head.features(out.tokens, out.encoder_layers, x[0], out.grid)
        _sync(device)
        rows.append(("head features", time.perf_counter() - t, _peak_gib(device)))
        pairs = [(k, f) for k in range(args.keyframes) for f in range(args.frames) if f != k]
        t = time.perf_counter()
        for s in range(0, len(pairs), args.pair_chunk):
            chunk = pairs[s : s + args.pair_chunk]
            ref = torch.tensor([a for a, _ in chunk], device=device)
            tgt = torch.tensor([b for _, b in chunk], device=device)
            pred = head.match(feats, ref, tgt)
            del pred
        _sync(device)
        rows.append((f"warps {len(pairs)} pairs", time.perf_counter() - t, _peak_gib(device)))
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({args.threads} threads)"
    print(
        f"device: {name}; window {args.frames} x {args.width}x{args.height}; "
        f"Pi3X {n_bb:.0f}M params, matching head {n_hd:.0f}M params; build {build:.1f} s"
    )
    print(f"{'stage':<20} {'time [s]':>10} {'peak mem [GiB]':>15} {'x Pi3X':>8}")
    base = rows[0][1]
    for label, sec, mem in rows:
        print(f"{label:<20} {sec:>10.2f} {mem:>15.2f} {sec / base:>8.2f}")
    total = sum(r[1] for r in rows)
    print(f"{'total':<20} {total:>10.2f} {max(r[2] for r in rows):>15.2f} {total / base:>8.2f}")


if __name__ == "__main__":
    main()
