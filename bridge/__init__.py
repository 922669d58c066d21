"""mrhil bridge: the CAN contract, codecs, bus opening, MCAP recording, replay and Rerun views.

``bridge`` is the shared layer: ``controller`` and ``plant_sim`` import it, it imports neither.
"""

from bridge._version import __version__

__all__ = ["__version__"]
