"""Function approximation (torch): the same objectives trained from samples with neural networks.

Empty for now; later issues add features, networks and gymnasium tasks. It imports :mod:`exactrl`,
never the other way round, and imports torch lazily.
"""

__all__: list[str] = []
