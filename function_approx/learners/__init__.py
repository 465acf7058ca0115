"""The learners: each trains one objective of ``DESIGN.md`` and writes only its update."""
