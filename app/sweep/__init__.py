"""Experiments at scale (`python -m app sweep`): the wiring that runs whole headless missions over
scenarios, seeds and settings, and the table and report built from them."""
