"""Diagnostic: the compositing forward with the pixels of a tile row as SIMD lanes, against the scalar kernel.

The numba forward (:mod:`splatkit.raster.numba_backend`) walks each Gaussian's footprint pixel by pixel
with branches. This prototype composites the main stream of one Gaussian over a window of 8 pixels of
a tile row (16 for a box wider than 8) with no branch in the lane loop, so LLVM vectorises it (AVX2:
8 float32 / 4 float64 lanes): masks instead of tests, a polynomial ``exp`` instead of libm's (a call
does not vectorise), the per-tile state in one array indexed by unsigned integers (a signed index
gets numba's negative-index fix-up, which stops the vectoriser). It leaves out the extra stream and
the saved state of the backward, which only favours it. Both kernels read the same packed inputs
(:func:`splatkit.raster.numba_backend._prepare`) of a trained model's views.

    python benchmarks/scripts/vector_forward.py runs/coarse_steps/full/cache/reference.ply \
        --json benchmarks/results/diagnostics/vector_forward.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numba
import numpy as np
import torch
from numba import njit, prange

import splatkit.raster.numba_backend as nb
from splatkit.change import train_views
from splatkit.datasets.paslcd import load_instance
from splatkit.gaussians import Gaussians
from splatkit.provenance import provenance
from splatkit.raster import camera_tensors

LOG2E, LN2_HI, LN2_LO = np.float32(1.4426950408889634), np.float32(0.693359375), np.float32(-2.12194440e-4)


@njit(inline="always")
def _exp(x):
    """exp of float32 ``x`` in [-4.5, 0]: Cody-Waite reduction, degree-6 polynomial, 2^-n from n's bits."""
    n = np.floor(x * LOG2E + np.float32(0.5))
    r = x - n * LN2_HI - n * LN2_LO
    p = np.float32(1.0) + r * (np.float32(1.0) + r * (np.float32(0.5) + r * (np.float32(1 / 6) + r * (
        np.float32(1 / 24) + r * (np.float32(1 / 120) + r * np.float32(1 / 720))))))
    m = np.int32(-n)
    return p * ((np.float32(1.0) - np.float32(0.5) * np.float32(m & 1))
                * (np.float32(1.0) - np.float32(0.375) * np.float32(m & 2))
                * (np.float32(1.0) - np.float32(0.234375) * np.float32(m & 4)))


@njit(parallel=True, error_model="numpy", boundscheck=False)
def vector_forward(means2d, conics, opacities, colors, gids, tile_ranges, tiles_x, width, height, boxes, image,
                   alpha):
    """Main-stream image and alpha of every tile (float64 outputs), the lanes of a row window vectorised."""
    half, power_min = np.float32(0.5), np.float32(-4.5)
    alpha_max, alpha_min, t_min, one = np.float32(0.99), np.float32(1.0 / 255.0), np.float32(1e-4), np.float32(1.0)
    n = np.uint64(256)  # state layout: T, three colour sums, alpha sum, live flag; 256 pixels each
    for tile in prange(tile_ranges.shape[0] - 1):
        start, end = tile_ranges[tile], tile_ranges[tile + 1]
        tx0, ty0 = (tile % tiles_x) * 16, (tile // tiles_x) * 16
        tw, th = min(16, width - tx0), min(16, height - ty0)
        state = np.zeros(6 * 256 + 16)
        pix_x = np.empty(32, np.float32)
        for lane in range(32):
            pix_x[lane] = np.float32(tx0 + lane) + half
        for p in range(256):
            state[p] = 1.0
        for ly in range(th):
            for lx in range(tw):
                state[5 * 256 + ly * 16 + lx] = 1.0
        running = tw * th
        for k in range(start, end):
            if running == 0:
                break
            g = gids[k]
            mx, my, a, b, c, o = means2d[g, 0], means2d[g, 1], conics[g, 0], conics[g, 1], conics[g, 2], opacities[g]
            c0, c1, c2 = np.float64(colors[g, 0]), np.float64(colors[g, 1]), np.float64(colors[g, 2])
            y0, y1 = max(0, boxes[g, 2] - ty0), min(th, boxes[g, 3] - ty0)
            x0, x1 = max(0, boxes[g, 0] - tx0), min(tw, boxes[g, 1] - tx0)
            lanes = 8 if x1 - x0 <= 8 else 16
            if lanes == 16:
                x0 = 0
            for ly in range(y0, y1):
                dy = np.float32(ty0 + ly) + half - my
                row = np.uint64(ly * 16 + x0)
                stopped = 0
                for lane in range(lanes):
                    i = row + np.uint64(lane)
                    t, live = state[i], state[np.uint64(5) * n + i]
                    dx = pix_x[np.uint64(x0) + np.uint64(lane)] - mx
                    power = -half * (a * dx * dx + c * dy * dy) - b * dx * dy
                    al = min(alpha_max, o * _exp(min(max(power, power_min), np.float32(0.0))))
                    ok = (power <= 0) & (power >= power_min) & (al >= alpha_min) & (live > 0) & (x0 + lane < x1)
                    t_new = t * np.float64(one - al)
                    stop = ok & (np.float32(t_new) < t_min)
                    use = np.float64(ok & ~stop)
                    w = np.float64(al) * t * use
                    state[n + i] += w * c0
                    state[np.uint64(2) * n + i] += w * c1
                    state[np.uint64(3) * n + i] += w * c2
                    state[np.uint64(4) * n + i] += w
                    state[i] = t_new * use + t * (1.0 - use)
                    state[np.uint64(5) * n + i] = live * (1.0 - np.float64(stop))
                    stopped += np.int64(stop)
                running -= stopped
        for ly in range(th):
            for lx in range(tw):
                p = ly * 16 + lx
                for ch in range(3):
                    image[ty0 + ly, tx0 + lx, ch] = state[(ch + 1) * 256 + p]
                alpha[ty0 + ly, tx0 + lx] = state[4 * 256 + p]


def _cases(model: Gaussians, instance_dir: str, n_views: int):
    views = train_views(load_instance(instance_dir).reference)[:n_views]
    cases = []
    n = len(model)
    for view in views:
        cam = view.camera
        viewmat, K, center = camera_tensors(cam, model.device, model.means.dtype)
        with torch.no_grad():
            p = nb.project_gaussians(model.means, model.quats, model.scales, viewmat, K, cam.width, cam.height)
            colors = nb.sh_colors(3, model.sh_dc, model.sh_rest, model.means, center)
            bins = nb.bin_gaussians(p, cam.width, cam.height)
            _, arrays, _, _, common = nb._prepare(p.means2d, p.conics, model.opacities, colors, torch.zeros(n),
                                                  torch.zeros(n, 0), bins.gaussian_ids, bins.tile_ranges,
                                                  bins.tiles_x, cam.width, cam.height, True, False, np.zeros(3))
        cases.append((cam.width, cam.height, arrays, common))
    return cases


def _scalar(case):
    width, height, arrays, common = case
    outs = (np.empty((height, width, 3), np.float32), np.empty((height, width), np.float32),
            np.zeros((height, width, 0), np.float32), np.zeros((height, width), np.float32),
            np.empty((height, width)), np.ones((height, width)), np.empty((height, width), np.int32),
            np.zeros((height, width), np.int32))
    with numba.parallel_chunksize(1):
        nb._forward_kernel(*arrays, *common, False, np.empty(0, np.float32), False, np.zeros(0), *outs)
    return outs[0], outs[1]


def _vector(case):
    width, height, arrays, common = case
    image, alpha = np.empty((height, width, 3)), np.empty((height, width))
    with numba.parallel_chunksize(1):
        vector_forward(arrays[0], arrays[1], arrays[2], arrays[3], common[2], common[3], common[4], width, height,
                       common[10], image, alpha)
    return image, alpha


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("model", help="a trained 3DGS_ref PLY")
    parser.add_argument("--instance", default="datasets/synth-paslcd/Cantina/Instance_1")
    parser.add_argument("--views", type=int, default=6)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", default="benchmarks/results/diagnostics/vector_forward.json")
    args = parser.parse_args()
    prov = provenance()
    cases = _cases(Gaussians.load_ply(args.model), args.instance, args.views)
    difference = max(float(np.abs(_scalar(c)[0] - _vector(c)[0]).max()) for c in cases)  # also compiles both
    rows = []
    for threads in (1, numba.config.NUMBA_NUM_THREADS):
        numba.set_num_threads(threads)
        times: dict[str, list[float]] = {"scalar": [], "vector": []}
        for _ in range(args.rounds):
            for name, kernel in (("scalar", _scalar), ("vector", _vector)):
                for case in cases:
                    start = time.perf_counter()
                    kernel(case)
                    times[name].append(time.perf_counter() - start)
        medians = {name: 1e3 * statistics.median(v) for name, v in times.items()}
        rows.append({"threads": threads, "scalar_ms": medians["scalar"], "vector_ms": medians["vector"],
                     "speed_up": medians["scalar"] / medians["vector"]})
    doc = {"model": args.model, "instance": args.instance, "views": args.views, "rounds": args.rounds,
           "max_abs_image_difference": difference, "rows": rows, "provenance": prov}
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2, default=str))
    lines = [f"# Compositing forward, SIMD lanes against the scalar kernel ({args.views} views of {args.instance})",
             "", f"`python benchmarks/scripts/vector_forward.py {args.model}` at {prov['git_commit'][:12]}"
             f"{' (dirty)' if prov['git_dirty'] else ''}; the main stream only, no state saved for a backward; "
             f"medians over {args.rounds} alternating rounds. Largest image difference: {difference:.1e}.", "",
             "| threads | scalar kernel | SIMD lanes | speed-up |", "|---:|---:|---:|---:|"]
    lines += [f"| {r['threads']} | {r['scalar_ms']:.2f} ms | {r['vector_ms']:.2f} ms | {r['speed_up']:.2f}x |"
              for r in rows]
    path.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
