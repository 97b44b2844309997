"""mug_on_rack: hang a mug by its handle on the rack's peg (the paper's "mug on rack" task).

The handle centre must be seen, and the mug's body hides it from the viewpoints behind it:
up to three new views for the viewpoint recovery.
"""

from kpam_bt.trees.compose import TreeOptions, tree_variants

build, build_no_reperceive, build_single_view, build_no_recovery = tree_variants(
    "mug_on_rack", category="mug", doc="Hang a mug by its handle on the rack's peg", options=TreeOptions(max_new_views=3)
)
