"""kpam-bt-pose-baseline: the pose-based pick-and-place baseline of the kPAM paper (Sec. 5) as a kpam_bt plugin.

It registers two skills (``PoseBaselineAction``, ``PoseBaselineActionScaled``) under
``kpam_bt.skills`` and one pose tree per task (``<task>_pose``, ``<task>_pose_scaled``) under
``kpam_bt.trees``; see README.md.
"""
