"""Workers: processes that evaluate candidate laws sent over the bus.

They import :mod:`crystalbox` only. Today this package holds the fast evaluator: the
compiled kernel (:mod:`workers.kernel`) and :class:`~workers.fast.FastEvaluator`.
"""

from .fast import DENSE_MAX_SIZE, FastEvaluator, NetworkArrays, Program, compile_program, network_arrays, warm_up

__all__ = [
    "DENSE_MAX_SIZE", "FastEvaluator", "NetworkArrays", "Program", "compile_program", "network_arrays", "warm_up",
]
