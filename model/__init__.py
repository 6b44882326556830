"""Seurat model: network, windows, training, the synthetic world and shipped weights."""
