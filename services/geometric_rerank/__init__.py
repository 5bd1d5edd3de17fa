"""The Reranker service: geometric scores for the 2D top K of a query."""
