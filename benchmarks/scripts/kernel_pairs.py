"""Diagnostic: the numba compositing of two revisions, timed call by call in one process.

``splatkit bench train --baseline REV`` runs each code in its own process, round after round; on a host
whose speed drifts by more than the change being measured (a 5% kernel change against a host that moves
30% between minutes) its medians do not resolve it. This script takes the inputs of
``splatkit.raster.numba_backend.composite`` from a few views of a trained model, loads REV's
``splatkit/raster/numba_backend.py`` beside the current one (the rest of the package is the current
code, so REV must differ from it in that file alone), and times the two modules' compositing forward and
backward on the same inputs, alternating their order call by call. Each call's time is compared with the
other module's on the same view in the same round (paired ratios), and the outputs and gradients of the two
are compared bit for bit, with the largest difference relative to each tensor's largest entry where they differ.

Usage (from the repository root, the benchmark alone on the machine)::

    python benchmarks/scripts/kernel_pairs.py --model runs/.../cache/reference.ply \
        --instance datasets/synth-paslcd/Pots/Instance_1 --baseline 7f8c507 [--change] \
        --json benchmarks/results/diagnostics/kernel_pairs.json
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from splatkit.api import resolve_downscale
from splatkit.change import DetectConfig
from splatkit.datasets.paslcd import load_instance
from splatkit.eval import to_markdown
from splatkit.gaussians import Gaussians
from splatkit.io import write_json_atomic, write_text_atomic
from splatkit.provenance import provenance
from splatkit.raster import change_stream, rasterize
from splatkit.raster import numba_backend as current

MODULE = "splatkit/raster/numba_backend.py"


def load_revision(rev: str, folder: Path):
    """REV's compositing module, imported from a copy of its file under ``folder``."""
    source = subprocess.run(["git", "show", f"{rev}:{MODULE}"], capture_output=True, text=True, check=True).stdout
    path = folder / f"numba_backend_{rev}.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(f"numba_backend_{rev}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def captured_inputs(model: Path, instance: Path, n_views: int, change: bool) -> list[tuple]:
    """The arguments of ``composite`` in renders of ``n_views`` reference views (the model's SH degree)."""
    gaussians = Gaussians.load_ply(model)
    if change:
        gaussians = gaussians.with_change()
    loaded = load_instance(instance, downscale=resolve_downscale(DetectConfig(), instance))
    views = loaded.reference[:: max(1, len(loaded.reference) // n_views)][:n_views]
    calls = []
    real = current.composite

    def record(*args, **kwargs):
        calls.append((args, kwargs))
        return real(*args, **kwargs)

    current.composite = record
    try:
        with torch.no_grad():
            for view in views:
                extra = {"change": change_stream(gaussians, view.camera)} if change else None
                rasterize(gaussians, view.camera, backend="numba", depth=False, extra=extra)
    finally:
        current.composite = real
    return calls


def forward_backward(module, args: tuple, kwargs: dict, upstream: list[torch.Tensor]):
    """Seconds of one forward and one backward, and the outputs and gradients."""
    inputs = [a.detach().clone().requires_grad_() if torch.is_tensor(a) and a.is_floating_point() else a
              for a in args]
    kw = {k: v.detach().clone().requires_grad_() if torch.is_tensor(v) and v.is_floating_point() else v
          for k, v in kwargs.items()}
    leaves = [a for a in [*inputs, *kw.values()] if torch.is_tensor(a) and a.requires_grad]
    start = time.perf_counter()
    outputs = [o for o in module.composite(*inputs, **kw) if o is not None]
    middle = time.perf_counter()
    loss = sum((o * u).sum() for o, u in zip(outputs, upstream))
    grads = torch.autograd.grad(loss, leaves, allow_unused=True)
    end = time.perf_counter()
    return middle - start, end - middle, [o.detach() for o in outputs], grads


def relative_difference(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest ``|a - b|`` over the largest ``|b|`` (0 for equal tensors, also all-zero ones)."""
    scale = float(b.abs().max()) if b.numel() else 0.0
    gap = float((a - b).abs().max()) if a.numel() else 0.0
    return gap / scale if scale > 0 else gap


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True, help="a trained model (PLY)")
    parser.add_argument("--instance", type=Path, required=True, help="the instance whose reference views render")
    parser.add_argument("--baseline", required=True, help="git revision whose numba_backend.py is compared")
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--change", action="store_true", help="add a change stream (the change stage's two streams)")
    parser.add_argument("--json", type=Path, required=True, help="result JSON; the markdown table goes next to it")
    opts = parser.parse_args()
    for name in ("views", "rounds"):
        if getattr(opts, name) < 1:
            parser.error(f"--{name} must be at least 1")
    torch.set_num_threads(1)  # as in training: numba's threads do the parallel work
    calls = captured_inputs(opts.model, opts.instance, opts.views, opts.change)
    with tempfile.TemporaryDirectory() as folder:
        modules = {"current": current, f"baseline {opts.baseline}": load_revision(opts.baseline, Path(folder))}
        generator = torch.Generator().manual_seed(0)
        upstream = []
        for args, kwargs in calls:  # fixed upstream gradients per view (the bit-for-bit check below compiles both)
            outs = [o for o in current.composite(*args, **kwargs) if o is not None]
            upstream.append([torch.randn(o.shape, generator=generator, dtype=o.dtype) for o in outs])
        identical, worst = True, {"outputs": 0.0, "gradients": 0.0}
        for (args, kwargs), up in zip(calls, upstream):
            results = [forward_backward(m, args, kwargs, up)[2:] for m in modules.values()]
            for kind, got, base in zip(worst, *results):
                pairs = [(a, b) for a, b in zip(got, base) if a is not None or b is not None]
                identical &= all(torch.equal(a, b) for a, b in pairs)
                worst[kind] = max([worst[kind]] + [relative_difference(a, b) for a, b in pairs])
        names = list(modules)
        seconds = {(n, part): [] for n in names for part in ("forward", "backward")}
        ratios = {part: [] for part in ("forward", "backward")}
        for r in range(opts.rounds):
            for (args, kwargs), up in zip(calls, upstream):
                order = names if r % 2 == 0 else names[::-1]
                got = {n: forward_backward(modules[n], args, kwargs, up)[:2] for n in order}
                for i, part in enumerate(("forward", "backward")):
                    for n in names:
                        seconds[n, part].append(got[n][i])
                    ratios[part].append(got[names[1]][i] / got[names[0]][i])
    rows = []
    for part in ("forward", "backward"):
        q = np.array(ratios[part])
        rows.append({
            "part": part,
            "current_ms_median": 1000 * float(np.median(seconds[names[0], part])),
            "baseline_ms_median": 1000 * float(np.median(seconds[names[1], part])),
            "speedup_paired_median": float(np.median(q)),
            "speedup_paired_q25": float(np.percentile(q, 25)),
            "speedup_paired_q75": float(np.percentile(q, 75)),
            "calls": int(q.size),
        })
    settings = {"model": str(opts.model), "instance": str(opts.instance), "baseline": opts.baseline,
                "views": opts.views, "rounds": opts.rounds, "change": opts.change,
                "width": int(calls[0][0][5]), "height": int(calls[0][0][6]),
                "gaussians": int(calls[0][0][0].shape[0])}
    result = {"benchmark": "kernel_pairs", "settings": settings, "identical_outputs_and_gradients": bool(identical),
              "largest_difference_relative_to_scale": worst, "rows": rows, "provenance": provenance(settings)}
    write_json_atomic(opts.json, result)
    table = to_markdown(pd.DataFrame(rows))
    title = (f"# Numba compositing, current against `{opts.baseline}`, paired calls "
             f"({'two streams' if opts.change else 'one stream'})\n\n")
    text = (title + "Command: `python " + " ".join(sys.argv) + "`\n\n" + table + "\n\nOutputs and gradients "
            + ("identical" if identical else "NOT identical") + " between the two codes (largest difference, relative"
            " to the largest entry of its tensor: outputs {outputs:.1e}, gradients {gradients:.1e}).\n".format(**worst))
    write_text_atomic(opts.json.with_suffix(".md"), text)
    print(text)


if __name__ == "__main__":
    main()
