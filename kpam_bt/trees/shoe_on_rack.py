"""shoe_on_rack: put a shoe on the shoe rack (the paper's "shoe on rack" task).

A shoe is grasped by its heel, and closing the gripper shifts it (the paper, Sec. 6.1); a grasp
planned from slightly wrong keypoints misses: up to three regrasp rounds.
"""

from kpam_bt.trees.compose import TreeOptions, tree_variants

build, build_no_reperceive, build_single_view, build_no_recovery = tree_variants(
    "shoe_on_rack", category="shoe", doc="Put a shoe on the shoe rack", options=TreeOptions(max_regrasps=3)
)
