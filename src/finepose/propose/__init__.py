"""Region proposals (SPEC §4): image regions that may show a known object, with candidate objects."""

from finepose.propose.classical import propose_regions, slic_superpixels
from finepose.propose.proposal import Proposal, covering_proposal, mask_box, mask_iou

__all__ = ["Proposal", "covering_proposal", "mask_box", "mask_iou", "propose_regions", "slic_superpixels"]
