"""Offline jobs: build and publish index bundles, train the gate and the deep models, evaluate."""
