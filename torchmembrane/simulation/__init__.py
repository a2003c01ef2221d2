"""Scenes (what a simulation contains) and the time loop that runs them."""
