"""The two gRPC services: embed_gate (stage one and the gate) and geometric_rerank (stage two)."""
