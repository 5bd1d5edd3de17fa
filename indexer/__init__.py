"""Offline jobs: build and publish index bundles, train the gate, evaluate."""
