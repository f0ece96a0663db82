"""Policies: the networks, their checkpoints, and loading a checkpoint into a runnable policy."""
