"""The AMoD world: fleet state as arrays, demand, pick-ups and drop-offs, collisions and metrics."""
