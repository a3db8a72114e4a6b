"""The coordinator: NSGA-II genetic programming that farms candidate laws out to workers.

It imports :mod:`crystalbox` only and talks to workers over the bus.
"""
