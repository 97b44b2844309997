"""Steppable manipulation primitives (pick, carry, place, release, retreat) and the scripted pick-and-place."""
