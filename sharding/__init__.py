"""Mesh construction and logical-axis rules (DESIGN §8)."""
