"""Batched convex solves in JAX for the replanning strategies of the Monte Carlo."""
