"""The simulated cell: table, Panda, fixtures, cameras, and object categories with exact keypoints."""
