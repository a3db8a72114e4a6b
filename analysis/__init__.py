"""The analysis service: symbolic simplification, averaging and continuation of found laws.

It imports :mod:`crystalbox` only and reads fronts from the bus or the run log.
"""
