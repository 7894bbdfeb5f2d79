"""Incremental object-centric structure-from-motion (tracks, mapper, run state)."""
