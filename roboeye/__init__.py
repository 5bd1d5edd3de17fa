"""RoboEye: warehouse item identification by 2D retrieval with gated geometric re-ranking."""

__version__ = "0.1.0"
