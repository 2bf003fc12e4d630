"""Estimators of the ``box`` and ``full`` tiers: ``nearest-exemplar`` (the best exemplar's pose, as
Seeing 3D Chairs does) and ``pipeline`` (coarse hypotheses refined by fine alignment, the best
kept). In the ``full`` tier both run :func:`finepose.pipeline.find_objects` on the image alone
(``pipeline`` refines, ``nearest-exemplar`` does not); its settings are options
(``--option per_object=3`` etc., see :class:`finepose.pipeline.PipelineOptions`); ``--option
proposals=cnn [weights=W.pt] [crf=true]`` takes the CNN's region proposals instead of the classical ones;
``--option processes=N`` works on each image with that many processes
(:class:`finepose.pipeline.ProposalPool`), which ``finepose eval --workers N`` sets in the full tier."""

from __future__ import annotations

import time

from finepose.errors import FineposeError
from finepose.estimate import Estimate
from finepose.evaluate.estimators import Estimator, TargetInput, coerce_option, register_estimator


def _library(models, library: str | None, views: str):
    from finepose.coarse.library import Library, build_library
    from finepose.render.renderer import default_renderer

    if library is not None:
        lib = Library.load(library)
        missing = sorted(set(models) - set(lib.object_ids))
        if missing:
            raise FineposeError(f"{library}: has no exemplars of object ids {missing}")
        return lib
    return build_library(models, default_renderer(), views=views)


def pipeline_settings(options: dict) -> dict:
    """The :class:`~finepose.pipeline.PipelineOptions` fields among ``options`` (as ``--option``
    gives them), removed from it and read in each field's type (:func:`coerce_option`)."""
    from dataclasses import fields

    from finepose.pipeline import PipelineOptions

    names = {f.name: f for f in fields(PipelineOptions)}
    defaults = PipelineOptions()
    return {k: coerce_option(k, options.pop(k), getattr(defaults, k), names[k].type) for k in list(options) if k in names}


@register_estimator
class NearestExemplarEstimator(Estimator):
    """The pose of the best-scoring exemplar (and roll) in the box; no refinement."""

    name = "nearest-exemplar"
    tiers = ("box", "full")
    has_coarse = True
    refines = False
    processes_per_image = True

    def __init__(self, models, library: str | None = None, views: str = "thesis", silhouette_weight: float = 0.0,
                 proposals: str = "classical", weights: str | None = None, crf: bool = False, processes: int = 1, **kw):
        from finepose.pipeline import PipelineOptions, proposal_sources

        cnn, classical_too = proposal_sources(proposals, "option proposals")
        pipe = pipeline_settings(kw)
        super().__init__(models, **kw)
        self.library = _library(models, library, views)
        self.silhouette_weight = float(silhouette_weight)
        # The box tier's box is the object's exact visible box: its coarse search stays in it
        # unless ``--option box_search=true`` asks otherwise.
        self.box_search_box_tier = bool(pipe.get("box_search", False))
        pipe["refine"] = self.refines
        # Evaluation keeps every estimate (recall and AR count them all; precision is reported).
        pipe.setdefault("min_score", 0.0)
        pipe["classical_too"] = classical_too
        self.pipeline_options = PipelineOptions(**pipe)
        from finepose.pipeline import view_scorer

        view_scorer(self.pipeline_options, self.library)  # a bad view network file fails before any image
        self.processes = coerce_option("processes", processes, 1)
        if self.processes < 1:
            raise FineposeError(f"option processes must be at least 1, got {processes}")
        self._pool = None
        self.proposals = proposals
        self.weights = weights
        self.segmenter = None
        if cnn:
            from finepose.cnn import CrfParams, Segmenter, shipped_weights

            # One torch thread per process (evaluation runs one worker per core), or as many as the
            # image's processes: they wait for the network's proposals.
            self.segmenter = Segmenter(weights or shipped_weights(), crf=CrfParams() if str(crf).lower() in ("1", "true", "yes") else None,
                                       threads=self.processes)
            self.segmenter.check_objects(list(self.library.object_ids), "the library")
        elif weights is not None or crf:
            raise FineposeError("options weights and crf are for proposals=cnn or cnn+classical")

    def _proposals(self, image):
        """The CNN's proposals, or None for the classical ones."""
        return None if self.segmenter is None else self.segmenter.proposals(image, list(self.library.object_ids))

    def estimate_image(self, image, camera, table=None) -> list[Estimate]:
        from finepose.pipeline import find_objects

        if self.processes > 1 and self._pool is None:
            from finepose.pipeline import ProposalPool

            self._pool = ProposalPool(self.library, self.models, self.processes)
        return find_objects(image, camera, self.library, self.models, self.pipeline_options, proposals=self._proposals(image),
                            pool=self._pool, table=table)

    def estimate_target(self, image, camera, target: TargetInput) -> Estimate:
        from finepose.coarse.identify import coarse_hypotheses, segment_in_box
        from finepose.pipeline import view_scorer

        t0 = time.perf_counter()
        if target.box is None:
            return Estimate(target.obj_id, None, failed="the box tier needs a box")
        mask = target.mask if target.mask is not None else segment_in_box(image, target.box)
        hyps = coarse_hypotheses(self.library, image, camera, target.box, obj_ids=[target.obj_id], top_k=1, mask=mask,
                                 silhouette_weight=self.silhouette_weight, box_search=self.box_search_box_tier,
                                 colour_layout_weight=self.pipeline_options.colour_layout_weight,
                                 view_scores=view_scorer(self.pipeline_options, self.library),
                                 view_weight=self.pipeline_options.view_weight)
        if not hyps:
            return Estimate(target.obj_id, None, failed="no exemplar of this object in the library")
        h = hyps[0]
        return Estimate(h.obj_id, h.pose, score=h.score, coarse_pose=h.pose, box=target.box, time_s=time.perf_counter() - t0,
                        extra=h.record())


@register_estimator
class PipelineEstimator(NearestExemplarEstimator):
    """Coarse hypotheses from the exemplars, the best ``top_k`` refined together (all as starts of
    one refinement), the best kept, the starts ranked by fit and appearance (``appearance``). In the
    box tier ``top_k`` defaults to 20 with 3 finalists (``finalists``; real LM-O AR_MSPD
    with the fit alone: 0.531 / 0.538 / 0.559 / 0.598 with 5 / 6 / 10 / 20 starts, 0.64 -> 1.37 s
    per object, 40 starts screened for 4 iterations instead of 8: 0.608 at 1.59 s — the exemplar
    ranking is weak, a start near the truth is among 20 for most targets; ranked by appearance
    too, 20 starts: 0.657 / 0.668 / 0.661 with 1 / 3 / 6 finalists at 1.51 / 1.84 / 2.36 s); in
    the full tier :class:`~finepose.pipeline.PipelineOptions`' defaults hold (its time per image).
    The box tier's coarse search stays in the given box unless ``--option box_search=true``
    (real LM-O: AR_MSPD 0.659 -> 0.619 with it: the given box is the exact visible box)."""

    name = "pipeline"
    tiers = ("box", "full")
    refines = True
    takes_table = True

    def __init__(self, models, library: str | None = None, views: str = "thesis", top_k: int | None = None, features: str = "none",
                 silhouette_weight: float = 0.0, **kw):
        given = set(kw)
        super().__init__(models, library=library, views=views, silhouette_weight=silhouette_weight, **kw)
        self.top_k = int(top_k) if top_k is not None else 20
        opt = self.pipeline_options
        self.box_finalists = opt.finalists if "finalists" in given else 3
        self.features = features
        self.pipeline_options.features = features
        if top_k is not None:
            self.pipeline_options.top_k = int(top_k)

    def estimate_target(self, image, camera, target: TargetInput) -> Estimate:
        from finepose.coarse.identify import coarse_hypotheses, segment_in_box
        from finepose.fine.refine import refine
        from finepose.pipeline import view_scorer

        t0 = time.perf_counter()
        if target.box is None:
            return Estimate(target.obj_id, None, failed="the box tier needs a box")
        mask = target.mask if target.mask is not None else segment_in_box(image, target.box)
        hyps = coarse_hypotheses(self.library, image, camera, target.box, obj_ids=[target.obj_id], top_k=self.top_k, mask=mask,
                                 silhouette_weight=self.silhouette_weight, box_search=self.box_search_box_tier,
                                 colour_layout_weight=self.pipeline_options.colour_layout_weight,
                                 view_scores=view_scorer(self.pipeline_options, self.library),
                                 view_weight=self.pipeline_options.view_weight)
        if not hyps:
            return Estimate(target.obj_id, None, failed="no exemplar of this object in the library")
        # Every hypothesis starts one refinement (each aligned briefly, the best finished); the
        # box is the object's exact visible box here, so the refinement's box term holds it.
        # The segmentation is refine's own (the CRF with the silhouette as a soft prior): measured
        # on real LM-O, AR_MSPD 0.523 against 0.477 with GrabCut and its wide seed margins (prior
        # widths 0.08 / 0.12 / 0.16 of the object's size: 0.523 / 0.516 / 0.529).
        # An articulated object holds to GrabCut's cut of the box: its own segmentation is seeded
        # by the first start's silhouette only, which is off in shape too (first 10 synthetic
        # images, no oracle mask: success 0.067 -> 0.133).
        held = target.mask if target.mask is not None or hyps[0].joints is None else mask
        best = refine(image, camera, target.model, hyps[0].pose, mask=held, box=target.box, features=self.features,
                      init_uncertainty=(30.0, 0.3, 0.3), init_joints=hyps[0].joints,
                      other_starts=[h.start for h in hyps[1:]],
                      screen_iterations=self.pipeline_options.screen_iterations, finalists=self.box_finalists,
                      appearance=self.pipeline_options.appearance)
        if not best.ok:
            best.time_s = time.perf_counter() - t0
            return best
        k = best.extra.get("start", 0)
        best.coarse_pose = hyps[k if k < len(hyps) else 0].pose
        best.time_s = time.perf_counter() - t0
        return best
