"""Rasterizer benchmark: forward+backward time and peak memory of each backend on a realistic scene.

The scene imitates a trained 3DGS rather than a cube of random blobs: points sampled on the
surfaces of a small room (floor, walls, a sphere and a box) in front of the camera, kNN-initialised
scales (:meth:`~splatkit.gaussians.Gaussians.from_points`) made anisotropic, opacities spread over
(0, 1) with many nearly opaque, degree-3 SH and a change stream. Fixed seed.

Each (backend, size, count) is measured in a fresh subprocess (``--worker``) so its peak RSS is its
own: after a warm-up call (numba's JIT or cache load, torch's allocator) the kernel's peak-RSS
counter is reset (``/proc/self/clear_refs``) and the peak over the timed forward+backward calls is
read back from ``VmHWM``; ``rss_before`` is the resident size at the reset (interpreter, torch,
scene), so ``peak - rss_before`` is what the rasterizer itself needs.

FLOP-based limit
----------------
The work of the numba kernels is counted exactly per scene (:func:`pair_counts`): the
(pixel, Gaussian) pairs evaluated (inside the footprint, pixel not yet stopped in both streams) and
the pairs included per stream. Costs per pair, counting +, -, *, /, min and comparisons as one
flop and exp as 10 (a degree-5 polynomial plus range reduction):

* forward: 20 per evaluated pair (offset, power, exp) + ``4 + 2C + 1`` per included pair of the
  colour stream (``C = 4``: rgb + depth) and ``4 + 2E + 1`` of the extra stream (``E = 1``);
* backward: 20 per evaluated pair (recompute) + ``12 + 4C`` / ``12 + 4E`` per included pair
  + 15 per evaluated pair for the geometry gradient.

The limit is that count divided by 2 cores x the clock x 2 flop/cycle, the sustained rate of
branchy scalar code (one add and one mul port); the SIMD peak (AVX2/AVX-512 FMA, 32-64
flop/cycle) is printed too but is out of reach for per-pixel early termination without a vector
exp.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
import torch

from splatkit.cameras import Camera
from splatkit.gaussians import Gaussians

DESCRIPTION = "rasterizer forward+backward time and peak RSS, numba vs torch (fresh process per case)"

SIZES = ((240, 135), (480, 270))
COUNTS = (10_000, 30_000, 100_000)
BACKENDS = ("torch", "numba")


def _sample_room(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) points and (n, 3) colours on the surfaces of a room, sampled by area."""

    def plane(m, origin, u, v):
        a, b = rng.random((m, 1)), rng.random((m, 1))
        return np.asarray(origin) + a * np.asarray(u) + b * np.asarray(v)

    def sphere(m, centre, r):
        d = rng.normal(size=(m, 3))
        return np.asarray(centre) + r * d / np.linalg.norm(d, axis=1, keepdims=True)

    def box(m, lo, hi):
        lo, hi = np.asarray(lo), np.asarray(hi)
        p = lo + rng.random((m, 3)) * (hi - lo)
        axis = rng.integers(0, 3, m)
        side = rng.integers(0, 2, m)
        p[np.arange(m), axis] = np.where(side == 1, hi[axis], lo[axis])
        return p

    parts = [  # (area weight, sampler)
        (24.0, lambda m: plane(m, (-3, -2, 0), (6, 0, 0), (0, 5, 0))),  # floor
        (18.0, lambda m: plane(m, (-3, 3, 0), (6, 0, 0), (0, 0, 3))),  # back wall
        (15.0, lambda m: plane(m, (-3, -2, 0), (0, 5, 0), (0, 0, 3))),  # left wall
        (15.0, lambda m: plane(m, (3, -2, 0), (0, 5, 0), (0, 0, 3))),  # right wall
        (3.1, lambda m: sphere(m, (0.6, 0.8, 0.5), 0.5)),
        (3.0, lambda m: box(m, (-1.4, 0.2, 0.0), (-0.6, 1.0, 0.9))),
    ]
    weights = np.array([w for w, _ in parts])
    counts = rng.multinomial(n, weights / weights.sum())
    points = np.concatenate([f(m) for (_, f), m in zip(parts, counts)])
    checker = (np.floor(points[:, 0] * 2) + np.floor(points[:, 1] * 2) + np.floor(points[:, 2] * 2)) % 2
    colors = np.clip(0.25 + 0.5 * checker[:, None] * rng.random(3) + 0.15 * rng.random((n, 3)), 0, 1)
    return points, colors


def make_scene(n: int, width: int, height: int, *, seed: int = 0) -> tuple[Gaussians, Camera]:
    """A trained-looking scene of ``n`` Gaussians and a camera of the given size looking into it."""
    rng = np.random.default_rng(seed)
    points, colors = _sample_room(n, rng)
    g = Gaussians.from_points(points, colors, sh_degree=3)
    gen = torch.Generator().manual_seed(seed)
    g.log_scales += 0.4 * torch.randn(n, 3, generator=gen)  # anisotropic, as after training
    g.quats[:] = torch.randn(n, 4, generator=gen)
    g.opacity_logits[:] = 1.0 + 1.5 * torch.randn(n, generator=gen)
    g.sh_rest[:] = 0.05 * torch.randn(g.sh_rest.shape, generator=gen)
    g = g.with_change(0, value=0.0, opacity=0.2)
    assert g.change is not None and g.change_opacity_logits is not None
    g.change[:, 0] = 0.5 * torch.randn(n, generator=gen)
    g.change_opacity_logits[:] = -1.5 + torch.randn(n, generator=gen)
    camera = Camera.look_at((0.0, -1.8, 1.4), (0.0, 1.5, 0.9), width=width, height=height, fov_x_deg=70.0)
    return g, camera


# ----------------------------------------------------------------------------- one measurement
def _rss_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return -1


def _reset_peak_rss() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def render_step(gaussians: Gaussians, camera: Camera, backend: str, seed: int = 0) -> None:
    """One training-like step: render rgb + change stream, random-weighted loss, backward."""
    from splatkit.raster import change_stream, rasterize

    for t in gaussians.tensors().values():
        t.grad = None
    out = rasterize(gaussians, camera, extra={"change": change_stream(gaussians, camera)}, backend=backend)
    assert out.rgb is not None and out.alpha is not None and out.depth is not None  # rendered with rgb=True
    gen = torch.Generator().manual_seed(seed)
    terms = [out.rgb, out.alpha, out.depth, out.extra["change"], out.extra_alpha["change"]]
    # a sum of tensors (terms is not empty), never the start value 0
    loss = cast(torch.Tensor, sum((t * torch.rand(t.shape, generator=gen)).sum() for t in terms))
    loss.backward()


def measure(backend: str, width: int, height: int, n: int, repeats: int, warmup: int) -> dict:
    """Median / min forward+backward seconds and peak RSS of one case, in this process."""
    g, camera = make_scene(n, width, height)
    for t in g.tensors().values():
        t.requires_grad_(True)
    t0 = time.perf_counter()
    for _ in range(warmup):
        render_step(g, camera, backend)
    warm = time.perf_counter() - t0
    reset = _reset_peak_rss()
    rss_before = _rss_kib("VmRSS")
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        render_step(g, camera, backend, seed=i)
        times.append(time.perf_counter() - t0)
    peak = _rss_kib("VmHWM")  # since the reset, or since the start when it was refused
    return {
        "backend": backend,
        "width": width,
        "height": height,
        "gaussians": n,
        "repeats": repeats,
        "median_s": statistics.median(times),
        "min_s": min(times),
        "times_s": times,
        "warmup_s": warm,
        "peak_rss_mib": peak / 1024,
        "rss_before_mib": rss_before / 1024,
        "peak_over_before_mib": (peak - rss_before) / 1024,
        "peak_reset": reset,
    }


def _run_worker(backend, width, height, n, repeats, warmup, omp_wait_policy) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "splatkit.bench.raster",
        "--worker",
        backend,
        str(width),
        str(height),
        str(n),
        str(repeats),
        str(warmup),
    ]
    env = dict(os.environ)
    if omp_wait_policy != "inherit":
        env["OMP_WAIT_POLICY"] = omp_wait_policy
    done = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"benchmark worker {' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- work count
def pair_counts(width: int, height: int, n: int) -> dict:
    """Evaluated and included (pixel, Gaussian) pairs of the numba forward on the benchmark scene."""
    from numba import njit

    from splatkit.raster import camera_tensors, change_stream
    from splatkit.raster import numba_backend as nb
    from splatkit.raster.projection import bin_gaussians, project_gaussians

    @njit(cache=False)
    def count(m, cn, o, xo, footprints, boxes, gids, tr, tiles_x, width, height, span_min_width):
        # The forward kernel's walk (its box, row spans and stopping rules) with counters in
        # place of the compositing.
        evaluated = incl = x_incl = 0
        for t in range(len(tr) - 1):
            tx0, ty0, tw, th = nb._tile_origin(t, tiles_x, width, height)
            T, xT = np.ones(tw * th), np.ones(tw * th)
            done, x_done = np.zeros(tw * th, np.bool_), np.zeros(tw * th, np.bool_)
            for k in range(tr[t], tr[t + 1]):
                q = gids[k]
                a, b, c = cn[q, 0], cn[q, 1], cn[q, 2]
                y0, y1, bx0, bx1 = nb._tile_box(boxes, q, tx0, ty0, tw, th)
                for ly in range(y0, y1):
                    dy = ty0 + ly + 0.5 - m[q, 1]
                    x0, x1 = nb._row_span(footprints, q, m[q, 0], dy, tx0, bx0, bx1, span_min_width)
                    for lx in range(x0, x1):
                        p = ly * tw + lx
                        if done[p] and x_done[p]:
                            continue
                        evaluated += 1
                        dx = tx0 + lx + 0.5 - m[q, 0]
                        power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
                        if power > 0 or power < -4.5:
                            continue
                        for stream in range(2):
                            if done[p] if stream == 0 else x_done[p]:
                                continue
                            al = min(0.99, (o[q] if stream == 0 else xo[q]) * math.exp(power))
                            if al < 1 / 255:
                                continue
                            Tn = (T[p] if stream == 0 else xT[p]) * (1 - al)
                            if stream == 0:
                                if Tn < 1e-4:
                                    done[p] = True
                                else:
                                    T[p] = Tn
                                    incl += 1
                            else:
                                if Tn < 1e-4:
                                    x_done[p] = True
                                else:
                                    xT[p] = Tn
                                    x_incl += 1
        return evaluated, incl, x_incl

    g, camera = make_scene(n, width, height)
    with torch.no_grad():
        viewmat, K, _ = camera_tensors(camera, "cpu", torch.float64)
        p = project_gaussians(
            g.means.double(), g.quats.double(), g.scales.double(), viewmat, K, width, height
        )
        bins = bin_gaussians(p, width, height)
        xo = change_stream(g, camera).opacities.double()
    means2d, conics = p.means2d.numpy(), p.conics.numpy()
    opacities, x_opacities = g.opacities.double().numpy(), xo.numpy()
    footprints = np.empty((means2d.shape[0], 5))
    boxes = np.empty((means2d.shape[0], 4), np.int64)
    nb._footprints_kernel(means2d, conics, opacities, x_opacities, True, True, np.finfo(np.float64).eps,
                          footprints, boxes)
    evaluated, incl, x_incl = count(
        means2d,
        conics,
        opacities,
        x_opacities,
        footprints,
        boxes,
        bins.gaussian_ids.numpy(),
        bins.tile_ranges.numpy(),
        bins.tiles_x,
        width,
        height,
        nb.SPAN_MIN_WIDTH,
    )
    return {
        "intersections": int(len(bins.gaussian_ids)),
        "visible": int((p.radii > 0).sum()),
        "pairs_evaluated": int(evaluated),
        "pairs_included": int(incl),
        "pairs_included_extra": int(x_incl),
    }


def flop_estimate(counts: dict, channels: int = 4, extra_channels: int = 1) -> dict:
    """Forward+backward flops of the numba kernels from :func:`pair_counts` (see the module notes)."""
    ev, inc, x_inc = counts["pairs_evaluated"], counts["pairs_included"], counts["pairs_included_extra"]
    forward = 20 * ev + (5 + 2 * channels) * inc + (5 + 2 * extra_channels) * x_inc
    backward = 35 * ev + (12 + 4 * channels) * inc + (12 + 4 * extra_channels) * x_inc
    return {"flops_forward": forward, "flops_backward": backward, "flops": forward + backward}


def _clock_hz() -> float:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("cpu MHz"):
                    return float(line.split(":")[1]) * 1e6
    except OSError:
        pass
    return 3.0e9


# ----------------------------------------------------------------------------- benchmark
def bench_raster(
    sizes: Sequence[tuple[int, int]] = SIZES,
    counts: Sequence[int] = COUNTS,
    backends: Sequence[str] = BACKENDS,
    *,
    repeats: int = 7,
    torch_repeats: int = 2,
    cores: int = 2,
    omp_wait_policy: str = "PASSIVE",
    json_path: str | os.PathLike | None = None,
    command: str | None = None,
    progress: bool = False,
) -> dict:
    """Forward+backward time and peak RSS of each backend per (size, count), each case in a fresh process.

    Parameters
    ----------
    sizes : sequence of (int, int)
        Image sizes ``(width, height)``.
    counts : sequence of int
        Numbers of Gaussians.
    backends : sequence of str
        Rasterizer backends (``"torch"``, ``"numba"``).
    repeats : int
        Timed calls per case of the numba backend (after one warm-up call).
    torch_repeats : int
        Timed calls per case of the slow torch reference (no warm-up).
    cores : int
        Cores of the FLOP-based limit.
    omp_wait_policy : str
        ``OMP_WAIT_POLICY`` of the worker processes; ``"inherit"`` keeps this process's.
    json_path : path, optional
        Write the result here as JSON, and its Markdown table next to it (``.md``).
    command : str, optional
        The command line recorded in the result (default ``"splatkit bench raster"``).
    progress : bool
        Print the table header and one line per (size, count) as they are measured.

    Returns
    -------
    dict
        ``command``, the machine and load, versions, ``rows`` (one per size and count, with each
        backend's measurement, the pair counts, flops and limits), ``notes``, ``provenance``,
        ``git_commit`` and ``git_dirty``.
    """
    from splatkit.provenance import provenance

    sizes = [(int(w), int(h)) for w, h in sizes]
    counts, backends = [int(c) for c in counts], list(backends)
    params = {"sizes": [list(s) for s in sizes], "counts": counts, "backends": backends, "repeats": repeats,
              "torch_repeats": torch_repeats, "cores": cores, "omp_wait_policy": omp_wait_policy}
    clock = _clock_hz()
    rows = []
    load_at_start = os.getloadavg()
    header = (
        f"{'size':>9} {'N':>7} | "
        + " | ".join(f"{b + ' med s':>12} {'peak MiB':>9} {'+MiB':>7}" for b in backends)
        + (" | speed-up  mem ratio (+MiB)" if len(backends) == 2 else "")
        + " | 2-core limit s"
    )
    if progress:
        print(header)
        print("-" * len(header))
    for width, height in sizes:
        for n in counts:
            row: dict[str, Any] = {"width": width, "height": height, "gaussians": n}
            for backend in backends:
                reps = torch_repeats if backend == "torch" else repeats
                warmup = 0 if backend == "torch" else 1  # numba: JIT / cache load
                row[backend] = _run_worker(backend, width, height, n, reps, warmup, omp_wait_policy)
            work = pair_counts(width, height, n)
            row.update(work)
            row.update(flop_estimate(work))
            row["limit_scalar_s"] = row["flops"] / (cores * clock * 2)
            row["limit_simd_s"] = row["flops"] / (cores * clock * 32)
            if "torch" in row and "numba" in row:
                row["speedup"] = row["torch"]["median_s"] / row["numba"]["median_s"]
                row["peak_rss_ratio"] = row["numba"]["peak_rss_mib"] / row["torch"]["peak_rss_mib"]
                row["peak_over_before_ratio"] = row["numba"]["peak_over_before_mib"] / max(
                    row["torch"]["peak_over_before_mib"], 1e-9
                )
            rows.append(row)
            if progress:
                cells = " | ".join(
                    f"{row[b]['median_s']:12.4f} {row[b]['peak_rss_mib']:9.0f} "
                    f"{row[b]['peak_over_before_mib']:7.0f}"
                    for b in backends
                )
                extra = (
                    f" | {row['speedup']:7.1f}x  {row['peak_rss_ratio']:5.2f} "
                    f"({row['peak_over_before_ratio']:.3f})"
                    if "speedup" in row
                    else ""
                )
                print(f"{width:>4}x{height:<4} {n:>7} | {cells}{extra} | {row['limit_scalar_s']:.4f}", flush=True)
    prov = provenance(params)
    result = {
        "command": command or "splatkit bench raster",
        "cpu_count": os.cpu_count(),
        "clock_hz": clock,
        "cores_for_limit": cores,
        "omp_wait_policy": omp_wait_policy,
        "load_average_at_start": load_at_start,
        "load_average_at_end": os.getloadavg(),
        "torch": torch.__version__,
        "numba": _numba_version(),
        "rows": rows,
        "notes": "forward+backward of rasterize() with the change stream (the training step's render); "
        "median over repeats after one warm-up; each case in a fresh process; peak RSS is VmHWM "
        "after a reset past the warm-up, +MiB is peak minus the RSS at the reset.",
        "provenance": prov,
        "git_commit": prov["git_commit"],
        "git_dirty": prov["git_dirty"],
    }
    if json_path is not None:
        json_path = os.fspath(json_path)
        os.makedirs(os.path.dirname(os.path.abspath(json_path)), exist_ok=True)
        tmp = json_path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(result, f, indent=2)
        os.replace(tmp, json_path)
        with open(os.path.splitext(json_path)[0] + ".md", "w") as f:
            f.write(markdown(result))
    return result


def markdown(result: dict) -> str:
    """The JSON's table as Markdown (written next to it), with the command and the load."""
    rows = result["rows"]
    backends = [b for b in BACKENDS if rows and b in rows[0]]
    la0, la1 = result.get("load_average_at_start"), result["load_average_at_end"]
    lines = [
        "# Rasterizer forward+backward (rgb + depth + change stream)", "",
        f"Command: `{result['command']}`", "",
        f"torch {result['torch']}, numba {result['numba']}, {result['cpu_count']} CPUs; load average (1/5/15 min) "
        + (f"at start {', '.join(f'{v:.2f}' for v in la0)}, " if la0 else "")
        + f"at end {', '.join(f'{v:.2f}' for v in la1)}.", "",
        "| size | N | " + " | ".join(f"{b} median s | {b} peak MiB | {b} +MiB" for b in backends)
        + (" | speed-up | peak RSS ratio | +MiB ratio" if len(backends) == 2 else "") + " | 2-core scalar limit s |",
        "|---|---|" + "---|---|---|" * len(backends) + ("---|---|---|" if len(backends) == 2 else "") + "---|",
    ]
    for r in rows:
        cells = " | ".join(f"{r[b]['median_s']:.4f} | {r[b]['peak_rss_mib']:.0f} | {r[b]['peak_over_before_mib']:.0f}"
                           for b in backends)
        ratio = (f" | {r['speedup']:.1f}x | {r['peak_rss_ratio']:.2f} | {r['peak_over_before_ratio']:.3f}"
                 if "speedup" in r else "")
        lines.append(f"| {r['width']}x{r['height']} | {r['gaussians']} | {cells}{ratio} | {r['limit_scalar_s']:.4f} |")
    lines += ["", result["notes"]]
    return "\n".join(lines) + "\n"



def _numba_version() -> str:
    import numba

    return numba.__version__


if __name__ == "__main__":
    if len(sys.argv) == 8 and sys.argv[1] == "--worker":
        backend, w, h, n, repeats, warmup = sys.argv[2], *map(int, sys.argv[3:8])
        print(json.dumps(measure(backend, w, h, n, repeats, warmup)))
    else:
        raise SystemExit(
            "usage: python -m splatkit.bench.raster --worker BACKEND W H N REPEATS WARMUP "
            "(or: splatkit bench raster)"
        )
