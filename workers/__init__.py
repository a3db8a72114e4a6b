"""Workers: processes that evaluate candidate laws sent over the bus, and the same evaluation in process.

They import :mod:`crystalbox` only. The compiled kernel (:mod:`workers.kernel`) behind
:class:`~workers.fast.FastEvaluator`; :class:`~workers.local.LocalEvaluator`, the
in-process :class:`crystalbox.evaluator.Evaluator`; the worker process
(:mod:`workers.service`, started as ``crystalbox worker``).
"""

from .fast import DENSE_MAX_SIZE, FastEvaluator, NetworkArrays, Program, compile_program, network_arrays, warm_up
from .local import LocalEvaluator, fast_evaluator

__all__ = [
    "DENSE_MAX_SIZE", "FastEvaluator", "LocalEvaluator", "NetworkArrays", "Program", "compile_program",
    "fast_evaluator", "network_arrays", "warm_up",
]
