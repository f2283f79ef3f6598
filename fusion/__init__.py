"""Pure estimation code: the per-badge EKF, its smoother, geodesy and the walk simulator.

Nothing in this package performs I/O or imports from ``app`` or ``ingest``.
"""
