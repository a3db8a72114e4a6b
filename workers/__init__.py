"""Workers: processes that evaluate candidate laws sent over the bus.

They import :mod:`crystalbox` only; today they evaluate with its reference evaluator.
"""
