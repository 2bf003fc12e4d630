"""Command-line interface: parses arguments and calls the library; nothing else lives here."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from finepose.errors import FineposeError, RenderError

app = typer.Typer(
    name="finepose",
    help="Find known objects in one RGB image and recover each one's 6-DoF pose from its CAD model.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
bop_app = typer.Typer(help="BOP dataset tools: ground-truth info and masks computed from models and poses.", no_args_is_help=True)
models_app = typer.Typer(help="Inspect object models (diameter, box, colour, symmetries).", no_args_is_help=True)
library_app = typer.Typer(help="Exemplar libraries: views, HOG features, LDA classifiers and colour models of a set of objects.", no_args_is_help=True)
app.add_typer(bop_app, name="bop")
app.add_typer(models_app, name="models")
app.add_typer(library_app, name="library")

console = Console(stderr=True)
out_console = Console()


def _progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), console=console, transient=True)


# ---------------------------------------------------------------- render
@app.command("render")
def render_cmd(
    model: Path = typer.Argument(..., help="Mesh file (PLY/OBJ/STL/GLB) or a models folder (with --obj-id)."),
    camera: Path = typer.Option(..., "--camera", help="Camera JSON: BOP camera.json or a scene_camera.json entry."),
    pose: Path = typer.Option(..., "--pose", help='Pose JSON: {"R": [9], "t": [3] mm} or BOP cam_R_m2c/cam_t_m2c.'),
    out: Path = typer.Option(..., "--out", help="Output PNG."),
    overlay: Optional[Path] = typer.Option(None, "--overlay", help="Draw the model over this image instead of on transparent."),
    scale: float = typer.Option(1.0, "--scale", help="Multiply mesh coordinates by this to get mm (1000 for metres)."),
    obj_id: Optional[int] = typer.Option(None, "--obj-id", help="Which model of a models folder."),
    width: Optional[int] = typer.Option(None, "--width", help="Image width when the camera JSON has none."),
    height: Optional[int] = typer.Option(None, "--height", help="Image height when the camera JSON has none."),
    image_id: Optional[int] = typer.Option(None, "--image-id", help="Entry of a whole scene_camera.json."),
) -> None:
    """Render a model at a pose (optionally over an image) to see where it lands."""
    from finepose.data.io import read_camera, read_image, read_pose, write_image
    from finepose.models import load_model
    from finepose.render.overlay import draw_overlay
    from finepose.render.renderer import default_renderer

    image = read_image(overlay) if overlay is not None else None
    default_size = (image.shape[1], image.shape[0]) if image is not None else None
    cam = read_camera(camera, width=width, height=height, image_id=image_id, default_size=default_size)
    if image is not None:
        cam.check_image(image, str(overlay))
    p = read_pose(pose)
    m = load_model(model, scale=scale, obj_id=obj_id)
    if p.t[2] <= 0:
        raise FineposeError(f"{pose}: the model origin is behind the camera (t_z = {p.t[2]:.1f} mm)")
    picture = draw_overlay(default_renderer(), cam, image, [(m, p)])
    if image is None and not (picture[..., 3] > 0).any():
        raise FineposeError(f"{pose}: the model is not in view of the camera at this pose")
    write_image(out, picture)
    out_console.print(f"wrote {out}")


# ---------------------------------------------------------------- bop
def _n_images(ds) -> int:
    n = sum(len(ds.image_ids(s)) for s in ds.scene_ids())
    if n == 0:
        raise FineposeError(f"{ds.root}: split {ds.split!r} has no images")
    return n


@bop_app.command("gt-info")
def gt_info_cmd(
    dataset: Path = typer.Argument(..., help="BOP dataset folder (with models/ and <split>/)."),
    split: str = typer.Option("test", "--split", help="Split folder."),
    out: Optional[Path] = typer.Option(
        None, "--out", help="Output file (one scene) or folder (several scenes: <out>/<scene>/scene_gt_info.json). "
        "Default: each scene's own scene_gt_info.json."),
    compare: bool = typer.Option(False, "--compare", help="Compare with the dataset's existing scene_gt_info.json and print agreement."),
    delta: float = typer.Option(15.0, "--delta", help="Visibility tolerance in mm (BOP: 15)."),
) -> None:
    """Compute scene_gt_info.json (boxes, pixel counts, visible fractions) the way the BOP toolkit does."""
    import numpy as np

    from finepose.data.bop import BopDataset, save_scene_gt_info
    from finepose.data.gt_info import iter_dataset_gt
    from finepose.evaluate import box_iou
    from finepose.render.renderer import default_renderer

    ds = BopDataset(dataset, split)
    results: dict[int, dict[int, list[dict]]] = {sid: {} for sid in ds.scene_ids()}
    ious, px_rel, vis_diff = [], [], []
    with _progress() as prog:
        task = prog.add_task("gt-info", total=_n_images(ds))
        for im, insts in iter_dataset_gt(ds, default_renderer(), delta, on_image=lambda: prog.advance(task)):
            results[im.scene_id][im.im_id] = [x.info for x in insts]
            for g, x in zip(im.gt, insts):
                if compare and g.info.get("px_count_all", 0) > 0 and x.info["bbox_obj"][0] != -1:
                    ious.append(box_iou(x.info["bbox_obj"], g.info["bbox_obj"]))
                    px_rel.append(abs(x.info["px_count_all"] / g.info["px_count_all"] - 1.0))
                    vis_diff.append(abs(x.info["visib_fract"] - g.info["visib_fract"]))
    # Write only once everything is computed: no partial output on failure.
    scenes = list(results)
    if out is None:
        targets = {sid: ds.scene_dir(sid) / "scene_gt_info.json" for sid in scenes}
    elif len(scenes) == 1 and out.suffix == ".json":
        targets = {scenes[0]: out}
    else:
        targets = {sid: out / f"{sid:06d}" / "scene_gt_info.json" for sid in scenes}
    for sid, path in targets.items():
        save_scene_gt_info(path, results[sid])
        out_console.print(f"wrote {path}")
    if compare:
        if not ious:
            raise FineposeError(f"{dataset}: no existing scene_gt_info.json to compare with")
        ious_a, px_a, vd = np.array(ious), np.array(px_rel), np.array(vis_diff)
        t = Table(title=f"agreement with the dataset's scene_gt_info ({len(ious_a)} instances)")
        t.add_column("measure")
        t.add_column("value", justify="right")
        t.add_row("bbox_obj IoU >= 0.95", f"{np.mean(ious_a >= 0.95):.2%}")
        t.add_row("bbox_obj IoU min / median", f"{ious_a.min():.4f} / {np.median(ious_a):.4f}")
        t.add_row("px_count_all within 3%", f"{np.mean(px_a <= 0.03):.2%}")
        t.add_row("px_count_all rel. error max / median", f"{px_a.max():.4f} / {np.median(px_a):.4f}")
        t.add_row("visib_fract abs. diff median / p90", f"{np.median(vd):.3f} / {np.percentile(vd, 90):.3f}")
        out_console.print(t)


@bop_app.command("gt-masks")
def gt_masks_cmd(
    dataset: Path = typer.Argument(..., help="BOP dataset folder."),
    split: str = typer.Option("test", "--split", help="Split folder."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write <out>/<scene>/mask[_visib]/ instead of into the dataset."),
    delta: float = typer.Option(15.0, "--delta", help="Visibility tolerance in mm (BOP: 15)."),
) -> None:
    """Write mask/ and mask_visib/ PNGs (full and visible silhouettes) for every annotated instance."""
    from contextlib import ExitStack

    from finepose.data.bop import BopDataset, write_mask_png
    from finepose.data.gt_info import iter_dataset_gt
    from finepose.data.io import atomic_path
    from finepose.render.renderer import default_renderer

    ds = BopDataset(dataset, split)
    with ExitStack() as stack:
        # Each folder is written beside its target and swapped in only when every image succeeded.
        folders: dict[tuple[int, str], Path] = {}
        for sid in ds.scene_ids():
            base = ds.scene_dir(sid) if out is None else out / f"{sid:06d}"
            for kind in ("mask", "mask_visib"):
                folders[sid, kind] = stack.enter_context(atomic_path(base / kind))
                folders[sid, kind].mkdir(parents=True)
        with _progress() as prog:
            task = prog.add_task("gt-masks", total=_n_images(ds))
            for im, insts in iter_dataset_gt(ds, default_renderer(), delta, on_image=lambda: prog.advance(task)):
                for g, x in zip(im.gt, insts):
                    name = f"{im.im_id:06d}_{g.gt_id:06d}.png"
                    write_mask_png(folders[im.scene_id, "mask"] / name, x.mask)
                    write_mask_png(folders[im.scene_id, "mask_visib"] / name, x.mask_visib)
    for sid in ds.scene_ids():
        base = ds.scene_dir(sid) if out is None else out / f"{sid:06d}"
        out_console.print(f"wrote {base / 'mask'} and {base / 'mask_visib'}")


# ---------------------------------------------------------------- demo
@app.command("demo")
def demo_cmd(
    out: Path = typer.Option(Path("out/demo"), "--out", help="Folder for the overlays and results.json."),
    seed: int = typer.Option(0, "--seed", help="Seed of the synthetic scene (and of the refine tier's starting poses)."),
    tier: str = typer.Option("full", "--tier", help="full: find the objects from the images alone; refine: fine alignment from perturbed true poses."),
    features: str = typer.Option("ensemble", "--features", help="Refine tier: bhog, shape-context, chamfer, ensemble or none."),
    proposals: str = typer.Option("classical", "--proposals", help="Full tier: region proposals from classical (colour superpixels + GrabCut), cnn (the shipped network) or cnn+classical (both)."),
    workers: int = typer.Option(2, "--workers", help="Full tier: processes working on each image (1: this process alone)."),
) -> None:
    """Find the 8 LM-O objects in a real LM-O image and a synthetic scene shipped with the package."""
    from finepose.demo import run_demo

    if tier == "refine":
        _refine_demo(out, seed, features)
        return
    if tier != "full":
        raise FineposeError(f"--tier must be full or refine, got {tier!r}")
    if workers < 1:
        raise FineposeError(f"--workers must be at least 1, got {workers}")
    with _progress() as prog:
        task = prog.add_task("exemplar library (built once, then cached)", total=8)
        state = {}

        def scene(name: str) -> None:
            if "scene" not in state:
                prog.update(task, completed=8)
                state["scene"] = prog.add_task("finding objects", total=2)
            else:
                prog.advance(state["scene"])

        report = run_demo(out, seed=seed, on_library=lambda _: prog.advance(task), on_scene=scene, proposals=proposals,
                            processes=workers)
    out_console.print(f"library: {'loaded from the cache' if report.library_cached else 'built and cached'} in {report.library_s:.1f} s")
    for sc in report.scenes:
        t = Table(title=f"{sc.scene} image: {sum(r.found for r in sc.rows)} of {len(sc.rows)} objects found in {sc.time_s:.1f} s")
        t.add_column("object", no_wrap=True)
        for col in ("visible", "found", "score", "rot err deg", "t err mm", "MSPD px"):
            t.add_column(col, justify="right")
        for r in sc.rows:
            f = (lambda v, p=1: "–" if v is None else f"{v:.{p}f}")
            t.add_row(f"{r.obj_id} {r.name}", f"{r.visib_fract:.0%}", "yes" if r.found else "no", f(r.score, 2), f(r.rot_deg),
                      f(r.trans_mm), f(r.mspd_px))
        out_console.print(t)
        if sc.false_positives:
            out_console.print(f"  also reported, matching no true object: {', '.join(str(o) for o in sc.false_positives)}")
    out_console.print("rot err is symmetry-aware; score is the fit confidence (0..1); objects scoring under 0.5 are not reported")
    out_console.print(f"wrote {out}/real.png, synthetic.png (estimates), real_truth.png, synthetic_truth.png and results.json")


def _refine_demo(out: Path, seed: int, features: str) -> None:
    from finepose.demo import run_refine_demo

    with console.status("refining the 8 LM-O objects of the shipped image..."):
        rows = run_refine_demo(out, seed=seed, features=features)
    t = Table(title="LM-O image 768: start = truth turned 15 deg, shifted 10% d, 5% z")
    t.add_column("object", no_wrap=True)
    for col in ("vis", "rot0 deg", "t0 mm", "rot deg", "t mm", "MSPD px", "score", "s"):
        t.add_column(col, justify="right")
    for r in rows:
        t.add_row(f"{r.obj_id} {r.name}", f"{r.visib_fract:.2f}", f"{r.init_rot_deg:.1f}", f"{r.init_trans_mm:.1f}",
                  f"{r.rot_deg:.1f}", f"{r.trans_mm:.1f}", f"{r.mspd_px:.1f}", f"{r.score:.2f}", f"{r.time_s:.2f}")
    out_console.print(t)
    out_console.print("rot0/t0: start errors; rot/t/MSPD: after refinement (symmetry-aware); score: fit confidence 0..1")
    out_console.print(f"wrote {out / 'start.png'} (starting poses), {out / 'refined.png'} (refined) and {out / 'results.json'}")


# ---------------------------------------------------------------- refine
def _parse_box(text: str | None) -> tuple[float, float, float, float] | None:
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 4:
        raise FineposeError(f"--box must be x,y,w,h (4 numbers), got {text!r}")
    return vals  # type: ignore[return-value]


def _parse_joints(text: str | None) -> dict[str, float] | None:
    if not text:
        return None
    out = {}
    for item in text.split(","):
        name, _, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise FineposeError(f"--joints must be NAME=VALUE,... (rad / mm), got {item!r}") from None
    return out


@app.command("refine")
def refine_cmd(
    image: Path = typer.Argument(..., help="RGB image (PNG/JPEG; grey and RGBA are converted)."),
    camera: Path = typer.Option(..., "--camera", help="Camera JSON: BOP camera.json or a scene_camera.json entry."),
    model: Path = typer.Option(..., "--model", help="Mesh file, or a models folder with --obj-id."),
    pose: Path = typer.Option(..., "--pose", help="Initial pose JSON (R, t mm)."),
    out: Path = typer.Option(..., "--out", help="Output folder: pose.json and overlay.png."),
    mask: Optional[Path] = typer.Option(None, "--mask", help="The object's visible mask (PNG); segmented from the image otherwise."),
    box: Optional[str] = typer.Option(None, "--box", help="Box of the object's visible part: x,y,w,h (px)."),
    features: str = typer.Option("ensemble", "--features", help="bhog, shape-context, chamfer, ensemble or none."),
    obj_id: Optional[int] = typer.Option(None, "--obj-id", help="Which model of a models folder."),
    scale: float = typer.Option(1.0, "--scale", help="Multiply mesh coordinates by this to get mm."),
    image_id: Optional[int] = typer.Option(None, "--image-id", help="Entry of a whole scene_camera.json."),
    joints: Optional[str] = typer.Option(None, "--joints", help="Articulated (URDF) model: initial joint values NAME=VALUE,... (rad / mm)."),
    segmentation: str = typer.Option("crf", "--segmentation", help="Without --mask, how a rigid object is cut out: crf (colour + silhouette prior) or grabcut."),
    occluders: Optional[Path] = typer.Option(None, "--occluders", help="Mask (PNG) of other things seen in the image (e.g. other objects' masks): the object may lie hidden under them."),
    junction_check: bool = typer.Option(True, "--junction-check/--no-junction-check",
                                        help="With --mask: where its outline ends in T-junctions (something in front nobody segmented), refine again letting the object pass under there and keep the run whose shading fits better."),
) -> None:
    """Refine an initial pose of one object in an image (contour features, PROSAC, LM-ICP); for a
    URDF model, the joint values too."""
    import json as _json

    from finepose.data.io import atomic_path, json_safe, read_camera, read_image, read_mask, read_pose, write_image
    from finepose.fine.refine import refine
    from finepose.models import load_model
    from finepose.render.overlay import draw_overlay
    from finepose.render.renderer import default_renderer

    from finepose.fine.evidence import SEGMENT_METHODS

    if segmentation not in SEGMENT_METHODS:
        raise FineposeError(f"--segmentation must be one of {', '.join(SEGMENT_METHODS)}, got {segmentation!r}")
    img = read_image(image)
    cam = read_camera(camera, image_id=image_id, default_size=(img.shape[1], img.shape[0]))
    cam.check_image(img, str(image))
    init = read_pose(pose)
    m = load_model(model, scale=scale, obj_id=obj_id)
    obs = read_mask(mask, cam) if mask is not None else None
    occ = read_mask(occluders, cam) if occluders is not None else None
    q0 = _parse_joints(joints)
    est = refine(img, cam, m, init, mask=obs, box=_parse_box(box), features=features, init_joints=q0,
                 segment_method=segmentation, occluders=occ, junction_check=junction_check)
    if not est.ok:
        raise FineposeError(f"{image}: no pose: {est.failed}")
    result = {
        "obj_id": m.obj_id, "name": m.name, **est.pose.to_dict(), "score": est.score, "re": est.re, "rmse": est.rmse,
        "iterations": est.iterations, "time_s": est.time_s, "error_trace_px": est.error_trace,
        "init": init.to_dict(),
    }
    if "junction" in est.extra:  # the T-junction check ran: its band, both runs' shading residuals, which was kept
        result["junction"] = json_safe(est.extra["junction"])
    drawn = m
    if "joints" in est.extra:  # articulated: the joint values, and the model posed at them
        result["joints"] = est.extra["joints"]
        drawn = m.posed(est.extra["joints"])
    elif q0:
        raise FineposeError(f"--joints: {model} is not an articulated (URDF) model")
    overlay = draw_overlay(default_renderer(), cam, img, [(drawn, est.pose)])
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        (tmp / "pose.json").write_text(_json.dumps(result, indent=2) + "\n")
        write_image(tmp / "overlay.png", overlay)
    out_console.print(f"score {est.score:.3f} (silhouette IoU and edge support), RE {est.re:.4f}, {est.iterations} iterations, {est.time_s:.2f} s")
    out_console.print(f"wrote {out / 'pose.json'} and {out / 'overlay.png'}")


# ---------------------------------------------------------------- estimate
def _cnn_proposer(proposals: str, weights: Optional[Path], crf: bool, device: str, obj_ids, where: str):
    """None for the classical proposals alone, else the CNN's proposals of the library's objects."""
    from finepose.pipeline import proposal_sources

    if not proposal_sources(proposals)[0]:
        if weights is not None:
            raise FineposeError("--weights is for --proposals cnn or cnn+classical")
        return None
    _need_torch()
    from finepose.cnn import Segmenter, shipped_weights
    from finepose.cnn.crf import CrfParams

    seg = Segmenter(weights if weights is not None else shipped_weights(), device=device, crf=CrfParams() if crf else None)
    seg.check_objects(obj_ids, where)
    return lambda image: seg.proposals(image, obj_ids)


@app.command("estimate")
def estimate_cmd(
    images: list[Path] = typer.Argument(..., help="RGB images or folders of them (PNG/JPEG; grey and RGBA are converted)."),
    library: Path = typer.Option(..., "--library", help="Exemplar library (finepose library build)."),
    camera: Path = typer.Option(..., "--camera", help="Camera JSON (BOP camera.json or one scene_camera.json entry), the same for every image."),
    out: Path = typer.Option(..., "--out", help="Output folder: <image>/poses.json, <image>/overlay.png, results.csv."),
    models: Optional[Path] = typer.Option(None, "--models", help="Models of the library's objects (default: where the library was built from)."),
    min_score: float = typer.Option(0.5, "--min-score", help="Drop detections scoring below this (0..1)."),
    per_object: int = typer.Option(5, "--per-object", help="Region proposals per library object with colours."),
    per_plain_object: int = typer.Option(3, "--per-plain-object", help="Region proposals per library object without colours."),
    max_refine: int = typer.Option(8, "--max-refine", help="At most this many (region, object) pairs refined per image."),
    features: str = typer.Option("none", "--features", help="Fine-alignment features: none, bhog, shape-context, chamfer, ensemble."),
    no_refine: bool = typer.Option(False, "--no-refine", help="Nearest-exemplar poses, without fine alignment."),
    image_id: Optional[int] = typer.Option(None, "--image-id", help="Entry of a whole scene_camera.json."),
    proposals: str = typer.Option("classical", "--proposals", help="Region proposals: classical (colour superpixels + GrabCut), cnn (--weights) or cnn+classical (both)."),
    weights: Optional[Path] = typer.Option(None, "--weights", help="CNN checkpoint for --proposals cnn (default: the shipped LM-O network)."),
    crf: bool = typer.Option(False, "--crf", help="Dense CRF on the CNN's masks."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda, for the CNN."),
    workers: int = typer.Option(2, "--workers", help="Processes working on each image (1: this process alone)."),
    table: Optional[Path] = typer.Option(None, "--table", help="The plane the objects rest on, where known: JSON with normal and offset_mm (camera frame, mm, normal up) or cam_R_w2c and cam_t_w2c (the world's z = 0 plane, +z up)."),
    view_net: Optional[Path] = typer.Option(None, "--view-net", help="A view network of this library (finepose train-views): a learned score joins the coarse hypotheses'."),
) -> None:
    """Find the library's objects in images: identity, visible mask and 6-DoF pose of each."""
    from finepose.coarse.library import Library
    from finepose.coarse.plane import SupportPlane
    from finepose.data.io import read_camera, read_json
    from finepose.pipeline import PipelineOptions, estimate_images, image_file_size, list_images, proposal_sources, view_scorer

    for name, value in (("--workers", workers), ("--per-object", per_object), ("--per-plain-object", per_plain_object)):
        if value < 1:
            raise FineposeError(f"{name} must be at least 1, got {value}")
    plane = None
    if table is not None:
        plane = SupportPlane.from_dict(read_json(table, "table plane JSON"), str(table))  # any JSON: its own one-line errors
    files = list_images(images)
    cam = read_camera(camera, image_id=image_id, default_size=image_file_size(files[0]))
    lib = Library.load(library)
    ms = lib.load_models(models)
    opts = PipelineOptions(per_object=per_object, per_plain_object=per_plain_object, max_refine=max_refine, features=features, refine=not no_refine,
                           min_score=min_score, classical_too=proposal_sources(proposals)[1],
                           view_net=str(view_net) if view_net is not None else None)
    if view_net is not None:
        _need_torch()
        view_scorer(opts, lib)  # a bad file fails here, before any image
    proposer = _cnn_proposer(proposals, weights, crf, device, lib.object_ids, str(library))
    t = Table(title=f"finepose estimate: {len(files)} image(s), {len(ms)} objects in the library")
    for col in ("image", "object", "score", "t (mm)", "hidden", "time s"):
        t.add_column(col)
    with _progress() as prog:
        task = prog.add_task("images", total=len(files))

        def shown(res) -> None:
            if not res.estimates:
                t.add_row(res.image.name, "(none found)", "", "", "", f"{res.time_s:.2f}")
            for e in res.estimates:
                t.add_row(res.image.name, f"{e.obj_id} {lib.names.get(e.obj_id, '')}", f"{e.score:.2f}",
                          ", ".join(f"{v:.0f}" for v in e.pose.t), f"{e.extra.get('hidden_fraction', 0):.0%}", f"{res.time_s:.2f}")
            prog.advance(task)

        estimate_images(files, cam, lib, ms, out, opts, on_image=shown, proposer=proposer, processes=workers, table=plane)
    out_console.print(t)
    out_console.print(f"wrote {out}/<image>/poses.json and overlay.png for {len(files)} image(s), and {out}/results.csv")


# ---------------------------------------------------------------- synth
def _parse_range(text: str, what: str) -> tuple[int, int]:
    try:
        parts = [int(x) for x in text.split("-")]
    except ValueError:
        raise FineposeError(f"{what} must be MIN-MAX or N, got {text!r}") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2:
        raise FineposeError(f"{what} must be MIN-MAX or N, got {text!r}")
    return parts[0], parts[1]


@app.command("synth")
def synth_cmd(
    models: Path = typer.Option(..., "--models", help="Mesh folder, BOP models folder or one mesh."),
    out: Path = typer.Option(..., "--out", help="Output BOP dataset folder (replaced when complete)."),
    scenes: int = typer.Option(20, "--scenes", help="Number of scenes (tables)."),
    images_per_scene: int = typer.Option(5, "--images-per-scene", help="Camera views per scene."),
    objects: str = typer.Option("3-6", "--objects", help="Annotated objects per scene, MIN-MAX."),
    distractors: str = typer.Option("1-4", "--distractors", help="Unannotated distractor shapes per scene, MIN-MAX."),
    distractor_models: Optional[Path] = typer.Option(
        None, "--distractor-models",
        help="Mesh folder, BOP models folder or one mesh: other objects that stand in for half the distractor shapes, "
             "unannotated (clutter for training a detector)."),
    distractor_scale: float = typer.Option(1.0, "--distractor-scale", help="--scale of the distractor models."),
    scale: float = typer.Option(1.0, "--scale", help="Multiply mesh coordinates by this to get mm (1000 for metres)."),
    width: int = typer.Option(640, "--width", help="Image width, px."),
    height: int = typer.Option(480, "--height", help="Image height, px."),
    split: str = typer.Option("test", "--split", help="Split folder to write."),
    seed: int = typer.Option(0, "--seed", help="Random seed: the same seed gives the same dataset."),
    rest: str = typer.Option("stable", "--rest", help="stable: objects lie in any stable pose; upright: they stand on their model z axis."),
    detect_symmetries: bool = typer.Option(
        True, "--detect-symmetries/--no-detect-symmetries",
        help="Models that list no symmetries get those of their geometry in the dataset's models_info.json "
             "(as `finepose models symmetries`), so that its evaluation is symmetry-aware."),
) -> None:
    """Generate synthetic tabletop scenes of the models as a BOP dataset (rgb, depth, masks, gt)."""
    from finepose.data.synth import SynthConfig, generate
    from finepose.models import load_models
    from finepose.models.articulated import ArticulatedModel
    from finepose.models.symmetry_detect import with_detected_symmetries
    from finepose.render.renderer import default_renderer

    cfg = SynthConfig(
        scenes=scenes, images_per_scene=images_per_scene, objects=_parse_range(objects, "--objects"),
        distractors=_parse_range(distractors, "--distractors"), width=width, height=height, seed=seed, split=split, rest=rest,
    )
    ms = load_models(models, scale=scale)
    clutter = list(load_models(distractor_models, scale=distractor_scale).values()) if distractor_models is not None else []
    with _progress() as prog:
        bare = [k for k, m in ms.items() if detect_symmetries and not isinstance(m, ArticulatedModel) and not m.has_symmetry]
        task = prog.add_task("symmetries", total=len(bare))
        for k in bare:
            ms[k] = with_detected_symmetries(ms[k])
            prog.advance(task)
        task = prog.add_task("synth", total=scenes * images_per_scene)
        generate(ms, out, cfg, default_renderer(), on_image=lambda: prog.advance(task), distractor_models=clutter)
    out_console.print(f"wrote {out}: {len(ms)} models, {scenes} scenes x {images_per_scene} images")


# ---------------------------------------------------------------- eval
def _parse_options(items: list[str]) -> dict:
    import json as _json

    out = {}
    for item in items:
        if "=" not in item:
            raise FineposeError(f"--option must be KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip().replace("-", "_")] = _json.loads(v)
        except ValueError:
            out[k.strip().replace("-", "_")] = v
    return out


@app.command("eval")
def eval_cmd(
    dataset: Path = typer.Argument(..., help="BOP dataset folder."),
    estimator: str = typer.Option(..., "--estimator", help="Estimator name (init, ...)."),
    tier: str = typer.Option("refine", "--tier", help="refine (init pose given), box (true box given) or full (image only)."),
    out: Path = typer.Option(..., "--out", help="Output folder: results.csv, per_target.csv, summary.json, report.html."),
    split: str = typer.Option("test", "--split", help="Split folder."),
    targets: Optional[Path] = typer.Option(None, "--targets", help="BOP targets JSON (default: the dataset's test_targets_bop19.json, else every instance >= 10% visible)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N images (by scene and image id)."),
    init_rot_deg: float = typer.Option(15.0, "--init-rot-deg", help="refine tier: initial rotation error, deg."),
    init_trans_frac: float = typer.Option(0.1, "--init-trans-frac", help="refine tier: sideways shift, x diameter."),
    init_depth_frac: float = typer.Option(0.05, "--init-depth-frac", help="refine tier: depth shift, x z."),
    init_joint_deg: float = typer.Option(20.0, "--init-joint-deg", help="refine tier, articulated objects: offset of every revolute joint, deg (prismatic joints: 20% of their range)."),
    oracle_mask: bool = typer.Option(False, "--oracle-mask", help="Also give the estimator the true visible mask."),
    oracle_table: bool = typer.Option(False, "--oracle-table", help="full tier: also give the estimator the table plane (the world's z = 0 of scene_camera.json's cam_R_w2c / cam_t_w2c, as finepose synth writes; without them the plane most annotated objects rest on by their true poses)."),
    workers: int = typer.Option(1, "--workers", help="Local Dask worker processes (1: run in this process); the full tier of pipeline and nearest-exemplar puts them on each image in turn instead."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Address of a running Dask scheduler (instead of --workers)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the initial-pose perturbations."),
    option: list[str] = typer.Option([], "--option", help="Estimator option KEY=VALUE (repeatable)."),
    overlays: int = typer.Option(6, "--overlays", help="How many overlay images the report shows."),
) -> None:
    """Evaluate an estimator on a BOP dataset (tiers refine, box, full) and write metrics and a report."""
    from finepose.evaluate.bench import EvalConfig, run_eval, select_jobs
    from finepose.evaluate.report import write_outputs
    from finepose.data.bop import BopDataset

    if workers < 1:
        raise FineposeError(f"--workers must be at least 1, got {workers}")
    cfg = EvalConfig(
        dataset=str(dataset), estimator=estimator, tier=tier, split=split, targets=str(targets) if targets else None,
        limit=limit, init_rot_deg=init_rot_deg, init_trans_frac=init_trans_frac, init_depth_frac=init_depth_frac,
        init_joint_deg=init_joint_deg,
        oracle_mask=oracle_mask, oracle_table=oracle_table, seed=seed, options=_parse_options(option),
    )
    n_jobs = len(select_jobs(BopDataset(dataset, split), cfg.targets, limit)[0])
    with _progress() as prog:
        task = prog.add_task(f"eval {estimator}/{tier}", total=n_jobs)
        outcome = run_eval(cfg, workers=workers, scheduler=scheduler, on_image=lambda: prog.advance(task))
    write_outputs(outcome, out, overlays=overlays)
    m = outcome.summary["metrics"]
    t = Table(title=f"{estimator} / {tier}: {outcome.summary['n_images']} images, {outcome.summary['n_targets_counted']} targets")
    t.add_column("metric")
    t.add_column("value", justify="right")
    for k in ("ar_mspd", "ar_mssd", "ar_vsd", "recall_adds_0.1d", "rot_err_deg_median", "trans_err_mm_median",
              "within_5deg_5cm", "within_6deg", "coarse_within_20deg", "classification_accuracy",
              "detection_precision", "detection_recall", "joint_err_median", "within_5deg_joint3_mspd5px"):
        if k not in m:
            continue
        v = m.get(k)
        t.add_row(k, "–" if v is None else f"{v:.3f}")
    tm = outcome.summary["timing"]
    t.add_row("per object s (median / p90)", f"{tm['per_object_s_median']:.3f} / {tm['per_object_s_p90']:.3f}" if tm["per_object_s_median"] is not None else "–")
    if tm.get("per_image_s_median") is not None:
        t.add_row("per image s (median)", f"{tm['per_image_s_median']:.3f}")
    out_console.print(t)
    if outcome.summary["failures"]:
        console.print(f"{len(outcome.summary['failures'])} image(s) failed; see summary.json")
    out_console.print(f"wrote {out}/summary.json, results.csv, per_target.csv, report.html")


# ---------------------------------------------------------------- models
@models_app.command("info")
def models_info_cmd(
    models: Path = typer.Argument(..., help="Mesh file, folder of meshes, or BOP models folder."),
    scale: float = typer.Option(1.0, "--scale", help="Multiply coordinates by this to get mm."),
) -> None:
    """List models with their size, colour and symmetries."""
    from finepose.models import load_models

    ms = load_models(models, scale=scale)
    t = Table(title=str(models))
    for col in ("id", "name", "vertices", "faces", "diameter mm", "size mm", "colour", "symmetries"):
        t.add_column(col)
    for m in ms.values():
        colour = "texture" if m.texture is not None else ("vertex" if m.vertex_colors is not None else "-")
        syms = f"{len(m.symmetries_discrete)} discrete" + (f", {len(m.symmetries_continuous)} continuous" if m.symmetries_continuous else "")
        t.add_row(str(m.obj_id), m.name, str(len(m.vertices)), str(len(m.faces)), f"{m.diameter_mm:.1f}",
                  " x ".join(f"{s:.0f}" for s in m.bbox_size), colour, syms)
    out_console.print(t)


@models_app.command("symmetries")
def models_symmetries_cmd(
    models: Path = typer.Argument(..., help="BOP models folder (models_info.json is updated) or any models path with --out."),
    scale: float = typer.Option(1.0, "--scale", help="Multiply coordinates by this to get mm."),
    tol: float = typer.Option(0.025, "--tol", help="Largest surface deviation (95th percentile) of a symmetry, x diameter."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write the models_info.json here instead of updating the folder's."),
    keep: bool = typer.Option(False, "--keep-existing", help="Leave models that already list symmetries as they are."),
) -> None:
    """Detect discrete and continuous symmetries from the meshes and write them the BOP way."""
    from finepose.data.io import read_json, write_json
    from finepose.models import load_models
    from finepose.models.symmetry_detect import detect_symmetries

    is_bop = models.is_dir() and (models / "models_info.json").is_file()
    if not is_bop and out is None:
        raise FineposeError(f"{models}: not a BOP models folder (no models_info.json); say where to write with --out")
    ms = load_models(models, scale=scale)
    info = read_json(models / "models_info.json") if is_bop else {str(k): m.models_info() for k, m in ms.items()}
    t = Table(title=f"symmetries of {models} (tolerance {tol:.3f} x diameter)")
    for col in ("id", "name", "continuous", "discrete", "closest candidate"):
        t.add_column(col)
    with _progress() as prog:
        task = prog.add_task("symmetries", total=len(ms))
        for k, m in ms.items():
            entry = info.setdefault(str(k), m.models_info())
            if keep and (entry.get("symmetries_discrete") or entry.get("symmetries_continuous")):
                prog.advance(task)
                continue
            rep = detect_symmetries(m, tol_frac=tol)
            entry.pop("symmetries_discrete", None)
            entry.pop("symmetries_continuous", None)
            if rep.discrete:
                entry["symmetries_discrete"] = [T.reshape(-1).tolist() for T in rep.discrete]
            if rep.continuous:
                entry["symmetries_continuous"] = rep.continuous
            best = min(rep.errors.items(), key=lambda kv: kv[1])
            t.add_row(str(k), m.name, str(len(rep.continuous)), str(len(rep.discrete)), f"{best[0]}: {best[1]:.4f}")
            prog.advance(task)
    target = out if out is not None else models / "models_info.json"
    write_json(target, info)
    out_console.print(t)
    out_console.print(f"wrote {target}")


@library_app.command("build")
def library_build_cmd(
    models: Path = typer.Option(..., "--models", help="Mesh folder, BOP models folder or one mesh."),
    out: Path = typer.Option(..., "--out", help="Library file to write (.npz)."),
    scale: float = typer.Option(1.0, "--scale", help="Multiply mesh coordinates by this to get mm."),
    views: str = typer.Option("thesis", "--views", help="thesis (181 views, upper hemisphere), ico1, ico2, ico3; add -full for the whole sphere (objects lying on any side)."),
    crop_px: int = typer.Option(64, "--crop-px", help="Exemplar crop size (px), a multiple of 8."),
    seed: int = typer.Option(0, "--seed", help="Seed of the background samples and GMM fits."),
    joint_step_deg: float = typer.Option(60.0, "--joint-step-deg", help="Articulated (URDF) models: render every view at joint values this far apart (each revolute joint's range in parts of at most this)."),
) -> None:
    """Render exemplar views of every model and train the classifiers; save one library file."""
    import time

    from finepose.coarse.library import build_library
    from finepose.models import load_models
    from finepose.render.renderer import default_renderer

    if crop_px < 32 or crop_px % 8:
        raise FineposeError(f"--crop-px must be a multiple of 8 and at least 32, got {crop_px}")
    if not joint_step_deg > 0:
        raise FineposeError(f"--joint-step-deg must be positive, got {joint_step_deg}")
    ms = load_models(models, scale=scale)
    t0 = time.perf_counter()
    with _progress() as prog:
        task = prog.add_task("library", total=len(ms))
        lib = build_library(ms, default_renderer(), views=views, crop_px=crop_px, seed=seed,
                            on_object=lambda _: prog.advance(task), models_source=str(models.resolve()), models_scale=scale,
                            joint_step_deg=joint_step_deg)
    lib.save(out)
    dt = time.perf_counter() - t0
    out_console.print(f"wrote {out}: {len(ms)} objects, {len(lib)} exemplars ({views}), {dt:.1f} s ({dt / len(ms):.1f} s per object)")


# ---------------------------------------------------------------- CNN proposals
def _need_torch() -> None:
    from importlib.util import find_spec

    missing = [m for m in ("torch", "torchvision", "pydensecrf") if find_spec(m) is None]
    if missing:
        raise FineposeError(f"the CNN commands need {', '.join(missing)}: pip install 'finepose[cnn]'")


@app.command("train-seg")
def train_seg_cmd(
    dataset: Path = typer.Argument(..., help="BOP folder with mask_visib/ (e.g. from finepose synth) or a VOC 2012 / SBD folder."),
    out: Path = typer.Option(..., "--out", help="Checkpoint to write (.pt); an unfinished one there is resumed."),
    variant: str = typer.Option("deconv", "--variant", help="deconv, vkn-hole or vkn-hole-skip."),
    backbone: str = typer.Option("resnet18", "--backbone", help="vgg16 (the thesis), resnet18 or mobilenet_v3."),
    split: Optional[str] = typer.Option(None, "--split", help="Split folder or image list (default: train, else test)."),
    epochs: float = typer.Option(1.0, "--epochs", help="Passes over the data (unless --iterations)."),
    iterations: Optional[int] = typer.Option(None, "--iterations", help="Total SGD iterations."),
    optimizer: str = typer.Option("sgd", "--optimizer", help="sgd (the thesis: momentum 0.9) or adamw."),
    lr: float = typer.Option(0.001, "--lr", help="Base learning rate (thesis: 0.001)."),
    lr_step: int = typer.Option(2000, "--lr-step", help="Divide the lr by 10 every this many iterations."),
    warmup: int = typer.Option(0, "--warmup", help="Iterations of linear lr warm-up from lr/10."),
    weight_decay: float = typer.Option(0.0005, "--weight-decay", help="Weight decay (thesis: 0.0005; decoupled with adamw)."),
    last_layer_lr_mult: float = typer.Option(10.0, "--last-layer-lr-mult", help="lr factor of the output layers (thesis: 10)."),
    batch_size: int = typer.Option(2, "--batch-size", help="Images per batch."),
    rois_per_image: int = typer.Option(128, "--rois-per-image", help="RoIs sampled per image."),
    mask_rois_per_image: Optional[int] = typer.Option(None, "--mask-rois-per-image",
                                                      help="The mask branch trains on at most this many positive RoIs per image (default: all)."),
    min_side_px: int = typer.Option(480, "--min-side-px", help="Images are scaled to this short side."),
    max_side_px: int = typer.Option(640, "--max-side-px", help="... and at most this long side."),
    hflip: bool = typer.Option(False, "--hflip", help="Random horizontal flips (off: mirrored objects do not exist)."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    threads: Optional[int] = typer.Option(None, "--threads", help="CPU threads for torch."),
    seed: int = typer.Option(0, "--seed", help="Seed of the weights, sample order and augmentation."),
    init_weights: Optional[Path] = typer.Option(None, "--init-weights", help="Backbone weights from a local torchvision state dict."),
    from_weights: Optional[Path] = typer.Option(
        None, "--from-weights",
        help="Start from this finepose network (the same variant, backbone and classes; e.g. the shipped one) and fine-tune it."),
    time_budget_min: Optional[float] = typer.Option(None, "--time-budget-min", help="Stop (resumable) after this many minutes."),
    keep_every: Optional[int] = typer.Option(None, "--keep-every", help="Also keep <out>.itNNNNN.pt every this many iterations."),
    restart: bool = typer.Option(False, "--restart", help="Start afresh even if --out holds an unfinished checkpoint."),
) -> None:
    """Train a CNN region-proposal network; writes the checkpoint, a loss-curve PNG and a summary JSON."""
    _need_torch()
    import time

    from finepose.cnn.datasets import open_dataset
    from finepose.cnn.train import TrainConfig, plot_losses, train_seg
    from finepose.data.io import write_json

    cfg = TrainConfig(variant=variant, backbone=backbone, optimizer=optimizer, weight_decay=weight_decay,
                      last_layer_lr_mult=last_layer_lr_mult, epochs=epochs, iterations=iterations, batch_size=batch_size,
                      rois_per_image=rois_per_image, lr=lr, lr_step=lr_step, warmup=warmup, min_side_px=min_side_px,
                      max_side_px=max_side_px, hflip=hflip, seed=seed, device=device, threads=threads,
                      time_budget_min=time_budget_min, keep_every=keep_every, mask_rois_per_image=mask_rois_per_image,
                      from_weights=str(from_weights) if from_weights is not None else None)
    ds = open_dataset(dataset, split, require_masks=True)
    t0 = time.perf_counter()
    with _progress() as prog:
        task = prog.add_task(f"train {variant}/{backbone}", total=cfg.total_iterations(len(ds)))

        def step(it: int, total: int, rec: dict) -> None:
            prog.update(task, completed=it, description=f"train {variant}/{backbone} loss {rec['loss']:.3f}")

        ck = train_seg(ds, out, cfg, init_weights=init_weights, restart=restart, on_iteration=step)
    dt = time.perf_counter() - t0
    curve = out.with_suffix(".loss.png")
    if ck.losses:
        plot_losses(ck.losses, curve, title=f"{variant} / {backbone}, {len(ds)} images")
    tail = ck.losses[-100:]
    summary = {"dataset": str(dataset), "images": len(ds), "classes": ck.spec.class_names, "iterations": ck.iteration,
               "complete": ck.complete, "this_run_s": round(dt, 1), "config": ck.train_config,
               "final_losses_mean_last_100": {k: round(sum(r[k] for r in tail) / len(tail), 4) for k in tail[0]} if tail else {}}
    write_json(out.with_suffix(".train.json"), summary)
    state = "done" if ck.complete else "stopped (resume with the same command)"
    out_console.print(f"{state}: {out} at iteration {ck.iteration}; {curve}, {out.with_suffix('.train.json')} ({dt:.0f} s)")


@app.command("train-views")
def train_views_cmd(
    datasets: list[Path] = typer.Argument(..., help="BOP folders with mask_visib/ (e.g. from finepose synth) showing the library's objects."),
    library: Path = typer.Option(..., "--library", help="The exemplar library the network scores (finepose library build)."),
    out: Path = typer.Option(..., "--out", help="View network to write (.pt)."),
    models: Optional[Path] = typer.Option(None, "--models", help="The library's models, for their symmetries (default: where the library was built from)."),
    split: Optional[str] = typer.Option(None, "--split", help="Split folder (default: train, else test)."),
    iterations: int = typer.Option(5000, "--iterations", help="Training steps (batches of --batch-size crops)."),
    batch_size: int = typer.Option(64, "--batch-size", help="Crops per step."),
    lr: float = typer.Option(0.001, "--lr", help="AdamW learning rate (cosine-annealed to 0)."),
    threads: int = typer.Option(2, "--threads", help="CPU threads for torch."),
    seed: int = typer.Option(0, "--seed", help="Seed of the weights, crops and augmentation."),
    proposal_masks: bool = typer.Option(False, "--proposal-masks", help="Also train on the classical proposals' masks and boxes of the objects they cover (runs the proposals on every training image, about 1 s each)."),
) -> None:
    """Train a view network for a library: a learned score of each exemplar and roll that joins the
    coarse hypotheses (finepose estimate --view-net, finepose eval --option view_net=FILE)."""
    _need_torch()
    from threadpoolctl import threadpool_limits

    from finepose.cnn.views import ViewCrops, ViewTrainConfig, model_symmetries, train_view_net, view_training_crops
    from finepose.cnn.train import plot_losses
    from finepose.coarse.library import Library
    from finepose.data.io import write_json
    from finepose.pipeline import classical_proposals

    if iterations < 1 or batch_size < 1:
        raise FineposeError(f"--iterations and --batch-size must be at least 1, got {iterations} and {batch_size}")
    lib = Library.load(library)
    ms = lib.load_models(models)
    proposer = (lambda image, camera: classical_proposals(image, camera, lib, ms, threads=threads)) if proposal_masks else None
    parts = []
    with _progress() as prog:
        with threadpool_limits(1):  # small arrays, and the proposals run as in the pipeline
            for d in datasets:
                task = prog.add_task(f"crops {d.name}", total=None)
                parts.append(view_training_crops(d, lib.object_ids, split, on_image=lambda: prog.advance(task), proposer=proposer))
        crops = ViewCrops.concat(parts)
        cfg = ViewTrainConfig(iterations=iterations, batch_size=batch_size, lr=lr, seed=seed, threads=threads)
        task = prog.add_task("train views", total=iterations)

        def step(it: int, loss: float) -> None:
            prog.update(task, completed=it, description=f"train views loss {loss:.3f}")

        summary, losses = train_view_net(lib, crops, model_symmetries(ms), out, cfg, on_step=step)
    curve = out.with_suffix(".loss.png")
    plot_losses([{"loss": v} for v in losses], curve, title=f"view network, {len(crops)} objects")
    summary.update(datasets=[str(d) for d in datasets], library=str(library), proposal_masks=proposal_masks)
    write_json(out.with_suffix(".train.json"), summary)
    out_console.print(f"wrote {out} ({len(crops)} objects, {iterations} steps, {summary['train_s']:.0f} s); {curve}, "
                      f"{out.with_suffix('.train.json')}")


def _crf_option(crf: bool, crf_params: Optional[Path]):
    from finepose.cnn.crf import CrfParams

    if crf_params is not None:
        from finepose.data.io import read_json

        return CrfParams.from_dict(read_json(crf_params, "CRF parameters file").get("crf", {}))
    return CrfParams() if crf else None


@app.command("segment")
def segment_cmd(
    images: list[Path] = typer.Argument(..., help="RGB images or folders of them."),
    weights: Path = typer.Option(..., "--weights", help="Checkpoint from finepose train-seg."),
    out: Path = typer.Option(..., "--out", help="Output folder: <image>/masks/*.png, <image>/instances.json, <image>/overlay.png."),
    crf: bool = typer.Option(False, "--crf", help="Refine the masks with the dense CRF (default settings)."),
    crf_params: Optional[Path] = typer.Option(None, "--crf-params", help="CRF settings JSON from finepose crf-tune (implies --crf)."),
    score_threshold: float = typer.Option(0.5, "--score-threshold", help="Drop detections below this confidence."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
) -> None:
    """Instance masks of the network's classes in images, with an overlay per image."""
    _need_torch()
    from finepose.cnn.infer import Segmenter, draw_instances
    from finepose.data.bop import write_mask_png
    from finepose.data.io import atomic_path, read_image, write_image, write_json
    from finepose.pipeline import list_images

    files = list_images(images)
    for f in files:
        read_image(f)
    seg = Segmenter(weights, device=device, score_threshold=score_threshold, crf=_crf_option(crf, crf_params))
    t = Table(title=f"finepose segment: {len(files)} image(s), {seg.spec.variant}/{seg.spec.backbone}")
    for col in ("image", "class", "score", "box", "area px", "time s"):
        t.add_column(col)
    with _progress() as prog:
        task = prog.add_task("images", total=len(files))
        for f in files:
            import time

            image = read_image(f)
            t0 = time.perf_counter()
            inst = seg.segment(image)
            dt = time.perf_counter() - t0
            with atomic_path(out / f.stem) as d:
                (d / "masks").mkdir(parents=True)
                rows = []
                for k, i in enumerate(inst):
                    write_mask_png(d / "masks" / f"{k:03d}_{i.name}.png", i.mask)
                    rows.append({"class": i.name, "obj_id": i.obj_id, "score": round(i.score, 4),
                                 "box_xyxy": [round(v, 1) for v in i.box], "area_px": int(i.mask.sum()), "mask": f"masks/{k:03d}_{i.name}.png"})
                    t.add_row(f.name, i.name, f"{i.score:.2f}", ", ".join(f"{v:.0f}" for v in i.box), str(int(i.mask.sum())), f"{dt:.2f}")
                if not inst:
                    t.add_row(f.name, "(none found)", "", "", "", f"{dt:.2f}")
                write_json(d / "instances.json", {"image": str(f), "weights": str(weights), "crf": seg.crf.to_dict() if seg.crf else None,
                                                  "time_s": round(dt, 3), "instances": rows})
                write_image(d / "overlay.png", draw_instances(image, inst))
            prog.advance(task)
    out_console.print(t)
    out_console.print(f"wrote {out}/<image>/instances.json, masks/ and overlay.png")


def _open_seg_dataset(dataset: Path, split: Optional[str], seg):
    from finepose.cnn.datasets import BopSegDataset, open_dataset
    from finepose.cnn.evaluate import check_classes

    ds = open_dataset(dataset, split, obj_ids=seg.spec.obj_ids)
    if isinstance(ds, BopSegDataset) and seg.spec.obj_ids is None:
        raise FineposeError(f"{seg.weights}: weights for classes {seg.class_names[:5]}..., not for a BOP dataset's objects")
    if isinstance(ds, BopSegDataset):
        annotated = {g.obj_id for im in ds.images for g in im.gt}
        if not annotated & set(seg.spec.obj_ids):
            raise FineposeError(f"{seg.weights}: weights for objects {seg.spec.obj_ids}, none annotated in {dataset}")
    check_classes(ds, seg, str(dataset))
    return ds


def _subset(n: int, max_images: Optional[int], seed: int = 0) -> list[int]:
    import numpy as np

    if max_images is None or max_images >= n:
        return list(range(n))
    return sorted(np.random.default_rng(seed).choice(n, size=max_images, replace=False).tolist())


@app.command("eval-seg")
def eval_seg_cmd(
    dataset: Path = typer.Argument(..., help="BOP folder (masks optional: without them only box AP) or VOC / SBD folder."),
    weights: list[Path] = typer.Option(..., "--weights", help="Checkpoint(s) to compare (repeat the option)."),
    out: Path = typer.Option(..., "--out", help="Summary JSON to write (and a Markdown table beside it, .md)."),
    split: Optional[str] = typer.Option(None, "--split", help="Split folder or image list (default: test for BOP, val for VOC)."),
    crf: bool = typer.Option(False, "--crf", help="Also score with the dense CRF."),
    crf_params: Optional[Path] = typer.Option(None, "--crf-params", help="CRF settings from finepose crf-tune (implies --crf)."),
    max_images: Optional[int] = typer.Option(None, "--max-images", help="Score a seeded random subset of this many images."),
    score_threshold: float = typer.Option(0.05, "--score-threshold", help="Detections kept for AP (low: AP ranks by score)."),
    mask_threshold_score: float = typer.Option(0.5, "--iou-score-threshold", help="Detections painted into the class map for mean IoU."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
) -> None:
    """Mean IoU per class (VOC confusion matrix), mask AP and box AP (COCO) of each network,
    with and without the dense CRF: a Table 4.1-style comparison."""
    _need_torch()
    from finepose.cnn.evaluate import evaluate_outputs, network_outputs
    from finepose.cnn.infer import Segmenter
    from finepose.data.io import atomic_path, write_json

    params = _crf_option(crf, crf_params)
    split = split or ("val" if (dataset / "JPEGImages").is_dir() or (dataset / "inst").is_dir() else None)
    rows, table = [], Table(title=f"finepose eval-seg: {dataset}")
    for col in ("network", "CRF", "mean IoU", "mask AP50", "mask AP", "box AP50", "box AP", "net s/img", "CRF s/img"):
        table.add_column(col)
    for w in weights:
        seg = Segmenter(w, device=device, score_threshold=score_threshold)
        ds = _open_seg_dataset(dataset, split, seg)
        idx = _subset(len(ds), max_images)
        with _progress() as prog:
            task = prog.add_task(f"{w.name}: network", total=len(idx))
            outputs = network_outputs(ds, seg, idx, on_image=lambda: prog.advance(task))
            for setting, p in [("none", None)] + ([("crf", params)] if params is not None else []):
                t2 = prog.add_task(f"{w.name}: score ({setting})", total=len(idx))
                # AP ranks every detection; mean IoU paints the confident ones only.
                sc = evaluate_outputs(ds, seg, outputs, p, setting, on_image=lambda: prog.advance(t2),
                                      iou_score_threshold=mask_threshold_score)
                rec = {"weights": str(w), "variant": seg.spec.variant, "backbone": seg.spec.backbone,
                       "crf": p.to_dict() if p else None, **sc.to_dict()}
                rows.append(rec)
                fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
                table.add_row(f"{seg.spec.variant}/{seg.spec.backbone}", setting, fmt(sc.mean_iou),
                              fmt(sc.mask_ap["AP50"] if sc.mask_ap else None), fmt(sc.mask_ap["AP"] if sc.mask_ap else None),
                              fmt(sc.box_ap["AP50"]), fmt(sc.box_ap["AP"]), f"{sc.net_s_per_image:.2f}", f"{sc.crf_s_per_image:.2f}")
    write_json(out, {"dataset": str(dataset), "split": split, "images": len(idx), "results": rows})
    with atomic_path(out.with_suffix(".md")) as tmp:
        lines = ["| network | CRF | mean IoU | mask AP50 | mask AP | box AP50 | box AP | net s/img | CRF s/img |", "|" + "---|" * 9]
        for r in rows:
            m = r["mask_ap"] or {}
            lines.append(f"| {r['variant']}/{r['backbone']} | {'yes' if r['crf'] else 'no'} | {r['mean_iou'] if r['mean_iou'] is not None else '-'} | "
                         f"{m.get('AP50', '-')} | {m.get('AP', '-')} | {r['box_ap']['AP50']} | {r['box_ap']['AP']} | "
                         f"{r['net_s_per_image']} | {r['crf_s_per_image']} |")
        tmp.write_text("\n".join(lines) + "\n")
    out_console.print(table)
    out_console.print(f"wrote {out} and {out.with_suffix('.md')}")


@app.command("crf-tune")
def crf_tune_cmd(
    dataset: Path = typer.Argument(..., help="Validation data with masks (BOP or VOC / SBD)."),
    weights: Path = typer.Option(..., "--weights", help="Checkpoint from finepose train-seg."),
    out: Path = typer.Option(..., "--out", help="CRF settings JSON to write (use with --crf-params)."),
    split: Optional[str] = typer.Option(None, "--split", help="Validation split (default: test for BOP, val for VOC)."),
    max_images: Optional[int] = typer.Option(30, "--max-images", help="Validation images used (seeded subset)."),
    score_threshold: float = typer.Option(0.5, "--score-threshold", help="Detections painted into the class maps."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
) -> None:
    """Pick the dense CRF's appearance weight and widths by mean IoU on a validation split."""
    _need_torch()
    from finepose.cnn.crf import crf_grid
    from finepose.cnn.evaluate import crf_tune, evaluate_outputs, network_outputs
    from finepose.cnn.infer import Segmenter
    from finepose.data.io import write_json

    seg = Segmenter(weights, device=device, score_threshold=score_threshold)
    split = split or ("val" if (dataset / "JPEGImages").is_dir() or (dataset / "inst").is_dir() else None)
    ds = _open_seg_dataset(dataset, split, seg)
    if not ds.has_masks:
        raise FineposeError(f"{dataset}: no instance masks; crf-tune needs them")
    idx = _subset(len(ds), max_images)
    grid = crf_grid()
    with _progress() as prog:
        task = prog.add_task("network", total=len(idx))
        outputs = network_outputs(ds, seg, idx, on_image=lambda: prog.advance(task))
        t2 = prog.add_task("CRF settings", total=len(grid))
        best, scored = crf_tune(ds, seg, outputs, grid, on_setting=lambda: prog.advance(t2))
    none = evaluate_outputs(ds, seg, outputs, None, "none", ap=False).mean_iou
    top = sorted(scored, key=lambda x: -x[1])
    write_json(out, {"crf": best.to_dict(), "weights": str(weights), "dataset": str(dataset), "images": len(idx),
                     "mean_iou_without_crf": none, "grid": [{**p.to_dict(), "mean_iou": v} for p, v in top]})
    t = Table(title=f"crf-tune: {len(idx)} validation images, mean IoU without CRF {none:.4f}")
    for col in ("appearance weight", "sxy px", "srgb", "mean IoU"):
        t.add_column(col)
    for p, v in top[:8]:
        t.add_row(f"{p.appearance_weight:g}", f"{p.appearance_sxy:g}", f"{p.appearance_srgb:g}", f"{v:.4f}")
    out_console.print(t)
    out_console.print(f"wrote {out}")


def main() -> None:
    """Entry point of the ``finepose`` console script: bad input ends in one line, exit code 2."""
    try:
        app()
    except (FineposeError, RenderError) as exc:
        console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:
        console.print("interrupted")
        sys.exit(130)


if __name__ == "__main__":
    main()
