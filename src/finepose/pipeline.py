"""The whole system on one image (SPEC §4-6): region proposals, identification and coarse pose from
the exemplar library, fine alignment of the best hypotheses, non-maximum suppression and the
depth order of what is left (who hides whom, and each object's visible mask)."""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator, Mapping, Sequence

import numpy as np

from finepose.coarse.library import Library
from finepose.coarse.plane import SupportPlane
from finepose.errors import FineposeError
from finepose.estimate import Estimate
from finepose.geometry.camera import Camera
from finepose.models.articulated import rigid_model
from finepose.models.object_model import ObjectModel
from finepose.propose.proposal import Proposal, mask_box, mask_iou
from finepose.render.renderer import Renderer, default_renderer

if TYPE_CHECKING:
    from finepose.fine.evidence import EdgeMap


@dataclass
class PipelineOptions:
    """Settings of :func:`find_objects`.

    Attributes:
        per_object: proposals per library object with colours (windows of its colour evidence).
            More windows find the objects whose colour a neighbour shares: synthetic LM-O full
            tier, 3 -> 5 (with ``max_hidden_fraction``): identification 0.805 -> 0.830, AR_MSPD
            0.674 -> 0.697 (with a view network 0.813 -> 0.853, 0.710 -> 0.735), real LM-O AR_MSPD
            0.244 -> 0.251 at 1.50 -> 1.80 s per image (docs/measurements.md, "Stop 48").
        per_plain_object: likewise for the objects without colours, whose windows share one
            evidence map (where the scene's dominant colours explain the pixels badly): more of
            them crowd the plan with patches of clutter (synthetic YCB meshes, 3 -> 5: AR_MSPD
            0.224 -> 0.188, identification 0.325 -> 0.282).
        candidates: candidate objects tried per proposal (the best by their coarse hypotheses).
            One: the refinements are better spent on more proposals than on a second candidate
            (full tier, against 2: real LM-O first 16 images AR_MSPD 0.117 -> 0.130, synthetic
            YCB first 30 images 0.090 -> 0.140, synthetic LM-O first 30 0.511 -> 0.507).
        colour_weight: a proposal's candidate objects are ranked by their best coarse hypothesis's
            score plus this x their score in the proposal (for the classical proposals their colour
            evidence in its mask: the mean log-likelihood ratio of
            :func:`~finepose.propose.classical.propose_regions`): the exemplars' grey HOG
            and silhouettes confuse objects of similar shape that colour tells apart, and colour
            alone confuses similar colours (measured on the 103 proposals of two or more candidates
            that cover an object, 100 synthetic LM-O images: the true object first for 55% with
            weight 0, 50% by colour alone, 61 / 67 / 68 / 68 / 68% with weight 1 / 2 / 4 / 6 / 16;
            full tier with 4 against 0: synthetic LM-O AR_MSPD 0.534 -> 0.552, identification
            0.705 -> 0.739; real LM-O 0.116 either way, recall 0.205 -> 0.208; synthetic YCB,
            whose plain objects share one evidence map, 0.177 -> 0.171).
        top_k: coarse hypotheses (exemplar, roll) per (proposal, object) that start its
            refinement (each aligned briefly, the best finished).
        prescreen: the starts are the best ``top_k`` of this many coarse hypotheses by their
            coarse score plus ``prescreen_gradient_weight`` x how well the image's gradients run
            the way those of the model rendered at the hypothesis do (both z-scored over the
            hypotheses; :func:`~finepose.fine.refine.gradient_agreement`, 3-5 ms each); 0: the
            best ``top_k`` by the coarse score. From a start within 20 deg the refinement nearly
            always ends within 6 deg, from one further off rarely, and the exemplars' HOG ranks a
            view within 20 deg of the truth among its best 3 for 50% of the synthetic LM-O targets
            that have a proposal; the prescreen of 5 for 54%, of 8 for 56% (6 starts by the coarse
            score alone: 58%, at twice the refinement time). Full tier: see docs/measurements.md.
        prescreen_gradient_weight: see ``prescreen`` (of 8 hypotheses, weight 1: 55.6% as above,
            2: 56.2%).
        choice_gradient_weight: with two or more candidates in a proposal, each is rendered at its
            best hypothesis, and this x how well the image's gradients run the way the rendering's
            do (z-scored over the candidates) joins its ranking: the LM-O objects of nearly
            neutral colour (can, egg box, glue) differ in their inner edges more than in colour or
            outline. (Chosen on 50 synthetic LM-O images apart from the test scenes, 53 objects
            on proposals of several candidates: the true object first for 79% without, 85 / 87 /
            85% with weight 0.5 / 1 / 2 and the shading term at 0.5; on the test scenes' 100 such
            objects 74% -> 86%.)
        choice_shading_weight: likewise for the lightness correlation of the rendering with the
            image inside its outline (with gradient weight 1: 0 / 0.5 / 1 / 2 gave 83 / 87 / 87 /
            77% on the separate set).
        box_search: the coarse hypotheses are sought in the proposal's box and in boxes with one
            side moved out or in (:func:`~finepose.coarse.identify.box_variants`): a proposal's
            mask often misses a hidden part of the object or takes in a bit of a neighbour, and
            the exemplars fill the whole object's box. Full tier: see docs/measurements.md (synthetic
            LM-O AR_MSPD 0.555 -> 0.641, real 0.124 -> 0.133).
        colour_layout_weight: weight of the colour layout in the coarse score
            (:func:`~finepose.coarse.identify.coarse_hypotheses`: which side of the object shows
            which colour, 16 x 16 cells of chroma, z-scored per object so it ranks views, not
            objects). Full tier against 0: separate synthetic LM-O set AR_MSPD 0.662 -> 0.706
            (within 6 deg 0.566 -> 0.640), test scenes 0.658 -> 0.658 (0.595 -> 0.598, ADD-S 0.575
            -> 0.595), synthetic YCB 0.207 -> 0.210, real LM-O 0.133 -> 0.129 (identification
            0.206 -> 0.214); box tier: real LM-O 0.662 either way (ADD-S 0.589 -> 0.611), the
            articulated objects' separate set with the oracle mask 0.416 -> 0.504 of targets within
            5 deg, 3 deg and 5 px.
        view_net: a learned view score (a file from ``finepose train-views`` for this library;
            :mod:`finepose.cnn.views`) joins the coarse score of every proposal's hypotheses, times
            ``view_weight`` (see :func:`~finepose.coarse.identify.coarse_hypotheses`). None: the
            exemplars' HOG, outline and colour layout alone.
        view_weight: see ``view_net``. 3 since stop 49 (2 before; with stop 49's 10000-step
            LM-O network and the score check below, synthetic LM-O test AR_MSPD 0.766 -> 0.779,
            within 6 deg 0.697 -> 0.708, separate set 0.759 -> 0.782; YCB with stop 46's
            network 0.293 -> 0.308, identification 0.388 -> 0.405).
        view_score_weight, view_score_floor: with a view network, each refined estimate's
            detection score is multiplied by exp(-view_score_weight x (view_score_floor - its
            log-probability)) where its pose's log-probability
            (:func:`~finepose.cnn.views.pose_view_log_prob`, ``extra["view_log_prob"]``) is
            under ``view_score_floor``: a wrong object or a view the network has not seen there
            loses to a better-seen estimate in the suppression. (Synthetic LM-O, stop 47's
            network: identification 0.853 -> 0.861 on the test set, 0.878 -> 0.894 on the
            separate set, at weight 0.6 0.889; on the separate set's first 20 images the correct
            estimates scored -1.5 to -3.6, the wrong objects mostly -3.4 to -13. Refining again
            from the hypotheses the network likes best where it finds a pose unlikely, tried
            instead: 0.878 -> 0.868; 0.1 x the log-probability in the ranking of a refinement's
            starts too, tried: separate set AR_MSPD 0.762 -> 0.758, within 6 deg 0.667 -> 0.661.)
        max_refine: at most this many (proposal, object) pairs are refined per image, the
            strongest proposals first (bounds the time per image).
        plan_fit_power: the proposals are refined in the order of their score times their
            :func:`~finepose.coarse.identify.silhouette_fit` (how well some view of a candidate
            outlines the mask, 0..1) to this power: the slots go to regions shaped like one of the
            objects before the distractors and patches of background that stand out as much
            (measured on 30 synthetic images each, 8 slots per image: targets with a refined
            proposal covering them, YCB meshes 85 -> 92 / 94 / 94 / 87 of 136 with power 1 / 2 /
            4 / 8, LM-O models 101 -> 104 / 103 / 102 / 102 of 114; 0: by the score alone).
        classical_too: proposals given to :func:`find_objects` (e.g. the CNN's) are joined by the
            classical ones, all planned together (real LM-O full tier with the shipped network:
            AR_MSPD 0.211 with its proposals alone, 0.244 with the classical alone, 0.255 with both).
        cnn_score_scale: in the plan a CNN proposal's score (a probability) counts this many times
            a classical one's (mean colour evidence x sqrt area: 35-170 for the middle 90% on
            synthetic LM-O), so that both kinds take turns (with both on real LM-O: 0.255 at 100,
            0.225 at 1000, every CNN proposal first).
        table_pool: with a known table (``find_objects(table=)``), coarse hypotheses per
            candidate object for the table to re-rank.
        table_depth_weight, table_tilt_weight: the weights of a hypothesis's distance from
            resting on the table in its score (:func:`~finepose.coarse.plane.plane_penalty`;
            chosen with the true visible masks on 20 synthetic YCB images: the right object first
            for 0.47 without the table, 0.85 with 20 / 0.1, 0.84 / 0.83 with 10 / 0.1 and 20 / 0;
            full tier, first 30 images: AR_MSPD 0.342 with 20, 0.343 with 10 but identification
            0.478 -> 0.449).
        table_score_depth_weight, table_score_tilt_weight: likewise for a refined estimate's
            detection score: it is multiplied by exp(-(these x its depth misfit and tilt, deg, on
            the table)) (synthetic full tier, detections scoring 0.5 or more: precision / recall
            YCB 0.614 / 0.405 -> 0.858 / 0.352, LM-O 0.864 / 0.666 -> 0.991 / 0.635; 4 and 0.02:
            1.000 / 0.291 and 1.000 / 0.569).
        table_rest_deg: a refined estimate tilted less than this from one of its object's resting
            poses is set down on the table in that pose (:func:`~finepose.coarse.plane.rest_on`:
            turned by its tilt, moved along its ray to touch the table): the outline fixes the
            image position and the view well, the depth and the tilt less well.
        max_iterations: LM-ICP iterations per refinement.
        screen_iterations: LM-ICP iterations of each hypothesis before the best are finished.
        finalists: hypotheses finished per refinement (the best screened ones).
        appearance: rank the hypotheses by their fit plus the agreement of the rendered model's
            shading and gradients with the image (``refine(appearance=True)``), not the fit alone
            (first 30 synthetic LM-O images: AR_MSPD 0.496 -> 0.511, within 6 deg 0.45 -> 0.47;
            first 16 real ones: 0.112 -> 0.117; 3-8% more time).
        segment_max_side_px: the object is segmented at most this size in the refinement.
        features: fine-alignment correspondence source (see :func:`finepose.fine.refine`).
        refine: False gives the nearest-exemplar baseline: the best hypothesis's pose, unrefined.
        min_score: estimates scoring below are dropped. The score (0..1) is the mean of the
            refinement's fit (silhouette IoU with the object's segmentation and edge support) and
            the lightness correlation of the rendered model with the image inside its outline
            (negative counted as 0): a region that merely has the object's colours and some
            outline fits the first, not the second.
        max_hidden_fraction: an estimate whose silhouette better-scoring estimates in front of it
            hide by more than this share is dropped: nothing of it is left to have been seen (a
            second fit of an object far behind the first, inside its outline; the evaluation
            counts objects at least 10% visible). Hidden by weaker ones it stays: they may be the
            false ones.
        nms_iou: an estimate whose rendered silhouette overlaps a better one's by this IoU or more
            is dropped: two objects do not fill the same pixels.
        depth_range_mm: depths the objects may be at (sets the proposal window sizes).
        proposal_masks: proposals of these sources (``cnn``, ``classical``) give the refinement
            their mask as the object's visible pixels; the others only seed its own segmentation.
            None by default: neither the classical nor the shipped CNN's masks are good enough to
            hold the fit to (measured, CNN proposals on real LM-O: AR_MSPD 0.126 letting the
            refinement segment, 0.087 holding it to the CNN's masks; synthetic 0.067 / 0.039).
    """

    per_object: int = 5
    per_plain_object: int = 3
    candidates: int = 1
    colour_weight: float = 4.0
    top_k: int = 3
    prescreen: int = 5
    prescreen_gradient_weight: float = 2.0
    box_search: bool = True
    colour_layout_weight: float = 1.0
    choice_gradient_weight: float = 1.0
    choice_shading_weight: float = 0.5
    view_net: str | None = None
    view_weight: float = 3.0
    view_score_weight: float = 0.3
    view_score_floor: float = -3.0
    max_refine: int = 8
    plan_fit_power: float = 2.0
    classical_too: bool = False
    cnn_score_scale: float = 100.0
    table_pool: int = 12
    table_depth_weight: float = 20.0
    table_tilt_weight: float = 0.1
    table_score_depth_weight: float = 1.0
    table_score_tilt_weight: float = 0.005
    table_rest_deg: float = 20.0
    max_iterations: int = 15
    screen_iterations: int = 8
    finalists: int = 1
    appearance: bool = True
    segment_max_side_px: int = 160
    features: str = "none"
    refine: bool = True
    min_score: float = 0.5
    max_hidden_fraction: float = 0.9
    nms_iou: float = 0.3
    proposal_masks: tuple[str, ...] = ()
    depth_range_mm: tuple[float, float] = (300.0, 2000.0)


def classical_proposals(image: np.ndarray, camera: Camera, library: Library, models: Mapping[int, ObjectModel],
                        options: PipelineOptions | None = None, threads: int = 1) -> list:
    """The classical region proposals the pipeline takes in ``image`` (H, W, 3) RGB uint8 for the
    library's objects that have a model (``options``' ``per_object``, ``per_plain_object`` and
    ``depth_range_mm``; see
    :func:`~finepose.propose.classical.propose_regions`)."""
    from finepose.propose.classical import propose_regions

    opt = options or PipelineOptions()
    lib_ids = [o for o in library.object_ids if o in models]
    return propose_regions(image, camera, library, {o: models[o].diameter_mm for o in lib_ids}, obj_ids=lib_ids,
                           per_object=opt.per_object, per_plain_object=opt.per_plain_object,
                           depth_range_mm=opt.depth_range_mm, threads=threads)


def proposal_sources(proposals: str, what: str = "--proposals") -> tuple[bool, bool]:
    """(take the CNN's proposals, join the classical ones to them) for a choice of region proposals
    ``classical``, ``cnn`` or ``cnn+classical`` (see ``PipelineOptions.classical_too``); any other
    gives a one-line error naming ``what``."""
    if proposals not in ("classical", "cnn", "cnn+classical"):
        raise FineposeError(f"{what} must be classical, cnn or cnn+classical, got {proposals!r}")
    return proposals != "classical", proposals == "cnn+classical"


def find_objects(
    image: np.ndarray,
    camera: Camera,
    library: Library,
    models: Mapping[int, ObjectModel],
    options: PipelineOptions | None = None,
    proposals: Sequence[Proposal] | None = None,
    renderer: Renderer | None = None,
    pool: "ProposalPool | None" = None,
    table: SupportPlane | None = None,
) -> list[Estimate]:
    """Every library object found in ``image`` (H, W, 3) RGB uint8 seen by ``camera``, best first.

    ``models`` maps object ids to their models (those of the library; extra ones are ignored).
    ``proposals`` replaces the classical proposals (e.g. CNN ones; joins them with
    ``options.classical_too``). ``pool`` (a
    :class:`ProposalPool` of the same library and models) identifies and refines the proposals in
    its processes side by side; the results are the same as without it. ``table``: the plane the
    objects rest on, where it is known (a :class:`~finepose.coarse.plane.SupportPlane`, camera
    frame): each coarse hypothesis loses score by how far it is from resting on it in one of its
    object's resting poses (see ``PipelineOptions.table_depth_weight``). Each :class:`Estimate` has
    the pose, ``score`` (0..1, see :class:`PipelineOptions`; the nearest-exemplar baseline gives the
    proposal's score instead), ``box`` (the projected model's visible box), ``coarse_pose``, and
    in ``extra``: ``mask`` (H, W bool, the pixels where this object is in front),
    ``hidden_fraction`` (share of its silhouette that objects in front hide; estimates hidden by
    more than ``max_hidden_fraction`` by better-scoring ones are dropped), ``in_front_of`` /
    ``behind`` (indices into the returned list), ``fit_score``, ``shading``, ``proposal_score``,
    ``exemplar``, ``roll_deg``.
    """
    from threadpoolctl import threadpool_limits

    opt = options or PipelineOptions()
    # The work is many small matrices: one BLAS/OpenMP thread is faster than many (measured: the
    # image's background GMM fits in 0.13 s instead of 1.75 s).
    with threadpool_limits(1):
        return _find_objects(image, camera, library, models, opt, proposals, renderer, pool, table)


def _find_objects(image, camera, library, models, opt: PipelineOptions, proposals, renderer, pool, table) -> list[Estimate]:
    camera.check_image(image, "image")
    if pool is not None and (pool.library is not library or pool.models is not models):
        raise FineposeError("the ProposalPool holds another library or models than find_objects was given")
    renderer = renderer or default_renderer()
    lib_ids = [o for o in library.object_ids if o in models]
    if not lib_ids:
        raise FineposeError("none of the library's objects has a model")
    t0 = time.perf_counter()
    if proposals is None or opt.classical_too:
        classical = classical_proposals(image, camera, library, models, opt, threads=pool.processes if pool is not None else 1)
        proposals = classical if proposals is None else [*proposals, *classical]
    plan = _plan(proposals, library, models, opt)
    # The resting poses (~0.5 s per model, cached on this process's models) go to the pool's
    # processes with each task rather than being made in each of them.
    shapes = _resting_shapes(models) if table is not None else None
    if pool is not None and len(plan) > 1:
        per_proposal = pool.map(image, camera, plan, opt, table, shapes)
    else:
        per_proposal = [_estimate_proposal(p, n, image, camera, library, models, opt, renderer, table, shapes) for p, n in plan]
    found = [e for ests in per_proposal for e in ests]
    # Each estimate's rigid mesh (an articulated object's posed at its joint values).
    meshes = [rigid_model(models[e.obj_id], e.extra.get("joints")) for e in found]
    kept, sils, kept_meshes = _suppress(found, meshes, camera, renderer, opt)
    def order(idx: list[int]) -> None:
        _depth_order([kept[i] for i in idx], [sils[i] for i in idx], [kept_meshes[i] for i in idx], camera, renderer)

    keep = [i for i, e in enumerate(kept) if e.score >= opt.min_score]
    order(keep)
    seen = [i for i in keep if kept[i].extra["hidden_by_better_fraction"] <= opt.max_hidden_fraction]
    if len(seen) < len(keep):
        keep = seen
        order(keep)  # fewer estimates hide less: the others' visible masks and order again
    kept = [kept[i] for i in keep]
    _forget_posed(renderer, meshes, models)
    elapsed = time.perf_counter() - t0
    for e in kept:
        e.time_s = elapsed / max(len(kept), 1)
    return kept


def _plan(proposals: Sequence[Proposal], library: Library, models, opt: PipelineOptions) -> list[tuple[Proposal, int]]:
    """The proposals to identify and refine, strongest first (see ``plan_fit_power``), each with
    how many of its candidate objects to refine (``candidates``, fewer where it has fewer), at most
    ``max_refine`` pairs."""
    from finepose.coarse.identify import silhouette_fit

    def strength(p: Proposal) -> float:
        score = p.score * (opt.cnn_score_scale if p.source == "cnn" else 1.0)
        if not opt.plan_fit_power:
            return score
        cands = [o for o in p.obj_ids if o in models]
        fit = silhouette_fit(library, p.mask, p.box, cands) if cands else 0.0
        # A poorer fit lowers the strength either side of 0.
        w = max(fit, 1e-3) ** opt.plan_fit_power
        return score * w if score > 0 else score / w

    plan: list[tuple[Proposal, int]] = []
    n = 0
    for p in sorted(proposals, key=lambda p: -strength(p)):
        if n >= opt.max_refine:
            break
        k = min(opt.candidates, sum(o in models for o in p.obj_ids), opt.max_refine - n)
        if k > 0:
            plan.append((p, k))
            n += k
    return plan


def proposal_hypotheses(p: Proposal, image: np.ndarray, camera: Camera, library: Library,
                        models: Mapping[int, ObjectModel], opt: PipelineOptions, table: SupportPlane | None = None) -> list:
    """The coarse hypotheses of proposal ``p``'s candidate objects (those with models), best first:
    ``max(opt.top_k, opt.prescreen)`` x the number of candidates, ``opt.table_pool`` x that number
    with a known table (``table``)."""
    from finepose.coarse.identify import coarse_hypotheses

    cands = [o for o in p.obj_ids if o in models]
    per = max(opt.top_k, opt.prescreen, opt.table_pool if table is not None else 0)
    return coarse_hypotheses(library, image, camera, p.box, obj_ids=cands, top_k=per * len(cands), mask=p.mask,
                             box_search=opt.box_search, colour_layout_weight=opt.colour_layout_weight,
                             view_scores=view_scorer(opt, library), view_weight=opt.view_weight)


def view_scorer(opt: PipelineOptions, library: Library):
    """The view network of ``opt.view_net`` for ``library`` (loaded once per process), or None."""
    if opt.view_net is None:
        return None
    from finepose.cnn.views import load_view_scorer

    return load_view_scorer(opt.view_net, library)


def _resting_shapes(models: Mapping[int, ObjectModel]) -> dict:
    """The :class:`~finepose.coarse.plane.RestingShape` of every rigid model (articulated ones
    have none), cached on the models."""
    from finepose.coarse.plane import resting_shape
    from finepose.models.articulated import ArticulatedModel

    return {o: resting_shape(m) for o, m in models.items() if not isinstance(m, ArticulatedModel)}


def on_table(hyps: Sequence, table: SupportPlane, shapes: Mapping, opt: PipelineOptions) -> list:
    """Coarse hypotheses ``hyps`` with their scores less their
    :func:`~finepose.coarse.plane.plane_penalty` on ``table`` (``shapes``: the objects'
    :class:`~finepose.coarse.plane.RestingShape`; objects without one keep their scores), best
    first (ties in their order)."""
    from dataclasses import replace

    from finepose.coarse.plane import plane_penalty

    score = np.array([h.score for h in hyps], np.float64)
    for o in {h.obj_id for h in hyps} & set(shapes):
        i = [k for k, h in enumerate(hyps) if h.obj_id == o]
        score[i] -= plane_penalty(table, shapes[o], np.stack([hyps[k].pose.R for k in i]), np.stack([hyps[k].pose.t for k in i]),
                                  opt.table_depth_weight, opt.table_tilt_weight)
    return [replace(hyps[k], score=float(score[k])) for k in np.argsort(-score, kind="stable")]


def rank_candidates(p: Proposal, image: np.ndarray, camera: Camera, library: Library, models: Mapping[int, ObjectModel],
                    opt: PipelineOptions, renderer: Renderer | None = None,
                    edges: EdgeMap | None = None, table: SupportPlane | None = None,
                    shapes: Mapping | None = None) -> tuple[list[int], list]:
    """A proposal's candidate objects (those with models) best first, and the coarse hypotheses
    (best first, :func:`proposal_hypotheses`; with a known ``table`` their scores less their
    distance from resting on it, see :func:`on_table`; ``shapes``: the models' resting shapes, if
    already made). The candidates
    are those among the best ``opt.top_k`` x (number of candidates) hypotheses, ranked by their
    best hypothesis's score plus ``opt.colour_weight`` x their score in the proposal and, with two
    or more, ``opt.choice_gradient_weight`` x the gradient agreement and
    ``opt.choice_shading_weight`` x the shading correlation of the model rendered at that
    hypothesis (both z-scored over the candidates; one colour render each; ``edges``: the
    image's :func:`_region_edges` around the proposal, if already made)."""
    from finepose.coarse.identify import Hypothesis, zscore
    from finepose.fine.refine import appearance_agreement

    cands = [o for o in p.obj_ids if o in models]
    hyps = proposal_hypotheses(p, image, camera, library, models, opt, table)
    if table is not None:
        hyps = on_table(hyps, table, shapes if shapes is not None else _resting_shapes({o: models[o] for o in cands}), opt)
    best: dict[int, Hypothesis] = {}
    for h in hyps[: opt.top_k * len(cands)]:  # the ranking's filter, whatever the prescreen's pool
        best.setdefault(h.obj_id, h)  # best first
    objs = list(best)
    colour = dict(p.candidates)
    score = np.array([best[o].score + opt.colour_weight * colour.get(o, 0.0) for o in objs])
    if len(objs) > 1 and (opt.choice_gradient_weight or opt.choice_shading_weight):
        renderer = renderer or default_renderer()
        edges = edges if edges is not None else _region_edges(image, p.box)
        agreement = []
        for o in objs:
            with posed_proxy(renderer, models[o], best[o].joints) as m:
                agreement.append(appearance_agreement(renderer, camera, m, best[o].pose, image, edges))
        shade, grad = np.array(agreement).T
        score = score + opt.choice_gradient_weight * zscore(grad) + opt.choice_shading_weight * zscore(shade)
    return [objs[i] for i in np.argsort(-score, kind="stable")], hyps


@contextmanager
def posed_proxy(renderer: Renderer, model, joints: Mapping[str, float] | None) -> Iterator[ObjectModel]:
    """The model's silhouette proxy (:meth:`ObjectModel.proxy`) for the ``with`` block; an
    articulated model's posed at ``joints``, and forgotten by ``renderer`` afterwards."""
    posed = rigid_model(model, joints)
    proxy = posed.proxy()
    try:
        yield proxy
    finally:
        if posed is not model:
            renderer.forget(proxy)
            renderer.forget(posed)


def _region_edges(image: np.ndarray, box: Sequence[float]) -> EdgeMap:
    """The image's edges around a region ``box`` (x, y, w, h), half its side beyond it: where the
    coarse hypotheses' silhouettes, which fill the box turned about its centre, can reach."""
    from finepose.fine.evidence import EdgeMap

    x, y, w, h = (float(v) for v in box)
    m = 0.5 * max(w, h)
    return EdgeMap(image, window=(int(x - m), int(y - m), int(x + w + m), int(y + h + m)))


def prescreen_hypotheses(hyps: Sequence, image: np.ndarray, camera: Camera, model: ObjectModel,
                         box: Sequence[float], keep: int, gradient_weight: float = 2.0,
                         renderer: Renderer | None = None, edges: EdgeMap | None = None) -> list:
    """The ``keep`` best of coarse hypotheses ``hyps`` (of ``model``, for the region ``box`` x, y,
    w, h of ``image``) by their score plus ``gradient_weight`` x the agreement of the image's
    gradients with those of the model (its proxy; an articulated model at the hypothesis's
    joints) rendered at their pose (both z-scored over ``hyps``): the
    exemplars' coarse HOG misses the inner edges that tell close views apart. ``edges``: the
    image's :func:`_region_edges` around ``box``, if already made."""
    from finepose.coarse.identify import zscore
    from finepose.fine.refine import gradient_agreement

    renderer = renderer or default_renderer()
    edges = edges if edges is not None else _region_edges(image, box)
    grad = []
    for hyp in hyps:
        with posed_proxy(renderer, model, hyp.joints) as m:
            grad.append(gradient_agreement(renderer, camera, m, hyp.pose, edges))
    grad = np.array(grad)
    score = zscore(np.array([hyp.score for hyp in hyps])) + gradient_weight * zscore(grad)
    return [hyps[i] for i in np.argsort(-score, kind="stable")[:keep]]


def _estimate_proposal(p: Proposal, n_objects: int, image, camera, library, models, opt: PipelineOptions,
                       renderer, table: SupportPlane | None = None, shapes: Mapping | None = None) -> list[Estimate]:
    """One proposal's estimates: its candidate objects ranked by :func:`rank_candidates` (best
    coarse hypothesis, colour evidence and, with several, the rendered model's agreement with the
    image), the best ``n_objects`` refined from ``top_k`` starts (see ``prescreen``). Only
    candidates among the proposal's ``top_k`` x (number of candidates) best hypotheses are ranked:
    the coarse scores filter, colour and appearance order what passes. Candidates without colours
    share one evidence map, so shape and appearance alone tell them apart. With a known
    ``table``, ``shapes`` holds every model's resting shape (made once by :func:`find_objects`)."""
    from finepose.fine.refine import silhouette_iou

    # The edges around the proposal serve the candidates' ranking and the prescreen alike.
    edges = _region_edges(image, p.box) if opt.refine else None
    scorer = view_scorer(opt, library) if opt.refine else None
    ranked, hyps = rank_candidates(p, image, camera, library, models, opt, renderer, edges, table, shapes)
    out: list[Estimate] = []
    for o in ranked[:n_objects]:
        mine = [h for h in hyps if h.obj_id == o]
        if not opt.refine:
            h = mine[0]
            out.append(Estimate(o, h.pose, score=p.score, coarse_pose=h.pose, box=p.box, extra={"proposal_score": p.score, **h.record()}))
            continue
        if len(mine) > opt.top_k and opt.prescreen > opt.top_k:
            screened = prescreen_hypotheses(mine[: opt.prescreen], image, camera, models[o], p.box, opt.top_k,
                                            opt.prescreen_gradient_weight, renderer, edges)
        else:
            ious = []
            for h in mine[: opt.top_k]:
                with posed_proxy(renderer, models[o], h.joints) as m:
                    ious.append(silhouette_iou(renderer, camera, m, h.pose, p.mask))
            screened = [mine[i] for i in np.argsort(-np.array(ious), kind="stable")]
        # No box: refine's box term wants the object's exact box, which a proposal's is not
        # (measured on synthetic scenes: with the proposal box widened by 15%, 29% of good coarse
        # poses ended within 6 deg; without a box, all of them). Every hypothesis is a start of one
        # refinement (aligned briefly, the best fit finished): measured, 43% of targets within 6 deg
        # against 29% refining the best-screened hypothesis alone. The segmentation is refine's
        # own CRF (real LM-O full tier: AR_MSPD 0.105 against 0.081 with GrabCut's wide margins).
        est = _refine_from(screened, p, o, image, camera, models, opt, renderer)
        if est is None:
            continue
        if scorer is not None and mine[0].joints is None:
            _view_check(est, _pose_view(p, o, image, library, models, scorer), opt)
        if table is not None and o in shapes:
            from finepose.coarse.plane import plane_misfit, rest_on

            depth, tilt, _ = plane_misfit(table, shapes[o], est.pose.R[None], est.pose.t[None])
            est.extra.update(table_depth_misfit=float(depth[0]), table_tilt_deg=float(tilt[0]))
            est.score *= float(np.exp(-opt.table_score_depth_weight * depth[0] - opt.table_score_tilt_weight * tilt[0]))
            if tilt[0] < opt.table_rest_deg:
                est.pose = rest_on(table, shapes[o], est.pose)
        out.append(est)
    return out


def _refine_from(starts: Sequence, p: Proposal, o: int, image, camera, models, opt: PipelineOptions, renderer) -> Estimate | None:
    """Object ``o`` refined in proposal ``p`` from coarse hypotheses ``starts`` (the first the main
    start), scored as a detection; None where the refinement fails."""
    from finepose.fine.refine import refine, shading_agreement

    est = refine(image, camera, models[o], starts[0].pose, features=opt.features, renderer=renderer, init_joints=starts[0].joints,
                 mask=p.mask if p.source in opt.proposal_masks else None,
                 init_uncertainty=(30.0, 0.3, 0.3), max_iterations=opt.max_iterations,
                 segment_max_side_px=opt.segment_max_side_px,
                 other_starts=[h.start for h in starts[1:]],
                 screen_iterations=opt.screen_iterations, finalists=opt.finalists, appearance=opt.appearance)
    if not est.ok:
        return None
    won = starts[est.extra.get("start", 0)] if est.extra.get("start", 0) < len(starts) else starts[0]
    est.coarse_pose = won.pose
    # The detection score: the outline's fit and the shading inside it (see PipelineOptions).
    with posed_proxy(renderer, models[o], est.extra.get("joints")) as m:
        shade = shading_agreement(renderer, camera, m, est.pose, image)
    est.extra.update(fit_score=est.score, shading=shade, proposal_score=p.score, exemplar=won.exemplar, roll_deg=won.roll_deg)
    est.score = 0.5 * (est.score + max(shade, 0.0))
    return est


def _pose_view(p: Proposal, o: int, image, library: Library, models, scorer) -> Callable:
    """pose -> the view network's log-probability (:func:`~finepose.cnn.views.pose_view_log_prob`)
    of object ``o`` in that pose in proposal ``p``'s region (one network call per region)."""
    from finepose.cnn.views import model_symmetries, pose_view_log_prob
    from finepose.coarse.identify import library_rolls, region_view_log_probs
    from finepose.geometry.viewpoint import ray_rotation

    syms = model_symmetries({o: models[o]})[o]
    rolls = library_rolls(library)
    lp = region_view_log_probs(library, image, p.box, p.mask, scorer, rolls)
    return lambda pose: pose_view_log_prob(lp, rolls, library, o, ray_rotation(pose.t).T @ pose.R, syms, *scorer.kernel)


def _view_check(est: Estimate, view: Callable, opt: PipelineOptions) -> None:
    """``est`` given the view network's log-probability of its pose (``view``, see
    :func:`_pose_view`; ``extra["view_log_prob"]``), and its score lowered where that is under
    ``opt.view_score_floor`` (see ``PipelineOptions.view_score_weight``)."""
    q = view(est.pose)
    est.extra["view_log_prob"] = q
    if np.isfinite(q):  # -inf: no exemplar near the pose at any roll, the network cannot tell
        est.score *= float(np.exp(-opt.view_score_weight * max(opt.view_score_floor - q, 0.0)))


class ProposalPool:
    """Processes that identify and refine one image's proposals side by side (``find_objects(...,
    pool=)``), so that one image uses several cores: each holds the library, the models and a
    renderer of its own (started once, ~2 s). The results are those of one process.

    Args:
        library, models: those ``find_objects`` is called with.
        processes: worker processes (at least 2).

    Use as a context manager or call :meth:`close`."""

    def __init__(self, library: Library, models: Mapping[int, ObjectModel], processes: int = 2):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        if processes < 2:
            raise FineposeError(f"a ProposalPool needs at least 2 processes, got {processes}")
        if mp.current_process().daemon:
            raise FineposeError("cannot start proposal processes inside a daemon worker process (a Dask worker "
                                "of `finepose eval`): leave out --option processes; in the full tier --workers N "
                                "alone puts N processes on each image")
        for m in models.values():
            if isinstance(m, ObjectModel):
                m.proxy()  # simplified once here, not in every process
        # Spawned, not forked: a forked child would inherit this process's GL context.
        self._pool = ProcessPoolExecutor(processes, mp_context=mp.get_context("spawn"), initializer=_pool_init,
                                         initargs=(library, dict(models)))
        self.processes = processes
        self.library, self.models = library, models

    def map(self, image: np.ndarray, camera: Camera, plan: Sequence[tuple[Proposal, int]],
            opt: PipelineOptions, table: SupportPlane | None = None, shapes: Mapping | None = None) -> list[list[Estimate]]:
        """:func:`_estimate_proposal` of every (proposal, objects) pair of ``plan``, in its order
        (``table``: the known table or None, ``shapes`` the models' resting shapes with it)."""
        from concurrent.futures.process import BrokenProcessPool

        try:
            return list(self._pool.map(_pool_task, [(image, camera, p, n, opt, table, shapes) for p, n in plan]))
        except BrokenProcessPool:
            raise FineposeError("a proposal process died (out of memory, or no OpenGL context in it?); "
                                "run with one process to see why") from None

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> "ProposalPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextmanager
def proposal_pool(library: Library, models: Mapping[int, ObjectModel], processes: int) -> Iterator[ProposalPool | None]:
    """A :class:`ProposalPool` of ``processes`` for the ``with`` block, or None for one process
    (``find_objects(pool=None)`` then works in this one)."""
    if processes < 1:
        raise FineposeError(f"processes must be at least 1, got {processes}")
    if processes == 1:
        yield None
        return
    with ProposalPool(library, models, processes) as pool:
        yield pool


_POOL_STATE: dict = {}


def _pool_init(library: Library, models: dict) -> None:
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)  # as find_objects does
    _POOL_STATE.update(library=library, models=models, renderer=default_renderer())


def _pool_task(args) -> list[Estimate]:
    image, camera, p, n, opt, table, shapes = args
    st = _POOL_STATE
    return _estimate_proposal(p, n, image, camera, st["library"], st["models"], opt, st["renderer"], table, shapes)


def _forget_posed(renderer: Renderer, meshes: Sequence[ObjectModel], models: Mapping[int, ObjectModel]) -> None:
    """Free the renderer's copies of the meshes posed for one image (those that are not
    ``models`` themselves: articulated objects at their joint values)."""
    own = {id(m) for m in models.values()}
    for m in meshes:
        if id(m) not in own:
            renderer.forget(m)


def _suppress(found: list[Estimate], meshes: Sequence[ObjectModel], camera: Camera, renderer: Renderer,
              opt: PipelineOptions) -> tuple[list[Estimate], list[np.ndarray], list[ObjectModel]]:
    """Greedy non-maximum suppression by score over rendered silhouettes (any objects; ``meshes``
    the estimates' meshes): the kept estimates, their silhouettes (H, W) and meshes."""
    kept: list[Estimate] = []
    sils: list[np.ndarray] = []
    kept_meshes: list[ObjectModel] = []
    for i in sorted(range(len(found)), key=lambda i: -found[i].score):
        e = found[i]
        sil = renderer.render_mask(camera, meshes[i], e.pose) > 0
        if not sil.any():
            continue
        if all(mask_iou(sil, s) < opt.nms_iou for s in sils):
            kept.append(e)
            sils.append(sil)
            kept_meshes.append(meshes[i])
    return kept, sils, kept_meshes


def _depth_order(ests: list[Estimate], alone: list[np.ndarray], meshes: Sequence[ObjectModel], camera: Camera,
                 renderer: Renderer) -> None:
    """Each estimate's visible mask and box, the share of its silhouette (``alone``, H x W each)
    hidden (by all and by better-scoring estimates), and who is in front of whom (``meshes``: the
    estimates' meshes)."""
    if not ests:
        return
    res = renderer.render(camera, [(m, e.pose) for m, e in zip(meshes, ests)])
    # Each pixel's front estimate's score; -inf where the combined render shows none (silhouette
    # edges the separate renders disagree on).
    scores = np.array([e.score for e in ests] + [-np.inf])
    for i, e in enumerate(ests):
        vis = res.mask == i + 1
        hidden = alone[i] & ~vis
        e.extra["mask"] = vis
        e.extra["hidden_fraction"] = float(hidden.sum() / max(alone[i].sum(), 1))
        better = scores[res.mask[hidden] - 1] > e.score
        e.extra["hidden_by_better_fraction"] = float(better.sum() / max(alone[i].sum(), 1))
        e.extra["behind"] = sorted({int(j) - 1 for j in np.unique(res.mask[hidden]) if j > 0 and j - 1 != i})
        e.box = mask_box(vis) or mask_box(alone[i])
    for i, e in enumerate(ests):
        e.extra["in_front_of"] = [j for j, f in enumerate(ests) if i in f.extra["behind"]]


# ---------------------------------------------------------------- files in, files out
def list_images(paths: Sequence[str | Path]) -> list[Path]:
    """Image files named by ``paths``: files as given, folders by their image files (sorted)."""
    from finepose.data.io import IMAGE_SUFFIXES

    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise FineposeError(f"{p}: a folder with no images ({', '.join(IMAGE_SUFFIXES)})")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise FineposeError(f"{p}: no such image file or folder")
    if not out:
        raise FineposeError("no images given")
    return out


def image_file_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file from its header."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (UnidentifiedImageError, OSError) as exc:
        raise FineposeError(f"{path}: not an image format that can be read ({type(exc).__name__})") from None


def _check_image_file(path: Path, camera: Camera) -> None:
    w, h = image_file_size(path)
    if (w, h) != (camera.width, camera.height):
        raise FineposeError(f"{path}: image is {w}x{h} but the camera is {camera.width}x{camera.height}")


@dataclass
class ImageResult:
    image: Path
    out_dir: Path
    estimates: list[Estimate]
    time_s: float


def estimate_images(
    images: Sequence[Path],
    camera: Camera,
    library: Library,
    models: Mapping[int, ObjectModel],
    out: Path,
    options: PipelineOptions | None = None,
    on_image: Callable[[ImageResult], None] | None = None,
    proposer: Callable[[np.ndarray], Sequence[Proposal]] | None = None,
    processes: int = 1,
    table: SupportPlane | None = None,
) -> list[ImageResult]:
    """:func:`find_objects` on every image file (with ``proposer(image)``'s region proposals
    instead of the classical ones when given, e.g. :meth:`finepose.cnn.Segmenter.proposals`), each
    image with ``processes`` processes (a :class:`ProposalPool` when more than one), on a known
    ``table`` if given (see :func:`find_objects`); per image
    ``OUT/<stem>/poses.json`` and ``overlay.png``, and ``OUT/results.csv`` (BOP format,
    ``scene_id`` 0, ``im_id`` the image's index) for all. Every file is written atomically; an
    unreadable image or one of the wrong size stops the run before any work on it, with the file
    named."""
    out = Path(out)
    for path in images:  # every image readable and of the camera's size before any work
        _check_image_file(path, camera)
    with proposal_pool(library, models, processes) as pool:
        return _estimate_images(images, camera, library, models, out, options, on_image, proposer, default_renderer(), pool, table)


def _estimate_images(images, camera, library, models, out, options, on_image, proposer, renderer, pool, table) -> list[ImageResult]:
    from finepose.data.bop import BopResult, write_results_csv
    from finepose.data.io import read_image, write_image, write_json
    from finepose.data.poses import estimates_record
    from finepose.render.overlay import draw_overlay

    stems: dict[str, int] = {}
    results: list[ImageResult] = []
    rows: list = []
    for k, path in enumerate(images):
        image = read_image(path, camera)
        t0 = time.perf_counter()
        props = proposer(image) if proposer is not None else None
        ests = find_objects(image, camera, library, models, options, proposals=props, renderer=renderer, pool=pool, table=table)
        dt = time.perf_counter() - t0
        stem = path.stem
        stems[stem] = stems.get(stem, 0) + 1
        if stems[stem] > 1:
            stem = f"{stem}_{stems[stem]}"
        d = out / stem
        d.mkdir(parents=True, exist_ok=True)
        write_json(d / "poses.json", estimates_record(str(path), camera, ests, library.names, dt))
        meshes = [rigid_model(models[e.obj_id], e.extra.get("joints")) for e in ests]
        write_image(d / "overlay.png", draw_overlay(renderer, camera, image, list(zip(meshes, [e.pose for e in ests]))))
        _forget_posed(renderer, meshes, models)
        rows += [BopResult(0, k, e.obj_id, float(e.score), e.pose, dt) for e in ests]
        res = ImageResult(path, d, ests, dt)
        results.append(res)
        if on_image is not None:
            on_image(res)
    write_results_csv(out / "results.csv", rows)
    return results
