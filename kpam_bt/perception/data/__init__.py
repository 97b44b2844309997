"""Labelled RGB-D frames for the perception networks: the format, scene sampling, generation."""
