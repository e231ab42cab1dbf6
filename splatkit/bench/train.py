"""Training-step benchmark: per-step time breakdown of :func:`splatkit.train.fit` on a synthetic instance.

Two measurements per Gaussian count, each for the current code ("after") and an emulation of the
code before the step was optimised ("before": kornia's SSIM, the torch tile binning, the per-call
``check_finite``, Adam's for-loop implementation, torch's default thread count):

* ``fit``: wall time per step of the real :func:`~splatkit.train.fit` (densification off, so the
  count stays fixed; the full SH degree, as in the late steps of a run), median over repeats;
* ``stages``: one step cut into stages at detached leaves, so each forward and each backward is
  timed on its own: ``check_finite``, ``project`` (EWA projection, fwd), ``sh`` (colours, fwd),
  ``bin``, ``composite`` fwd/bwd (numba), ``loss`` fwd/bwd (L1 + D-SSIM), ``project_sh_bwd``
  (autograd through projection and SH), ``adam``, ``densify_stats``. Medians over the steps.

The "before" emulation swaps those pieces back in by patching module attributes for the duration
of the measurement (see :func:`_baseline`); everything else is the same code. ``baseline`` measures
the code of a git revision beside the current code: each code's ``bench train`` runs in a fresh
child process (the revision's from a temporary worktree), alternating for ``rounds`` rounds; the
table then gives the median of each code's rounds and the speed-up per count.

The model: the instance's SfM points, jittered copies up to the requested count, kNN scales
(:meth:`~splatkit.gaussians.Gaussians.from_points`) and opacities spread over (0, 1) like a
trained 3DGS; ``model`` (``--model``) takes a trained PLY instead.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numba
import numpy as np
import torch

DEFAULT_INSTANCE = "datasets/synth-paslcd/Cantina/Instance_1"
#: Gaussian counts measured by default.
DEFAULT_COUNTS = (30_000, 80_000)
#: Code versions compared: the emulated pre-optimisation code and the current one.
MODES = ("before", "after")


def _model(instance, n: int, seed: int = 0):
    from splatkit.gaussians import Gaussians

    rng = np.random.default_rng(seed)
    pts, cols = instance.points, instance.colors
    idx = rng.integers(0, len(pts), n)
    spread = np.linalg.norm(pts.max(0) - pts.min(0)) * 2e-3
    points = pts[idx] + rng.normal(0.0, spread, (n, 3))
    g = Gaussians.from_points(points, None if cols is None else cols[idx], sh_degree=3)
    logits = torch.from_numpy(rng.normal(1.0, 2.0, n).astype(np.float32))
    sh_rest = torch.from_numpy(0.05 * rng.normal(size=tuple(g.sh_rest.shape)).astype(np.float32))
    return replace(g, opacity_logits=logits, sh_rest=sh_rest)


@contextmanager
def _baseline():
    """Swap in the pre-optimisation pieces (module attributes), restoring them afterwards."""
    import kornia

    import splatkit.train as train
    from splatkit.raster import numba_backend

    def kornia_loss(pred, target, lambda_dssim=0.2):
        l1 = (pred - target).abs().mean()
        ssim = kornia.metrics.ssim(pred[None], target[None], 11).mean()
        return (1.0 - lambda_dssim) * l1 + lambda_dssim * (1.0 - ssim)

    def checked_rasterize(*args, **kwargs):
        kwargs["check_finite"] = True
        return rasterize(*args, **kwargs)

    rasterize = train.rasterize
    hooks = ("bin_gaussians", "project_gaussians", "sh_colors")  # the front door falls back to torch
    saved_hooks = {h: getattr(numba_backend, h) for h in hooks if hasattr(numba_backend, h)}
    saved = (train.photometric_loss, train._FUSED_ADAM, train.rasterize, os.environ.get("SPLATKIT_TRAIN_TORCH_THREADS"))
    train.photometric_loss, train._FUSED_ADAM, train.rasterize = kornia_loss, False, checked_rasterize
    for h in saved_hooks:
        delattr(numba_backend, h)
    os.environ["SPLATKIT_TRAIN_TORCH_THREADS"] = "0"
    try:
        yield kornia_loss
    finally:
        train.photometric_loss, train._FUSED_ADAM, train.rasterize, env = saved
        for h, f in saved_hooks.items():
            setattr(numba_backend, h, f)
        if env is None:
            os.environ.pop("SPLATKIT_TRAIN_TORCH_THREADS", None)
        else:
            os.environ["SPLATKIT_TRAIN_TORCH_THREADS"] = env


@contextmanager
def _mode(mode: str):
    if mode == "before":
        with _baseline():
            yield
    else:
        yield


def _fit_ms(g, views, cfg, extent, steps, repeats) -> list[float]:
    from splatkit.train import fit

    fit(g, views, replace(cfg, iterations=2), extent=extent, progress=False)  # JIT / caches
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fit(g, views, replace(cfg, iterations=steps), extent=extent, progress=False)
        out.append((time.perf_counter() - t0) / steps * 1e3)
    return out


def _stages(g, views, cfg, extent, steps) -> dict[str, float]:
    """Median ms of each stage of a step, cut at detached leaves (see the module docstring)."""
    import splatkit.train as train
    from splatkit.densify import DensifyStats
    from splatkit.raster import camera_tensors, change_stream, numba_backend, view_directions
    from splatkit.raster.projection import bin_gaussians, project_gaussians
    from splatkit.raster.sh import eval_sh

    threads = train._training_threads(cfg.backend, g.device)
    times: dict[str, list[float]] = {}
    with train.torch_threads(threads):
        opt = train.Optimiser(g, cfg, extent)
        stats = DensifyStats(len(g))
        bg = torch.tensor(cfg.background)
        binner = getattr(numba_backend, "bin_gaussians", bin_gaussians)
        for step in range(steps + 2):
            view = views[step % len(views)]
            cam = view.camera
            t: dict[str, float] = {}

            def tick(name, t0, t=t):
                now = time.perf_counter()
                t[name] = (now - t0) * 1e3
                return now

            gs = opt.gaussians
            use_change = gs.has_change and view.change_target is not None
            t0 = time.perf_counter()
            if train.rasterize.__name__ == "checked_rasterize":  # the baseline checks every call
                gs.check_finite()
            t0 = tick("check_finite", t0)
            viewmat, K, center = camera_tensors(cam, gs.device, gs.means.dtype)
            project = getattr(numba_backend, "project_gaussians", project_gaussians)
            p = project(gs.means, gs.quats, gs.scales, viewmat, K, cam.width, cam.height)
            opac = gs.opacities
            t0 = tick("project", t0)
            if hasattr(numba_backend, "sh_colors"):
                colors = numba_backend.sh_colors(3, gs.sh_dc, gs.sh_rest, gs.means, center)
            else:
                colors = eval_sh(3, gs.sh, view_directions(gs.means, center))
            stream = change_stream(gs, cam) if use_change else None
            t0 = tick("sh", t0)
            bins = binner(p, cam.width, cam.height)
            t0 = tick("bin", t0)
            heads = [p.means2d, p.conics, colors, opac]
            if stream is not None:
                heads += [stream.values, stream.opacities]
            leaves = [h.detach().requires_grad_() for h in heads]
            m2, con, col, op = leaves[:4]
            xv, xo = (leaves[4], leaves[5]) if stream is not None else (None, None)
            # As fit renders: the colour channels without the depth channel (rasterize(depth=False)).
            image, _, x_image, _ = numba_backend.composite(m2, con, op, col, bins, cam.width, cam.height, bg,
                                                           xv, xo)
            rgb = image.permute(2, 0, 1)
            t0 = tick("composite_fwd", t0)
            rgb_l = rgb.detach().requires_grad_()
            loss = train.photometric_loss(rgb_l, view.image, cfg.lambda_dssim)
            if x_image is not None:
                x_l = x_image.detach().permute(2, 0, 1).requires_grad_()
                loss = loss + train.photometric_loss(x_l, view.change_target[None], cfg.lambda_dssim)
            t0 = tick("loss_fwd", t0)
            loss.backward()
            t0 = tick("loss_bwd", t0)
            outs, grads = [rgb], [rgb_l.grad]
            if x_image is not None:
                outs.append(x_image.permute(2, 0, 1))
                grads.append(x_l.grad)
            torch.autograd.backward(outs, grads)
            t0 = tick("composite_bwd", t0)
            torch.autograd.backward(heads, [leaf.grad for leaf in leaves])
            t0 = tick("project_sh_bwd", t0)
            assert m2.grad is not None  # a leaf of the loss: set by the backward pass
            stats.add(m2.grad, p.radii, cam.width, cam.height)
            t0 = tick("densify_stats", t0)
            opt.adam.step()
            opt.adam.zero_grad(set_to_none=True)
            tick("adam", t0)
            if step >= 2:  # warm-up
                for k, v in t.items():
                    times.setdefault(k, []).append(v)
    out = {k: statistics.median(v) for k, v in times.items()}
    out["total"] = sum(out.values())
    return out


def bench_train(instance: str | os.PathLike = DEFAULT_INSTANCE, counts: Sequence[int] = DEFAULT_COUNTS, *,
                steps: int = 20, repeats: int = 3, modes: Sequence[str] = MODES, model: str | os.PathLike | None = None,
                change: bool = False, out: str | os.PathLike | None = None, command: str | None = None,
                progress: bool = False, baseline: str | None = None, rounds: int = 2,
                downscale: float = 1.0) -> dict[str, Any]:
    """Time ``fit`` and its stages per step for each Gaussian count and code mode.

    Parameters
    ----------
    instance : path
        A PASLCD-layout instance (its reference views and SfM points).
    counts : sequence of int
        Gaussian counts of the synthetic model (one row per count and mode).
    steps : int
        Steps per measurement.
    repeats : int
        ``fit`` timings per case (the median is reported).
    modes : sequence of str
        ``"before"`` (the emulated pre-optimisation code, :func:`_baseline`) and / or ``"after"``.
    model : path, optional
        A trained PLY instead of the synthetic model (then ``counts`` only sets the number of rows).
    change : bool
        Train with the change stream (stage 3) instead of the reference stage.
    out : path, optional
        Output stem: ``.json`` (meta, results, provenance of the training configuration) and ``.md``.
    command : str, optional
        The command line recorded in ``meta`` and the Markdown.
    progress : bool
        Print one line per row.
    baseline : str, optional
        A git revision to measure beside the current code (``modes`` is then ``("after",)`` for both):
        rows get ``mode`` ``"current"`` or ``"baseline <commit>"`` and ``round``, and ``speed_ups``
        the median ratios per count.
    rounds : int
        With ``baseline``: rounds of the two codes in alternating order (>= 1).
    downscale : float
        Load the views at ``1 / downscale`` of their size (as ``splatkit detect --downscale``; 2 for the
        suite's 120x68). The compositing threads are numba's (``NUMBA_NUM_THREADS=1`` for a Ray task's
        one thread), recorded in ``meta``.

    Returns
    -------
    dict
        ``meta``, ``results`` (one dict per count, mode and round), ``provenance``, ``git_commit``,
        ``git_dirty``; with ``baseline`` also ``baseline`` (revision, commit) and ``speed_ups``.
    """
    from splatkit.change import DetectConfig, reference_extent, train_views
    from splatkit.datasets.paslcd import load_instance
    from splatkit.gaussians import Gaussians
    from splatkit.provenance import provenance

    if baseline is not None:
        return _against_baseline(instance, counts, steps=steps, repeats=repeats, model=model, change=change, out=out,
                                 command=command, progress=progress, rev=baseline, rounds=rounds, downscale=downscale)
    loaded = load_instance(instance, downscale=downscale)
    views = train_views(loaded.reference)
    stage = "change" if change else "reference"
    cfg = replace(DetectConfig().resolved(loaded).train_config(stage), densify=False, sh_degree_start=3)
    extent = reference_extent(loaded)
    results = []
    for n in counts:
        g = Gaussians.load_ply(model) if model else _model(loaded, n)
        if change:
            g = g.with_change(0, value=0.5, opacity=0.1)
            rng = np.random.default_rng(0)
            for v in views:
                assert v.image is not None  # train_views loads the images
                v.change_target = torch.from_numpy((rng.random(v.image.shape[1:]) > 0.9).astype(np.float32))
        for mode in modes:
            with _mode(mode):
                load0 = os.getloadavg()[0]
                fit_ms = _fit_ms(g, views, cfg, extent, steps, repeats)
                stages = _stages(g, views, cfg, extent, steps)
                load1 = os.getloadavg()[0]
            row = {"n": len(g), "mode": mode, "fit_ms_per_step": statistics.median(fit_ms), "fit_ms_all": fit_ms,
                   "stages_ms": stages, "loadavg_1min": [load0, load1]}
            results.append(row)
            if progress:
                print(f"N={len(g):>6} {mode:>6}: fit {row['fit_ms_per_step']:7.1f} ms/step  "
                      + " ".join(f"{k}={v:.1f}" for k, v in stages.items()), flush=True)
    meta = {
        "command": command,
        "instance": str(instance), "size": list(loaded.reference[0].camera.size), "stage": stage,
        "torch": torch.__version__, "cpus": os.cpu_count(), "downscale": downscale,
        "numba_threads": numba.get_num_threads(),
    }
    prov = provenance(cfg)
    doc = {"meta": meta, "results": results, "provenance": prov, "git_commit": prov["git_commit"],
           "git_dirty": prov["git_dirty"]}
    if out is not None:
        stem = Path(out)
        stem.parent.mkdir(parents=True, exist_ok=True)
        stem.with_suffix(".json").write_text(json.dumps(doc, indent=2, default=str))
        stem.with_suffix(".md").write_text(markdown(meta, results))
    return doc


def _against_baseline(instance, counts, *, steps, repeats, model, change, out, command, progress, rev: str,
                      rounds: int, downscale: float) -> dict[str, Any]:
    """:func:`bench_train` of the current code and of revision ``rev``, ``rounds`` times in alternating order."""
    import tempfile

    from splatkit.bench.baseline import REPO, checkout, run_cli
    from splatkit.errors import ConfigError

    if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 1:
        raise ConfigError(f"bench train: rounds must be an integer >= 1; got {rounds!r}")
    argv = ["bench", "train", "--instance", str(Path(instance).resolve()), "--counts", *map(str, counts),
            "--steps", str(steps), "--repeats", str(repeats), "--modes", "after",
            *(["--model", str(Path(model).resolve())] if model else []), *(["--change"] if change else []),
            # only where asked for: a revision older than the option takes the rest
            *(["--downscale", str(downscale)] if downscale != 1 else [])]
    results: list[dict] = []
    doc: dict[str, Any] = {}
    with checkout(rev) as (tree, commit), tempfile.TemporaryDirectory() as tmp:
        code = f"baseline {commit[:12]}"
        for r in range(rounds):
            for which in ("current", code) if r % 2 == 0 else (code, "current"):
                # Both codes in fresh processes alike: the same start-up, threads and memory state.
                stem = Path(tmp) / f"round{r}_{'current' if which == 'current' else 'baseline'}"
                run_cli(REPO if which == "current" else tree, [*argv, "--out", str(stem)])
                measured = json.loads(stem.with_suffix(".json").read_text(encoding="utf-8"))
                doc = measured if which == "current" else doc
                for row in measured["results"]:
                    results.append({**row, "mode": which, "round": r})
                    if progress:
                        print(f"round {r} N={row['n']:>6} {which}: fit {row['fit_ms_per_step']:7.1f} ms/step",
                              flush=True)
    speed_ups = []
    for n in dict.fromkeys(row["n"] for row in results):
        ms = {which: statistics.median(row["fit_ms_per_step"] for row in results
                                       if row["n"] == n and row["mode"] == which) for which in ("current", code)}
        speed_ups.append({"n": n, "current_ms": ms["current"], "baseline_ms": ms[code],
                          "speed_up": ms[code] / ms["current"]})
    meta = {**doc["meta"], "command": command, "instance": str(instance), "baseline": {"rev": rev, "commit": commit},
            "rounds": rounds}
    out_doc = {**doc, "meta": meta, "results": results, "speed_ups": speed_ups}
    if out is not None:
        stem = Path(out)
        stem.parent.mkdir(parents=True, exist_ok=True)
        stem.with_suffix(".json").write_text(json.dumps(out_doc, indent=2, default=str))
        stem.with_suffix(".md").write_text(markdown(meta, results, speed_ups))
    return out_doc


def markdown(meta, results, speed_ups=None) -> str:
    stage_names = list(results[0]["stages_ms"]) if results else []
    rounds = "round" in (results[0] if results else {})
    threads = f", {meta['numba_threads']} numba thread(s)" if "numba_threads" in meta else ""
    lines = [f"# Training step ({meta['stage']} stage, {meta['size'][0]}x{meta['size'][1]}{threads})", "",
             *([f"Command: `{meta['command']}`", ""] if meta.get("command") else []),
             "| N | code | " + ("round | " if rounds else "") + "fit ms/step | " + " | ".join(stage_names) + " |",
             "|---|---|" + ("---|" if rounds else "") + "---|" + "---|" * len(stage_names)]
    for r in results:
        lines.append(f"| {r['n']} | {r['mode']} | " + (f"{r['round']} | " if rounds else "")
                     + f"{r['fit_ms_per_step']:.1f} | " + " | ".join(f"{r['stages_ms'][k]:.1f}" for k in stage_names)
                     + " |")
    lines.append("")
    lines.append("Load average (1 min) at start / end of each row: "
                 + ", ".join(f"{r['n']}/{r['mode']}: {r['loadavg_1min'][0]:.1f}/{r['loadavg_1min'][1]:.1f}"
                             for r in results))
    if speed_ups:
        base = meta["baseline"]
        lines += ["", f"## Against the baseline {base['commit'][:12]} (`--baseline {base['rev']}`)", "",
                  f"{meta['rounds']} round(s), the two codes in alternating order; medians of the rounds' fit ms/step.",
                  "", "| N | current ms/step | baseline ms/step | speed-up |", "|---|---:|---:|---:|"]
        lines += [f"| {s['n']} | {s['current_ms']:.1f} | {s['baseline_ms']:.1f} | {s['speed_up']:.2f}x |"
                  for s in speed_ups]
    return "\n".join(lines) + "\n"
