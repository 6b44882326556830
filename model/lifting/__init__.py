"""Lifting: from per-window log ratios to metric tracks (causal fusion in `fusion`)."""
