"""Procedural multi-view rooms: exact footprints, camera placements and their layout boundaries."""
