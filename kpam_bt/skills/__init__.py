"""py_trees behaviours, one skill a module, each with a declared contract."""
