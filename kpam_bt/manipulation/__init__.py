"""Steppable manipulation primitives (pick, carry, place, release, retreat), the held object and the planning scene's object."""
