"""Place: the straight line from the pre-place pose to the place pose (the paper's T_approach -> T_action)."""

from __future__ import annotations

from typing import Any

import numpy as np
from py_trees.ports import PortInformation

from kpam_bt.skills.approach import PlaceSkill, preplace_pose
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.grasp import ExecutedGrasp
from kpam_bt.skills import dataflow as keys


class Place(PlaceSkill):
    """Move the held object in a straight line to the place pose; it may touch the task's fixtures."""

    INPUT_PORTS = {
        keys.PLACE_POSE: PortInformation(np.ndarray, description="4x4 X_WT of the tool at the place goal"),
        keys.GRASP: PortInformation(ExecutedGrasp, description="the executed grasp and the held object"),
    }
    errors = frozenset({ErrorCode.UNREACHABLE, ErrorCode.GRASP_LOST, ErrorCode.COLLISION, ErrorCode.TIMEOUT})

    def start(self) -> Any:
        from kpam_bt.manipulation.carry import place_along

        X_WT_place = self.get_input(keys.PLACE_POSE)
        held = self.get_input(keys.GRASP).held
        return place_along(self.toolbox, preplace_pose(self.problem, X_WT_place), X_WT_place, held=held)
