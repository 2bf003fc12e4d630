"""``finepose eval``: one harness for every estimator and tier, image by image, serial or on Dask.

Each image is one job. A job's result depends only on the configuration and the image (its random
numbers are seeded by ``(seed, scene_id, im_id, gt_id)``), so any number of workers, local or on a
cluster, gives exactly the serial result.
"""

from __future__ import annotations

import math
import time
import traceback
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable

import numpy as np
from scipy.spatial.transform import Rotation

from finepose.data.bop import BopDataset, BopImage, BopResult
from finepose.errors import FineposeError
from finepose.estimate import Estimate
from finepose.evaluate import metrics as M
from finepose.evaluate.estimators import TIERS, TargetInput, coerce_option, get_estimator_class
from finepose.geometry.pose import Pose
from finepose.geometry.projection import projected_box


@dataclass
class EvalConfig:
    """Everything that defines an evaluation run (and so its results)."""

    dataset: str
    estimator: str
    tier: str = "refine"
    split: str = "test"
    targets: str | None = None
    limit: int | None = None
    init_rot_deg: float = 15.0
    init_trans_frac: float = 0.1
    init_depth_frac: float = 0.05
    oracle_mask: bool = False
    oracle_table: bool = False
    init_joint_deg: float = 20.0
    seed: int = 0
    options: dict[str, Any] = field(default_factory=dict)

    def key(self) -> tuple:
        return tuple(sorted((k, str(v)) for k, v in asdict(self).items()))


@dataclass
class ImageJob:
    scene_id: int
    im_id: int
    gt_ids: list[int]  # target instances (indices into scene_gt.json)


# ---------------------------------------------------------------- targets and perturbation
def select_jobs(ds: BopDataset, targets_path: str | None = None, limit: int | None = None) -> tuple[list[ImageJob], str]:
    """Target instances grouped by image, in (scene, image) order, and where they came from.

    BOP'19 ``test_targets_bop19.json`` (or ``targets_path``) picks, per listed (image, object), the
    ``inst_count`` instances of that object with the largest visible fraction; without a targets
    file every instance at least 10% visible is a target."""
    targets = ds.targets(targets_path) if (targets_path or ds.split == "test") else None
    jobs: list[ImageJob] = []
    if targets is not None:
        source = str(targets_path or ds.root / "test_targets_bop19.json")
        by_image: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for t in targets:
            by_image.setdefault((t["scene_id"], t["im_id"]), []).append((t["obj_id"], t.get("inst_count", 1)))
        for (sid, iid) in sorted(by_image):
            if sid not in ds.scene_ids():
                continue
            im = ds.image(sid, iid)
            chosen: list[int] = []
            for obj_id, count in by_image[sid, iid]:
                cands = sorted((g for g in im.gt if g.obj_id == obj_id), key=lambda g: -g.visib_fract)
                chosen += [g.gt_id for g in cands[:count]]
            if chosen:
                jobs.append(ImageJob(sid, iid, sorted(chosen)))
    else:
        source = f"every instance with visib_fract >= {M.VISIB_MIN}"
        for im in ds.images():
            if im.gt and not im.gt[0].info:
                raise FineposeError(f"{im.scene_dir}: no scene_gt_info.json (run: finepose bop gt-info {ds.root})")
            chosen = [g.gt_id for g in im.gt if g.visib_fract >= M.VISIB_MIN]
            if chosen:
                jobs.append(ImageJob(im.scene_id, im.im_id, chosen))
    if limit is not None:
        jobs = jobs[: max(0, int(limit))]
    if not jobs:
        raise FineposeError(f"{ds.root}: no evaluation targets")
    return jobs, source


def perturb_pose(gt: Pose, diameter_mm: float, rng: np.random.Generator, rot_deg: float, trans_frac: float, depth_frac: float) -> Pose:
    """The refine tier's initial pose: the truth turned by exactly ``rot_deg`` about a uniformly
    random axis (through the model origin), shifted sideways by ``trans_frac`` x diameter in a random
    direction and in depth by ``depth_frac`` x z with a random sign."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(axis * np.radians(rot_deg)).as_matrix() @ gt.R
    a = rng.uniform(0, 2 * np.pi)
    t = gt.t + np.array([np.cos(a), np.sin(a), 0.0]) * trans_frac * diameter_mm
    t[2] += (1 if rng.uniform() < 0.5 else -1) * depth_frac * gt.t[2]
    return Pose(R, t)


def target_rng(seed: int, scene_id: int, im_id: int, gt_id: int) -> np.random.Generator:
    """The random generator of one target's refine-tier start (:func:`perturb_pose`): the same
    start for a target whatever else the run holds."""
    return np.random.default_rng([seed, scene_id, im_id, gt_id])


# ---------------------------------------------------------------- worker side
class _WorkerState:
    """What a worker process keeps between jobs of one run (dataset, models, estimator, renderer)."""

    def __init__(self, cfg: EvalConfig):
        from finepose.render.renderer import default_renderer

        self.ds = BopDataset(cfg.dataset, cfg.split)
        self.models = self.ds.load_models()
        cls = get_estimator_class(cfg.estimator)
        if cfg.tier not in cls.tiers:
            raise FineposeError(f"estimator {cfg.estimator!r} supports tier {', '.join(cls.tiers)}, not {cfg.tier!r}")
        self.estimator = cls(self.models, **cfg.options)
        self.has_coarse = cls.has_coarse
        self.renderer = default_renderer()
        # MSSD/MSPD take a maximum and ADD a mean: a spread subsample suffices. ADD-S searches the
        # truth for nearest points, which a sparse subsample inflates: it searches every vertex.
        from finepose.models.articulated import ArticulatedModel

        # Articulated objects' points depend on the joint values: taken per target instead.
        rigid = {k: m for k, m in self.models.items() if not isinstance(m, ArticulatedModel)}
        self.points = {k: m.eval_points(5000) for k, m in rigid.items()}
        self.dense = {k: m.vertices.astype(np.float64) for k, m in rigid.items()}
        self.syms = {k: m.symmetry_transforms() for k, m in rigid.items()}


_STATE: dict[tuple, _WorkerState] = {}


def _state(cfg: EvalConfig) -> _WorkerState:
    k = cfg.key()
    if k not in _STATE:
        _STATE.clear()
        _STATE[k] = _WorkerState(cfg)
    return _STATE[k]


def _articulated_metrics(model, im: BopImage, gt, est: Estimate) -> dict[str, Any]:
    """Pose errors of an articulated target on its vertices at the estimated and the true joint
    values, and the joint errors (deg / mm)."""
    q_gt = model.check_q(gt.extra.get("joints", {}), "scene_gt joints")
    q_est = model.check_q(est.extra.get("joints", model.default_q()), "estimated joints")
    V_gt, V_est = model.vertices(q_gt), model.vertices(q_est)
    keep = np.linspace(0, len(V_gt) - 1, min(len(V_gt), 5000)).astype(int)
    err = M.paired_point_errors(est.pose.apply(V_est[keep]), gt.pose.apply(V_gt[keep]), im.camera.K)
    je = model.joint_errors(q_est, q_gt)
    return {**err, "joint_err": je, "joint_err_max": max(je.values()) if je else 0.0, "est_joints": q_est, "gt_joints": q_gt}


def target_metrics(st: _WorkerState, im: BopImage, gt, est: Estimate | None, depth: np.ndarray | None) -> dict[str, Any]:
    """Every metric of one target; errors are ``inf`` where there is no usable estimate."""
    from finepose.models.articulated import ArticulatedModel

    model = st.models[gt.obj_id]
    K = im.camera.K
    articulated = isinstance(model, ArticulatedModel)
    pts, syms = (None, (np.eye(3)[None], np.zeros((1, 3)))) if articulated else (st.points[gt.obj_id], st.syms[gt.obj_id])
    row: dict[str, Any] = {
        "scene_id": im.scene_id, "im_id": im.im_id, "obj_id": gt.obj_id, "gt_id": gt.gt_id,
        "visib_fract": gt.visib_fract, "diameter_mm": model.diameter_mm,
        "gt_R": gt.pose.R.reshape(-1).tolist(), "gt_t": gt.pose.t.tolist(),
    }
    inf = math.inf
    ok = est is not None and est.ok and est.pose.t[2] > 0
    row.update({
        "est_obj_id": est.obj_id if est is not None else None,
        "score": est.score if est is not None else 0.0,
        "time_s": est.time_s if est is not None else 0.0,
        "failed": (est.failed or ("no pose" if est.pose is None else None)) if est is not None else "no estimate",
        "est_R": est.pose.R.reshape(-1).tolist() if ok else None, "est_t": est.pose.t.tolist() if ok else None,
        "re": est.re if est is not None else math.nan, "rmse": est.rmse if est is not None else math.nan,
        "iterations": est.iterations if est is not None else 0,
        "error_trace": list(est.error_trace) if est is not None else [],
    })
    if not ok:
        row.update(rot_err_deg=inf, rot_err_sym_deg=inf, trans_err_mm=inf, add_mm=inf, adds_mm=inf, mssd_mm=inf,
                   mspd_px=inf, viewpoint_mpe=2.0, azimuth_err_deg=inf, elevation_err_deg=inf,
                   vsd=[1.0] * len(M.VSD_TAUS_FRAC) if depth is not None else None, coarse_rot_err_deg=None)
        if articulated:
            row.update(joint_err=None, joint_err_max=inf)
        return row
    p = est.pose
    row.update(
        rot_err_deg=M.rotation_error_deg(p.R, gt.pose.R),
        rot_err_sym_deg=M.symmetric_rotation_error_deg(p.R, gt.pose.R, syms[0]),
        trans_err_mm=M.translation_error_mm(p.t, gt.pose.t),
        viewpoint_mpe=M.viewpoint_mpe(p, gt.pose),
    )
    if articulated:
        row.update(_articulated_metrics(model, im, gt, est))
    else:
        row.update(add_mm=M.add(p, gt.pose, pts), adds_mm=M.adds(p, gt.pose, pts, st.dense[gt.obj_id]),
                   mssd_mm=M.mssd(p, gt.pose, pts, syms), mspd_px=M.mspd(p, gt.pose, pts, K, syms))
    row["azimuth_err_deg"], row["elevation_err_deg"] = M.azimuth_elevation_errors_deg(p, gt.pose)
    if depth is not None:
        if articulated:
            m_est, m_gt = model.posed(est.extra.get("joints", model.default_q())), model.posed(gt.extra["joints"])
        else:
            m_est = m_gt = model
        d_est = st.renderer.render_depth(im.camera, m_est, p)
        d_gt = st.renderer.render_depth(im.camera, m_gt, gt.pose)
        if articulated:
            st.renderer.forget(m_est)
            st.renderer.forget(m_gt)
        row["vsd"] = M.vsd_errors(d_est, d_gt, depth, K, model.diameter_mm)
    else:
        row["vsd"] = None
    row["coarse_rot_err_deg"] = (
        M.symmetric_rotation_error_deg(est.coarse_pose.R, gt.pose.R, syms[0]) if est.coarse_pose is not None else None
    )
    return row


def match_estimates(targets: list[tuple[int, list[float] | None]], ests: list[Estimate],
                    est_boxes: list[list[float] | None]) -> tuple[list[Estimate | None], int]:
    """Greedy one-to-one matching of image-level estimates to targets ``(obj_id, box)``: by score,
    each estimate (with its box ``est_boxes[i]``) to the unmatched target of the same object whose
    box overlaps most (IoU >= 0.5). Returns per target its estimate (or None) and the number of
    estimates matched (true positives)."""
    matched: list[Estimate | None] = [None] * len(targets)
    tp = 0
    for i in sorted(range(len(ests)), key=lambda i: -ests[i].score):
        e, box = ests[i], est_boxes[i]
        if not e.ok or box is None:
            continue
        best, best_iou = None, 0.5
        for j, (obj_id, gbox) in enumerate(targets):
            if matched[j] is None and obj_id == e.obj_id and gbox is not None:
                iou = M.box_iou(box, gbox)
                if iou >= best_iou:
                    best, best_iou = j, iou
        if best is not None:
            matched[best] = e
            tp += 1
    return matched, tp


def _model_points(st: _WorkerState, obj_id: int, joints: dict | None) -> np.ndarray:
    """Points of a model (its evaluation subsample; an articulated one's vertices at ``joints``)."""
    if obj_id in st.points:
        return st.points[obj_id]
    model = st.models[obj_id]
    V = model.vertices(model.check_q(joints or {}))
    return V[np.linspace(0, len(V) - 1, min(len(V), 5000)).astype(int)]


def _match_full(st: _WorkerState, im: BopImage, targets: list, ests: list[Estimate]) -> tuple[list[Estimate | None], int]:
    K = im.camera.K
    gts = [(g.obj_id, projected_box(g.pose, K, _model_points(st, g.obj_id, g.extra.get("joints")))) for g in targets]
    # Like with like: the projected box of the whole model at the estimated and at the true pose.
    boxes = [projected_box(e.pose, K, _model_points(st, e.obj_id, e.extra.get("joints"))) if e.ok else None for e in ests]
    return match_estimates(gts, ests, boxes)


def _true_table(st: _WorkerState, im: BopImage):
    """The image's table for ``--oracle-table``: the world's z = 0 (+z up) where the scene camera
    has ``cam_R_w2c`` / ``cam_t_w2c`` (as ``finepose synth`` writes), else the plane most of the
    annotated rigid objects rest on by their true poses (:func:`~finepose.coarse.plane.table_of_poses`;
    None where no two agree)."""
    from finepose.coarse.plane import SupportPlane, resting_shape, table_of_poses
    from finepose.models.articulated import ArticulatedModel

    if im.world_pose is not None:
        return SupportPlane.from_world(im.world_pose.R, im.world_pose.t)
    rigid = [g for g in im.gt if not isinstance(st.models[g.obj_id], ArticulatedModel)]
    return table_of_poses([resting_shape(st.models[g.obj_id]) for g in rigid], [g.pose for g in rigid])


def run_image(job: ImageJob, cfg: EvalConfig) -> dict[str, Any]:
    """Evaluate one image: run the estimator on its targets and measure every target."""
    t_start = time.perf_counter()
    try:
        st = _state(cfg)
        im = st.ds.image(job.scene_id, job.im_id)
        image = im.read_rgb()
        depth = im.read_depth()
        targets = [im.gt[i] for i in job.gt_ids]
        ests: list[Estimate | None] = []
        found: list[Estimate] = []
        n_est = 0
        tp = 0
        t_img = 0.0
        if cfg.tier == "full":
            t0 = time.perf_counter()
            if cfg.oracle_table:
                found = st.estimator.estimate_image(image, im.camera, table=_true_table(st, im))
            else:
                found = st.estimator.estimate_image(image, im.camera)
            t_img = time.perf_counter() - t0
            n_est = len(found)
            for e in found:
                e.time_s = e.time_s or t_img / max(len(found), 1)
            ests, tp = _match_full(st, im, targets, found)
        else:
            visible: dict[int, np.ndarray] = {}
            seen = None  # with the oracle mask: every annotated object's visible pixels
            if cfg.oracle_mask:
                for g in im.gt:
                    m = im.read_mask(g.gt_id, visible=True)
                    if m is None:
                        raise FineposeError(f"{im.scene_dir}: --oracle-mask needs mask_visib/ (run: finepose bop gt-masks)")
                    visible[g.gt_id] = m
                seen = np.logical_or.reduce(list(visible.values()))
            for g in targets:
                model = st.models[g.obj_id]
                box = g.bbox_visib
                init = init_joints = None
                if cfg.tier == "refine":
                    rng = target_rng(cfg.seed, im.scene_id, im.im_id, g.gt_id)
                    init = perturb_pose(g.pose, model.diameter_mm, rng, cfg.init_rot_deg, cfg.init_trans_frac, cfg.init_depth_frac)
                    if "joints" in g.extra and hasattr(model, "perturbed_q"):
                        init_joints = model.perturbed_q(g.extra["joints"], rng, cfg.init_joint_deg)
                mask = occluders = None
                if cfg.oracle_mask:
                    mask = visible[g.gt_id]
                    # An instance segmentation gives the other objects' masks too: where the
                    # object may be hidden.
                    occluders = seen & ~mask
                t0 = time.perf_counter()
                e = st.estimator.estimate_target(image, im.camera, TargetInput(g.obj_id, model, tuple(box) if box else None, init, mask,
                                                                               init_joints, occluders))
                e.time_s = e.time_s or (time.perf_counter() - t0)
                ests.append(e)
        rows = [target_metrics(st, im, g, e, depth) for g, e in zip(targets, ests)]
        for r in rows:
            r["init_pose_given"] = cfg.tier == "refine"
        # The full tier's time is the image's (unmatched estimates cost time too); the others' the
        # sum over the targets.
        est_time = t_img if cfg.tier == "full" else sum(r["time_s"] for r in rows)
        reported = [e for e in found if e.ok] if cfg.tier == "full" else [e for e in ests if e is not None and e.ok]
        results = [BopResult(im.scene_id, im.im_id, e.obj_id, float(e.score), e.pose, est_time) for e in reported]
        return {"scene_id": job.scene_id, "im_id": job.im_id, "rows": rows, "results": results, "error": None,
                "n_estimates": n_est, "true_positives": tp, "image_time_s": est_time,
                "wall_s": time.perf_counter() - t_start}
    except Exception as exc:  # one failing image is recorded; the run goes on
        detail = str(exc) if isinstance(exc, FineposeError) else f"{type(exc).__name__}: {exc}"
        return {"scene_id": job.scene_id, "im_id": job.im_id, "rows": [], "results": [], "error": detail,
                "traceback": traceback.format_exc(limit=4), "n_estimates": 0, "true_positives": 0,
                "image_time_s": 0.0, "wall_s": time.perf_counter() - t_start, "gt_ids": job.gt_ids}


# ---------------------------------------------------------------- driver
@dataclass
class EvalOutcome:
    config: EvalConfig
    rows: list[dict[str, Any]]
    results: list[BopResult]
    summary: dict[str, Any]


def run_eval(
    cfg: EvalConfig,
    workers: int = 1,
    scheduler: str | None = None,
    on_image: Callable[[], None] | None = None,
) -> EvalOutcome:
    """Evaluate ``cfg`` over its images: in this process (``workers=1``), on a local Dask cluster of
    ``workers`` processes, or on the Dask scheduler at ``scheduler``."""
    if cfg.tier not in TIERS:
        raise FineposeError(f"--tier must be one of {', '.join(TIERS)}, got {cfg.tier!r}")
    cls = get_estimator_class(cfg.estimator)
    if cfg.tier not in cls.tiers:
        raise FineposeError(f"estimator {cfg.estimator!r} supports tier {', '.join(cls.tiers)}, not {cfg.tier!r}")
    if cfg.oracle_table and (cfg.tier != "full" or not cls.takes_table):
        raise FineposeError(f"--oracle-table is for the full tier of an estimator that uses a known table (pipeline), "
                            f"not {cfg.estimator!r} in tier {cfg.tier!r}")
    ds = BopDataset(cfg.dataset, cfg.split)
    jobs, source = select_jobs(ds, cfg.targets, cfg.limit)
    if (scheduler is not None or workers > 1) and str(cfg.options.get("processes", "1")).strip() != "1":
        raise FineposeError("--option processes starts processes of its own on each image, which Dask's workers "
                            "cannot: in the full tier --workers N alone puts N processes on each image, "
                            "or use --workers 1 with it")
    if scheduler is None and workers > 1 and cfg.tier == "full" and cls.processes_per_image and "processes" not in cfg.options:
        # The estimator puts the processes on each image in turn (finepose.pipeline.ProposalPool)
        # instead of on as many images at once: the same results, each image that many times
        # sooner, the run about as fast (real LM-O, 2 processes: 151 s against 161 s).
        cfg = replace(cfg, options={**cfg.options, "processes": workers})
        workers = 1
    # What the estimator was given, however it was asked for (--workers, or --option processes).
    per_image = coerce_option("processes", cfg.options.get("processes", 1), 1) if cls.processes_per_image and cfg.tier == "full" else 1
    t0 = time.perf_counter()
    if scheduler is None and workers <= 1:
        _state(cfg)  # fail early (bad options, unknown tier) before the first image
        outs = []
        for job in jobs:
            outs.append(run_image(job, cfg))
            if on_image:
                on_image()
        n_workers = 1
    else:
        outs, n_workers = _run_dask(jobs, cfg, workers, scheduler, on_image)
    wall = time.perf_counter() - t0
    outs.sort(key=lambda o: (o["scene_id"], o["im_id"]))
    rows = [r for o in outs for r in o["rows"]]
    failures = [{"scene_id": o["scene_id"], "im_id": o["im_id"], "error": o["error"]} for o in outs if o["error"]]
    # Targets of failed images count as misses.
    diameters = _diameters(ds)
    for o in outs:
        if o["error"]:
            im = ds.image(o["scene_id"], o["im_id"])
            for gid in o["gt_ids"]:
                rows.append(_missing_row(im, im.gt[gid], diameters.get(im.gt[gid].obj_id, math.nan), o["error"]))
    rows.sort(key=lambda r: (r["scene_id"], r["im_id"], r["gt_id"]))
    results = [r for o in outs for r in o["results"]]
    width = ds.image(outs[0]["scene_id"], outs[0]["im_id"]).camera.width
    summary = summarize(cfg, rows, outs, source, n_workers, wall, has_coarse=cls.has_coarse, image_width=width)
    summary["timing"]["processes_per_image"] = per_image
    summary["failures"] = failures
    return EvalOutcome(cfg, rows, results, summary)


def _diameters(ds: BopDataset) -> dict[int, float]:
    from finepose.data.io import read_json

    p = ds.models_dir / "models_info.json"
    return {int(k): float(v["diameter"]) for k, v in read_json(p).items()} if p.is_file() else {}


def _missing_row(im: BopImage, g, diameter_mm: float, error: str) -> dict[str, Any]:
    inf = math.inf
    return {
        "scene_id": im.scene_id, "im_id": im.im_id, "obj_id": g.obj_id, "gt_id": g.gt_id, "visib_fract": g.visib_fract,
        "diameter_mm": diameter_mm, "gt_R": g.pose.R.reshape(-1).tolist(), "gt_t": g.pose.t.tolist(),
        "est_obj_id": None, "score": 0.0, "time_s": 0.0, "failed": f"image failed: {error}", "est_R": None, "est_t": None,
        "re": math.nan, "rmse": math.nan, "iterations": 0, "rot_err_deg": inf, "rot_err_sym_deg": inf,
        "trans_err_mm": inf, "add_mm": inf, "adds_mm": inf, "mssd_mm": inf, "mspd_px": inf, "viewpoint_mpe": 2.0,
        "azimuth_err_deg": inf, "elevation_err_deg": inf, "vsd": None, "coarse_rot_err_deg": None,
    }


def _run_dask(jobs, cfg, workers, scheduler, on_image):
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler is None:
        # One single-threaded process per core: the renderer and NumPy each get one core.
        cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=40)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout="20s")
        except OSError as exc:
            raise FineposeError(f"--scheduler: cannot reach a Dask scheduler at {scheduler} ({exc})") from None
    try:
        n_workers = len(client.scheduler_info().get("workers", {})) or int(workers)
        futures = client.map(run_image, jobs, cfg=cfg, pure=False)
        outs = []
        for fut in as_completed(futures):
            outs.append(fut.result())
            if on_image:
                on_image()
        return outs, n_workers
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# ---------------------------------------------------------------- summary
def _finite_median(x: list[float]) -> float | None:
    a = np.asarray([v for v in x if v is not None], dtype=np.float64)
    if a.size == 0:
        return None
    m = float(np.median(a))
    return m if math.isfinite(m) else None


def _metrics_block(rows: list[dict[str, Any]], image_width: int) -> dict[str, Any]:
    if not rows:
        return {}
    mssd = np.array([r["mssd_mm"] for r in rows])
    mspd = np.array([r["mspd_px"] for r in rows])
    diam = np.array([r["diameter_mm"] for r in rows])
    adds = np.array([r["adds_mm"] for r in rows])
    rot = np.array([r["rot_err_sym_deg"] for r in rows])
    te = np.array([r["trans_err_mm"] for r in rows])
    vsd = [r["vsd"] for r in rows]
    out = {
        "ar_mssd": M.ar_mssd(mssd, diam),
        "ar_mspd": M.ar_mspd(mspd, image_width),
        "ar_vsd": M.ar_vsd(np.array(vsd)) if all(v is not None for v in vsd) else None,
        "recall_adds_0.1d": float(np.mean(adds < 0.1 * diam)),
        "rot_err_deg_median": _finite_median(list(rot)),
        "trans_err_mm_median": _finite_median(list(te)),
        "within_5deg_5cm": float(np.mean((rot < 5.0) & (te < 50.0))),
        "within_6deg": float(np.mean(rot < 6.0)),
        "within_5deg_mspd5px": float(np.mean((rot < 5.0) & (mspd < 5.0))),
        "mssd_mm_median": _finite_median(list(mssd)),
        "mspd_px_median": _finite_median(list(mspd)),
        "viewpoint_mpe": float(np.mean([r["viewpoint_mpe"] for r in rows])),
    }
    ars = [out["ar_mssd"], out["ar_mspd"]] + ([out["ar_vsd"]] if out["ar_vsd"] is not None else [])
    out["ar_bop"] = float(np.mean(ars))
    if any("joint_err_max" in r for r in rows):
        jr = [r for r in rows if "joint_err_max" in r]
        je = np.array([r["joint_err_max"] for r in jr])
        out["joint_err_median"] = _finite_median(list(je))
        out["within_5deg_joint3_mspd5px"] = float(np.mean([(r["rot_err_sym_deg"] < 5) & (r["joint_err_max"] < 3) & (r["mspd_px"] < 5) for r in jr]))
    coarse = [r["coarse_rot_err_deg"] for r in rows]
    out["coarse_within_20deg"] = float(np.mean([c is not None and c < 20.0 for c in coarse])) if any(c is not None for c in coarse) else None
    re = [r["re"] for r in rows if r["re"] is not None and math.isfinite(r["re"])]
    out["re_median"] = float(np.median(re)) if re else None
    return out


def _target_times(rows: list[dict]) -> list[float]:
    """Times of the targets that got an estimate: those nothing was matched to (full tier) took
    no time of their own."""
    return [r["time_s"] for r in rows if r["time_s"] > 0]


def summarize(cfg: EvalConfig, rows, outs, source: str, n_workers: int, wall_s: float, has_coarse: bool,
              image_width: int = 640) -> dict[str, Any]:
    """The run's ``summary.json``; ``image_width`` scales the MSPD thresholds (BOP: width / 640)."""
    width = image_width
    counted = [r for r in rows if r["visib_fract"] >= M.VISIB_MIN]
    metrics = _metrics_block(counted, width)
    if not has_coarse:
        metrics["coarse_within_20deg"] = None
    if cfg.tier == "refine":
        metrics["classification_accuracy"] = None
    else:
        metrics["classification_accuracy"] = float(np.mean([r["est_obj_id"] == r["obj_id"] for r in counted])) if counted else None
    if cfg.tier == "full":
        n_est = sum(o["n_estimates"] for o in outs)
        tp = sum(o["true_positives"] for o in outs)
        metrics["detection_precision"] = tp / n_est if n_est else None
        metrics["detection_recall"] = tp / len(rows) if rows else None
    per_obj: dict[str, Any] = {}
    for obj_id in sorted({r["obj_id"] for r in counted}):
        sub = [r for r in counted if r["obj_id"] == obj_id]
        block = _metrics_block(sub, width)
        sub_times = _target_times(sub)
        per_obj[str(obj_id)] = {"n_targets": len(sub), **{k: block[k] for k in (
            "ar_mssd", "ar_mspd", "recall_adds_0.1d", "rot_err_deg_median", "trans_err_mm_median", "within_6deg")},
            "time_s_median": float(np.median(sub_times)) if sub_times else None}
    times = _target_times(rows)
    img_times = [o["image_time_s"] for o in outs if not o["error"]]
    return {
        "dataset": str(cfg.dataset), "split": cfg.split, "estimator": cfg.estimator, "tier": cfg.tier,
        "options": cfg.options, "n_images": len(outs), "n_targets": len(rows), "n_targets_counted": len(counted),
        "targets": source,
        "init": {"rot_deg": cfg.init_rot_deg, "trans_frac": cfg.init_trans_frac, "depth_frac": cfg.init_depth_frac} if cfg.tier == "refine" else None,
        "oracle_mask": cfg.oracle_mask, "oracle_table": cfg.oracle_table, "seed": cfg.seed,
        "metrics": metrics,
        "per_object": per_obj,
        "timing": {
            "per_object_s_median": float(np.median(times)) if times else None,
            "per_object_s_p90": float(np.percentile(times, 90)) if times else None,
            "per_image_s_median": float(np.median(img_times)) if img_times else None,
            "workers": n_workers, "wall_s": wall_s,
        },
    }
