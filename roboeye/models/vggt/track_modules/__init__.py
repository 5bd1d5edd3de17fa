"""Pieces of the VGGT iterative tracker (``BaseTrackerPredictor``), one concept per file."""
