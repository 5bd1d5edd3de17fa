"""The Identifier service: decode, embed, search, gate, and call the re-ranker when it helps."""
