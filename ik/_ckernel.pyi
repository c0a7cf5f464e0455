"""Type stub of the compiled kernel ik/_ckernel.c (built by setup.py when a C compiler exists)."""

from collections.abc import Sequence

class Kernel:
    """The RCM IK loop for one robot and limit set."""

    def __init__(
        self,
        alpha: Sequence[float],
        a: Sequence[float],
        d: Sequence[float],
        offset: Sequence[float],
        tool_dir: Sequence[float],
        tool_a: float,
        half_range: Sequence[float],
        mid: Sequence[float],
        ups_max: float,
    ) -> None: ...
    def run(
        self,
        tip_d: Sequence[float],
        c_d: Sequence[float],
        dc: float,
        tool_length: float,
        ups: Sequence[float],
        q: Sequence[float] | None,
        k: float,
        mu: float,
        tol_m: float,
        emax: float,
        n_max: int,
        ups_rest: Sequence[float] | None,
        k0: float,
        cap: float,
        /,
    ) -> tuple[bytes, tuple[float, ...], bool, int, float, float]:
        """(q_bytes, ups, converged, iterations, tip_error, rcm_error): the loop of RcmSolver._run (eqs. 10-18)."""
