"""Write the notebooks of this folder (without outputs) from the cell sources below.

    python notebooks/make_notebooks.py          # rewrite every notebook
    python notebooks/make_notebooks.py --check  # exit 1 when a committed notebook differs
    python notebooks/make_notebooks.py --execute notebooks/executed [NAME ...]  # full-mode run, with outputs

Each notebook: a title saying what it reproduces, a banner cell (dataset and mode), calls into
splatkit (no method logic here), one "paper vs ours" table and one figure. ``SPLATKIT_SMOKE=1``
selects the smoke mode (tiny data, few iterations), see :mod:`splatkit.notebook`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import nbformat

HERE = Path(__file__).resolve().parent

SETUP = """from dataclasses import replace

import pandas as pd
from IPython.display import display

from splatkit import notebook as nb, paper

pd.set_option("display.precision", 3)
pd.set_option("display.width", 160)
"""


def banner(name: str, reproduces: str, dataset: str = "paslcd") -> str:
    extra = "" if dataset == "paslcd" else f', dataset="{dataset}"'
    return f's = nb.settings("{name}"{extra})\nnb.print_banner(s, "{reproduces}")'


NOTEBOOKS: dict[str, tuple[str, str, list[tuple[str, str]]]] = {}


def notebook(name: str, title: str, reproduces: str, cells: list[tuple[str, str]], dataset: str = "paslcd"):
    head = [("md", f"# {title}\n\nReproduces: **{reproduces}** of MV-3DCD (CVPR 2025).\n\n"
                   "Runs on the real dataset when it is under `datasets/`, otherwise on the synthetic suite; "
                   "`SPLATKIT_SMOKE=1` selects the smoke mode (tiny suite, few iterations). The first output "
                   "says which."),
            ("code", SETUP + "\n" + banner(name, reproduces, dataset))]
    NOTEBOOKS[name] = (title, reproduces, head + cells)


notebook("00_quickstart", "Quickstart: one instance end to end", "the method on one instance (Fig. 1 / Fig. 2)", [
    ("code", """inst_dir = nb.instance_dirs(s)[0]
run = nb.run_instance(s, inst_dir)
print(f"{run.instance.name}: {len(run.instance.reference)} reference / {len(run.instance.inference)} inference views, "
      f"{len(run.result.g_final)} Gaussians, stage seconds {run.result.stage_seconds}")"""),
    ("md", "Paper (Table 3, average over PASLCD) vs ours (this instance):"),
    ("code", """ours = run.table.replace({"method": {paper.OURS: "Ours"}})
paper_avg = paper.table3_paslcd().query("scene == 'Average'")
display(nb.paper_vs_ours(paper_avg, ours, on="method"))"""),
    ("code", """rows = [nb.qualitative_panels(run, i) for i in range(min(3, len(run.instance.inference)))]
fig = nb.show_grid(rows, columns=nb.QUALITATIVE_COLUMNS, title=run.instance.name)
nb.save_figure(fig, s)"""),
    ("md", "See the change in 3D: `splatkit.view` serves the run in the browser (Gaussian splats with the change "
           "heat-map, the change instances, the cameras; click one for its change mask). Open the printed URL; "
           "`splatkit view RUN` does the same from a shell."),
    ("code", """import splatkit

viewer = splatkit.view(run, block=False)  # serves while the kernel runs; viewer.stop() frees the port"""),
])

notebook("01_paslcd_main_table", "PASLCD main table", "Table 3 and the supplementary per-instance tables", [
    ("code", """runs, long = nb.run_suite(s)
from splatkit.batching.tables import paper_table
display(paper_table(long))"""),
    ("md", "Paper vs ours, per scene averaged over both instances (Table 3), for the methods splatkit computes:"),
    ("code", """MAP = {"Feature Diff": "Feature Diff", paper.OURS: "Ours"}
table3 = nb.paper_vs_ours(paper.table3_paslcd(), nb.instance_means(long, MAP), on=["scene", "method"])
display(table3[table3["miou ours"].notna()])"""),
    ("md", "Supplementary per-instance tables (Instance_1: similar lighting, Instance_2: different lighting):"),
    ("code", """for k in (1, 2):
    sub = long[long["instance"] == f"Instance_{k}"]
    if len(sub):
        t = nb.paper_vs_ours(paper.supp_paslcd_instance(k), nb.instance_means(sub, MAP), on=["scene", "method"])
        print(paper.supp_paslcd_instance(k).attrs["source"])
        display(t[t["miou ours"].notna()])"""),
    ("code", """ours_only = table3[table3["method"] == "Ours"].fillna(0)
fig = nb.bar_chart(ours_only, "scene", ["miou paper", "miou ours"], ylabel="mIoU",
                   title="Ours per scene: paper vs splatkit")
nb.save_figure(fig, s)"""),
])

notebook("02_pairwise_scd", "Pair-wise scene change detection, lifted by Change-3DGS", "Table 4", [
    ("md", "Per-view masks against the same masks lifted into 3D by Change-3DGS (`--masks external:DIR`). "
           "The external method is read from `datasets/external/CYWS-2D/<Scene>/<Instance>/` when present; "
           "otherwise the per-view Feature Diff masks stand in for it (said in the `label` column). Full mode on the "
           "synthetic suite lifts the Instance_1 runs (10 scenes; one more change stage each, ~1 min on 2 cores)."),
    ("code", """PATTERN = "*" if s.smoke or s.real else "*/Instance_1"
runs, _ = nb.run_suite(s, pattern=PATTERN)
rows = pd.DataFrame([r for run in runs for r in nb.pairwise_rows(s, run)])
display(rows)"""),
    ("code", """ours = rows.groupby(["masks", "lifted"], as_index=False)[["miou", "mf1"]].mean()
paper4 = paper.table4_pairwise().replace({"masks": {"CYWS-2D": "external"}})  # CYWS-2D: the paper's external method
table4 = nb.paper_vs_ours(paper4, ours, on=["masks", "lifted"])
display(table4.merge(paper4[["masks", "lifted", "method"]], on=["masks", "lifted"], how="left"))"""),
    ("code", """lifted = {True: " + Change-3DGS", False: ""}
plot = table4.dropna().assign(row=lambda d: d["masks"] + d["lifted"].map(lifted))
fig = nb.bar_chart(plot, "row", ["miou paper", "miou ours"], ylabel="mIoU", title="per-view vs lifted masks")
nb.save_figure(fig, s)"""),
])

notebook("03_limited_views", "Limited inference views and unseen views", "the limited-views figure (Sec. 5.3)", [
    ("md", "Seen views are drawn from the inference views, a disjoint set is held out as unseen views (never "
           "trained on) and the change masks are rendered there. Full mode defaults to one indoor instance "
           "(`PATTERN`) to keep CPU time reasonable; the paper uses the five indoor scenes. Smoke mode: one count, one "
           "trial, no augmentation stage."),
    ("code", """PATTERN = "*" if s.smoke else "Cantina/Instance_1"
counts, n_unseen, trials = ((3,), 2, 1) if s.smoke else (paper.LIMITED_VIEWS["seen_views"], 10, 3)
cfg = replace(s.config, augment=not s.smoke)  # smoke mode: no augmentation stage (time)
df = pd.concat([nb.limited_views(s, nb.load_instance(d, s.downscale), counts, n_unseen=n_unseen, trials=trials,
                                 config=cfg) for d in nb.instance_dirs(s, PATTERN)[:1]])
summary = df.groupby(["split", "method", "n_seen"])["miou"].agg(["mean", "std"])
display(summary)"""),
    ("md", "The paper gives a plot; these are the numbers its text states, beside ours:"),
    ("code", """seen = df[df["split"] == "seen"].groupby(["method", "n_seen"])["miou"].mean()
unseen = df[df["split"] == "unseen"].groupby("n_seen")["miou"].mean()
n0 = min(counts)
display(pd.DataFrame([
    {"quantity": f"Ours / Feature Diff mIoU at the fewest seen views ({n0})",
     "paper": paper.LIMITED_VIEWS["ours_over_feature_diff_at_5_views"],
     "ours": seen["Ours", n0] / max(seen["Feature Diff", n0], 1e-9)},
    {"quantity": "unseen-view mIoU range", "paper": str(paper.LIMITED_VIEWS["unseen_miou_range"]),
     "ours": f"({unseen.min():.2f}, {unseen.max():.2f})"},
]))"""),
    ("code", """fig = nb.plot_limited_views(df)
nb.save_figure(fig, s)"""),
])

notebook("04_ablation_sh_degree", "Ablation: SH degree of the change value", "Table 5 (SH degree 0..3)", [
    ("md", "Indoor scenes as in the paper (every instance in smoke mode); full mode on the synthetic suite uses "
           "their Instance_1 (three more change + augmentation runs per instance). Smoke mode skips the augmentation "
           "stage to stay fast, so its rows are Change-3DGS +alpha."),
    ("code", """INDOOR = paper.LIMITED_VIEWS["scenes"]
dirs = [d for d in nb.instance_dirs(s) if s.smoke or (d.parent.name in INDOOR and (s.real or d.name == "Instance_1"))]
dirs = dirs[: 1 if s.smoke else None]
rows = []
for d in dirs:
    for degree in range(4):
        cfg = replace(s.config, change_sh_degree=degree, augment=not s.smoke)
        run = nb.run_instance(s, d, cfg, tag=f"sh{degree}" if degree or s.smoke else "base")
        rows.append({"instance": run.instance.name, "sh_degree": degree, **nb.final_row(run)})
ours = pd.DataFrame(rows).groupby("sh_degree", as_index=False)[["miou", "mf1", "mean_fp", "mean_fn"]].mean()
table5 = nb.paper_vs_ours(paper.table5_sh_degree(), ours, on="sh_degree", metrics=("miou", "mf1", "mean_fp", "mean_fn"))
display(table5)"""),
    ("code", """bars = ["mean_fp paper", "mean_fp ours", "mean_fn paper", "mean_fn ours"]
fig = nb.bar_chart(table5, "sh_degree", bars,
                   ylabel="pixels per image", title="false positives / negatives vs SH degree")
nb.save_figure(fig, s)"""),
])

notebook("05_ablation_modules", "Ablation: the modules of the method", "Table 6", [
    ("md", "Full mode on the synthetic suite: the Instance_1 runs (F only and S only are one change stage each)."),
    ("code", """dirs = nb.instance_dirs(s, "*" if s.smoke or s.real else "*/Instance_1")
rows = []
for d in dirs:
    for component, (masks, aug, alpha, method) in paper.ABLATION_RUNS.items():
        cfg = replace(s.config, masks=masks, augment=aug, alpha_filter=alpha)
        run = nb.run_instance(s, d, cfg, tag="base" if (masks, aug, alpha) == ("fs", True, True) else f"masks_{masks}")
        row = run.table.set_index("method").loc[method]
        rows.append({"instance": run.instance.name, "component": component, "miou": row["miou"], "mf1": row["mf1"]})
ours = pd.DataFrame(rows).groupby("component", as_index=False, sort=False)[["miou", "mf1"]].mean()
table6 = nb.paper_vs_ours(paper.table6_ablation(), ours, on="component")
display(table6)"""),
    ("code", """fig = nb.bar_chart(table6, "component", ["miou paper", "miou ours"], ylabel="mIoU",
                   title="module ablation")
nb.save_figure(fig, s)"""),
])

notebook("06_lighting_robustness", "Robustness to different lighting", "the supplementary lighting table", [
    ("code", """from splatkit.batching.tables import lighting_loss

runs, long = nb.run_suite(s)
loss = lighting_loss(long).replace({"method": {paper.OURS: "Ours"}})
display(loss)"""),
    ("code", """metrics = ("d_miou_pct", "d_mf1_pct")
table = nb.paper_vs_ours(paper.table_lighting_loss(), loss, on="method", metrics=metrics)
display(table)"""),
    ("code", """plot = table.dropna()
fig = nb.bar_chart(plot, "method", ["d_miou_pct paper", "d_miou_pct ours"], ylabel="relative mIoU loss (%)",
                   title="Instance_2 (different lighting) vs Instance_1")
nb.save_figure(fig, s)"""),
])

notebook("07_dataset_stats", "Dataset statistics", "the supplementary dataset statistics figure", [
    ("code", """from IPython.display import Image
from splatkit.datasets import stats

st = stats.collect_stats(s.root)
display(stats.area_summary(st))
display(stats.type_table(st))"""),
    ("code", """pct = st.images["changed_pct"]
display(pd.DataFrame([
    {"quantity": k, "paper": paper.DATASET_STATS[f"changed_pct_{k}"], "ours": getattr(pct, k)()}
    for k in ("min", "max", "mean")
]))"""),
    ("code", """paths = stats.write_report(s.root, s.figures, prefix=s.name)
print({k: str(v) for k, v in paths.items()})
display(Image(filename=str(paths["area"])), Image(filename=str(paths["types"])))"""),
])

notebook("08_qualitative", "Qualitative results", "the qualitative figures (main paper and supplementary)", [
    ("md", "One seeded random inference view per instance: inference, rendered reference, M_S, M_F, M_FS, ours, "
           "ground truth, and our mask coloured by error (false positives green, false negatives red)."),
    ("code", """import numpy as np

runs, long = nb.run_suite(s)
rng = np.random.default_rng(0)
picks = [(run, int(rng.integers(len(run.instance.inference)))) for run in runs]
rows = [nb.qualitative_panels(run, i) for run, i in picks]
labels = [f"{run.instance.name}\\n{run.instance.inference[i].name}" for run, i in picks]"""),
    ("code", """MAP = {"Feature Diff": "Feature Diff", paper.OURS: "Ours"}
table = nb.paper_vs_ours(paper.table3_paslcd(), nb.instance_means(long, MAP), on=["scene", "method"])
display(table[table["miou ours"].notna()])"""),
    ("code", """fig = nb.show_grid(rows, columns=nb.QUALITATIVE_COLUMNS, row_labels=labels)
nb.save_figure(fig, s)"""),
])

notebook("09_mad_real", "MAD-Real", "Table 1 (MAD-Real)", dataset="madreal", cells=[
    ("md", "MAD-Real objects need poses first (`splatkit register`, see `splatkit.datasets.madreal`). Without the "
           "real data a synthetic instance is written in the MAD layout (train/good, test/<defect>, "
           "ground_truth) with its known poses, and loaded through the same loader."),
    ("code", """from splatkit.datasets import madreal

if s.real:
    root, objects = s.root, madreal.list_objects(s.root)
else:
    root, objects = s.runs / "mad-layout", ["Synthetic"]
    if not (root / "Synthetic" / madreal.REGISTERED).is_dir():
        madreal.write_example_object(nb.load_instance(nb.instance_dirs(s)[0], s.downscale), root, "Synthetic")
rows = []
for obj in objects:
    cfg = replace(s.config, augment=not s.smoke)  # smoke mode: no augmentation stage (time)
    run = nb.run_instance(s, madreal.load_madreal_object(root, obj), cfg, tag="madreal")
    rows += nb.continuous_scores(run)
ours = pd.DataFrame(rows).groupby("method", as_index=False)[["miou", "mf1", "auroc"]].mean()
table1 = nb.paper_vs_ours(paper.table1_mad_real(), ours, on="method", metrics=("miou", "mf1", "auroc"))
display(table1)"""),
    ("code", """rows = [nb.qualitative_panels(run, i) for i in range(min(3, len(run.instance.inference)))]
fig = nb.show_grid(rows, columns=nb.QUALITATIVE_COLUMNS, title=run.instance.name)
nb.save_figure(fig, s)"""),
])

notebook("10_changesim", "ChangeSim", "Table 2 (ChangeSim)", dataset="changesim", cells=[
    ("md", "ChangeSim query sequences need poses first (`splatkit register`, see `splatkit.datasets.changesim`). "
           "Without the real data a synthetic instance is written as a ChangeSim query sequence (rgb, "
           "colour-coded change_segmentation, pose, t0 pairs) with its known poses."),
    ("code", """from splatkit.datasets import changesim

if s.real:
    seq_dirs = changesim.iter_sequences(s.root, "test")
else:
    root = s.runs / "changesim-layout"
    seq_dir = root / "Query" / "Query_Seq_Test" / "Warehouse_6" / "Seq_0"
    if not (seq_dir / changesim.REGISTERED).is_dir():
        changesim.write_example_sequence(nb.load_instance(nb.instance_dirs(s)[0], s.downscale), root)
    seq_dirs = [seq_dir]
rows = []
for seq_dir in seq_dirs:
    cfg = replace(s.config, augment=not s.smoke)  # smoke mode: no augmentation stage (time)
    run = nb.run_instance(s, changesim.load_changesim_instance(seq_dir), cfg, tag="changesim")
    rows += nb.change_static_rows(run)
ours = pd.DataFrame(rows).groupby("method", as_index=False)[["change_iou", "static_iou"]].mean()
table2 = nb.paper_vs_ours(paper.table2_changesim(), ours, on="method", metrics=("change_iou", "static_iou"))
display(table2)"""),
    ("code", """fig = nb.bar_chart(table2.fillna(0), "method", ["change_iou paper", "change_iou ours"],
                   ylabel="Change-class mIoU")
nb.save_figure(fig, s)"""),
])

notebook("11_viewer_exports", "Viewer exports", "the change-coloured 3D exports (issues 7 and 20; not a paper table)", [
    ("md", "The change-aware model as a standard 3DGS PLY, a heatmap splat, an Open3D point cloud and the 3D change "
           "instances (Open3D DBSCAN, oriented boxes). Screenshots are rendered offscreen with splatkit's own "
           "rasterizer at an inference camera. On the synthetic suite the instances are matched against the true "
           "changed objects of `scene.json` (precision / recall at 3D IoU >= 0.25); the paper reports no 3D "
           "localisation, so the table compares the 2D scores only."),
    ("code", """from splatkit import change_instances as ci, export
from splatkit.change import render_views

run = nb.run_instance(s, nb.instance_dirs(s)[0])
g, out = run.result.g_final, s.runs / "exports" / run.instance.name
paths = {
    "splat": export.export_splat(g, out / "change_3dgs.ply"),
    "heatmap-splat": export.export_heatmap_splat(g, out / "change_heatmap.ply"),
    "pointcloud": export.export_pointcloud(g, out / "change_points.ply"),
}
instances = ci.change_instances(g)
export.export_instances(instances, out / "instances.json", out / "instances_boxes.ply")
print({k: str(v) for k, v in paths.items()}, f"{len(instances)} change instance(s)")"""),
    ("code", """scene_json = run.instance.root / "scene.json"
true_boxes = ci.true_change_boxes(scene_json) if scene_json.is_file() else None
if true_boxes is not None:
    m = ci.match_instances(instances, true_boxes)
    display(pd.DataFrame([{k: m[k] for k in ("n_instances", "n_true", "precision", "recall", "f1")}]))
ours = run.table.replace({"method": {paper.OURS: "Ours"}})
display(nb.paper_vs_ours(paper.table3_paslcd().query("scene == 'Average'"), ours, on="method"))"""),
    ("code", """cams = [v.camera for v in run.instance.inference[:3]]
rgb, _, _ = render_views(g, cams)
heat, _, _ = render_views(export.heatmap_gaussians(g), cams)
fig = nb.show_grid([[a, b] for a, b in zip(rgb, heat)], columns=["model (RGB)", "heatmap splat"])
nb.save_figure(fig, s)"""),
    ("md", "The point cloud and the instance boxes as a viewer shows them, read back from the exported PLY files:"),
    ("code", """fig = nb.pointcloud_figure(paths["pointcloud"], out / "instances_boxes.ply", true_boxes)
nb.save_figure(fig, s, "_pointcloud")"""),
    ("md", "The interactive viewer (`splatkit view RUN`, viser): the change model as splats with the instance boxes, "
           "the true boxes and the captured cameras. This screenshot is taken in headless Chromium by "
           "`tests/test_viewer.py` on a small run of the tiny scene:"),
    ("code", """from IPython.display import Image, Video

display(Image(filename=str(nb.repo_root() / "figures" / "11_viewer_screenshot.png")))"""),
    ("md", "A change fly-through along an orbit that leaves the captured views (`splatkit render RUN --path orbit "
           "--video orbit.mp4`): RGB | change overlay | change mask, rendered at viewpoints nobody photographed."),
    ("code", """from splatkit.viewer import load_run
from splatkit.viewer.video import render_run_video

video = out / "orbit.mp4"
render_run_video(load_run(run), "orbit", n_frames=12 if s.smoke else 96, video=video, progress=False)
display(Video(str(video), embed=True, html_attributes="controls loop autoplay muted"))"""),
])

def build(name: str) -> nbformat.NotebookNode:
    """The notebook ``name`` (no outputs, python3 kernel)."""
    _, _, cells = NOTEBOOKS[name]
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    nb.cells = [nbformat.v4.new_markdown_cell(src) if kind == "md" else nbformat.v4.new_code_cell(src)
                for kind, src in cells]
    for k, cell in enumerate(nb.cells):
        cell["id"] = f"{name[:2]}-{k:02d}"
    return nb


def without_repo_root(nb):
    """``nb`` with the repository's absolute path removed from every output (paths read relative to the
    repository root), so an executed notebook does not record the machine it ran on."""
    root = str(HERE.parent) + "/"
    for cell in nb.cells:
        for output in cell.get("outputs", []):
            if "text" in output:
                output["text"] = output["text"].replace(root, "")
            for kind, value in output.get("data", {}).items():
                if kind.startswith("text/") and isinstance(value, str):
                    output["data"][kind] = value.replace(root, "")
    return nb


def execute(names: list[str], out: Path, timeout: int = 4 * 3600) -> None:
    """Run notebooks ``names`` top to bottom in this interpreter's kernel and write them, with their outputs,
    to ``out/<name>.ipynb`` (full mode unless ``SPLATKIT_SMOKE`` is set; figures go to ``figures/``)."""
    import time

    import nbclient
    from jupyter_client.manager import KernelManager

    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        km = KernelManager(kernel_name="python3")
        km.kernel_cmd = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
        nb = build(name)
        start = time.perf_counter()
        print(f"[{name}] running ...", flush=True)
        nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3", km=km,
                                resources={"metadata": {"path": str(HERE)}}).execute()
        (out / f"{name}.ipynb").write_text(nbformat.writes(without_repo_root(nb)) + "\n")
        print(f"[{name}] done in {time.perf_counter() - start:.0f} s -> {out / f'{name}.ipynb'}", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="fail when a notebook on disk differs")
    p.add_argument("--out", default=str(HERE), help="folder to write (default: this one)")
    p.add_argument("--execute", metavar="DIR",
                   help="run the notebooks (all, or NAMES) and write them with their outputs to DIR")
    p.add_argument("names", nargs="*", help="notebooks to --execute (default: all)")
    args = p.parse_args(argv)
    if args.execute:
        unknown = sorted(set(args.names) - set(NOTEBOOKS))
        if unknown:
            p.error(f"unknown notebooks {unknown}; known: {', '.join(NOTEBOOKS)}")
        execute(args.names or list(NOTEBOOKS), Path(args.execute))
        return 0
    stale = []
    for name in NOTEBOOKS:
        path = Path(args.out) / f"{name}.ipynb"
        text = nbformat.writes(build(name)) + "\n"
        if args.check:
            if not path.is_file() or path.read_text() != text:
                stale.append(path.name)
        else:
            path.write_text(text)
    if stale:
        print("out of date (run python notebooks/make_notebooks.py):", ", ".join(stale), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
