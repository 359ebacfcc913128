"""Pair building: alignment of failed states to the correction, synthetic preferred chunks, the pairs table."""
