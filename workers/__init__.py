"""Workers: processes that evaluate candidate laws sent over the bus.

They import :mod:`crystalbox` only. Today this package holds the fast evaluator: the
compiled kernel (:mod:`workers.kernel`) and :class:`~workers.fast.FastEvaluator`.
"""

from .fast import FastEvaluator, Program, compile_program, warm_up

__all__ = ["FastEvaluator", "Program", "compile_program", "warm_up"]
