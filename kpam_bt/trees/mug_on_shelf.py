"""mug_on_shelf: stand a mug upright on the shelf (the paper's "mug on shelf" task).

Only the top and bottom centres matter; they are visible from most views, but a mug lying on its
side seen side-on, handle hidden, has them easily mixed up (the paper's one upside-down failure,
Sec. 6.2): up to two new views for the viewpoint recovery.
"""

from kpam_bt.trees.compose import TreeOptions, tree_variants

build, build_no_reperceive, build_single_view, build_no_recovery = tree_variants(
    "mug_on_shelf", category="mug", doc="Stand a mug upright on the shelf", options=TreeOptions(max_new_views=2)
)
