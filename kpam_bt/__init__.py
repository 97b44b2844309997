"""kpam_bt: kPAM keypoint affordances as a behaviour-tree task executive with plugin skills."""

__version__ = "0.1.0"
