"""RTHO's shared science: structures, ground motions, objectives, optimizers and the RTHS core.

Nothing in this package talks HTTP or SQL; the server and the rig agent both import it.
"""

__version__ = "0.1.0"
