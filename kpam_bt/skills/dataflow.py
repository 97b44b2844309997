"""The blackboard keys of the pick-and-place data flow (docs/architecture.md, One trial), in one place.

Skills declare ports with these keys as defaults; a tree remaps a port only where its data
flows differently (e.g. the single-view variant perceives straight into ``keypoints``). Types
are those of the skills' ports; "->" reads "written by -> read by".
"""

KEYPOINTS_VIEW = "keypoints_view"
"""KeypointEstimate (world frame, with confidence) from one view. Perceive -> FuseKeypoints."""

KEYPOINT_VIEWS = "keypoint_views"
"""tuple of KeypointEstimate: the views of this perception round. FuseKeypoints (in and out); forgotten when a
pick attempt starts (the object may have moved)."""

OBJECT_POINTS = "object_points"
"""ndarray (N, 3) [m]: the object's segmented points in the first view of this perception round. Perceive (in and
out) -> MoveToViewpoint (where to look), PlanGrasp, Grasp (the held object's proxy); forgotten when a pick
attempt starts."""

KEYPOINTS = "keypoints"
"""KeypointEstimate fused over the round's views. FuseKeypoints -> CheckKeypointConfidence, SolveKpam, PlanGrasp,
RePerceive (the pre-grasp reference)."""

VIEWPOINT_INDEX = "viewpoint_index"
"""int: how many viewpoints of the set around the object were used. MoveToViewpoint (in and out)."""

KPAM_SOLUTION_INDEX = "kpam_solution_index"
"""int: which kPAM solution to use along the spec's free degree of freedom (0 = the optimum). Increment ->
SolveKpam; forgotten when a pick attempt starts."""

KPAM_SOLUTION = "kpam_solution"
"""KpamSolution (T_action, cost, violations, status) for the object as perceived before the grasp. SolveKpam ->
PlanGrasp, RePerceive (and Approach when there is no re-perception)."""

GRASP_CANDIDATES = "grasp_candidates"
"""tuple of grasp candidates (X_WG, width, score), best first. PlanGrasp -> Grasp."""

GRASP_INDEX = "grasp_index"
"""int: which candidate to grasp with (0 = the best). Increment (next grasp, regrasp) -> Grasp; kept over
attempts, so a regrasp uses the next candidate."""

GRASP = "grasp"
"""The executed grasp: the candidate and the gripper pose X_WG when the object was lifted. Grasp -> RePerceive,
Approach."""

ACTION = "action"
"""KpamSolution corrected for how the object sits in the hand (seen by the fixed camera). RePerceive -> Approach."""

PLACE_POSE = "place_pose"
"""4x4 X_WG of the gripper at the place goal (X_WG_goal = T_action X_WG). Approach -> Place."""

PERCEPTION_LOG = "perception_log"
"""tuple of PerceivedKeypoints (kpam_bt.skills.perception_stage): what the skills acted on, for the runner to score
against ground truth after the run. SolveKpam (the first detection), RePerceive (in the hand), appended; never read
by the tree."""
