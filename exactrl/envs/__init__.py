"""Environments (being written)."""
