"""Exact dynamic programming (being written)."""
