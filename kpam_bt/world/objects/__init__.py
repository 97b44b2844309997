"""Object categories, procedural instance generators, and the asset-directory loader."""
