"""The damped least-squares step of eqs. 12-18, unrolled for 6x6 at import time.

A Python loop over a 6x6 Cholesky costs more than the arithmetic; generating
straight-line code once (from the loop below) makes the step several times
faster without a compiled extension. ``dls_step_reference`` is the plain
version the tests compare against.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import cast

N = 6

#: ``dls_step(J, dd, e, mu, k) -> du``: J 6 rows of 6, dd and e 6 floats, du 6 floats.
DlsStep = Callable[[Sequence[Sequence[float]], Sequence[float], Sequence[float], float, float], tuple[float, ...]]


def _generate_source(n: int = N) -> str:
    out = ["def dls_step(J, dd, e, mu, k):"]
    for r in range(n):
        out.append(f"    J{r} = J[{r}]")
        out.append(
            "    "
            + ", ".join(f"c{r}{c}" for c in range(n))
            + " = "
            + ", ".join(f"J{r}[{c}] * dd[{c}]" for c in range(n))
        )
    out.append("    " + ", ".join(f"e{i}" for i in range(n)) + " = e")
    for r in range(n):  # A = Jc Jc^T + mu I, lower triangle
        for c in range(r + 1):
            expr = " + ".join(f"c{r}{m} * c{c}{m}" for m in range(n))
            out.append(f"    a{r}{c} = {expr}" + (" + mu" if r == c else ""))
    for i in range(n):  # Cholesky A = L L^T
        for j in range(i + 1):
            s = f"a{i}{j}" + "".join(f" - l{i}{m} * l{j}{m}" for m in range(j))
            if i == j:
                out.append(f"    s = {s}")
                out.append(f"    l{i}{i} = _sqrt(s) if s > 0.0 else 1e-150")
                out.append(f"    il{i} = 1.0 / l{i}{i}")
            else:
                out.append(f"    l{i}{j} = ({s}) * il{j}")
    for i in range(n):  # L y = e
        out.append(f"    y{i} = (e{i}" + "".join(f" - l{i}{m} * y{m}" for m in range(i)) + f") * il{i}")
    for i in range(n - 1, -1, -1):  # L^T z = y
        out.append(f"    z{i} = (y{i}" + "".join(f" - l{m}{i} * z{m}" for m in range(i + 1, n)) + f") * il{i}")
    terms = ", ".join("k * (" + " + ".join(f"c{r}{i} * z{r}" for r in range(n)) + ")" for i in range(n))
    out.append(f"    return ({terms})")
    return "\n".join(out) + "\n"


_namespace: dict[str, object] = {"_sqrt": math.sqrt}
exec(compile(_generate_source(), "<ik.dls.dls_step>", "exec"), _namespace)  # the source is generated above
dls_step = cast(DlsStep, _namespace["dls_step"])
dls_step.__doc__ = "k * Jc^T (Jc Jc^T + mu I)^-1 e with Jc = J diag(dd) (eqs. 12-18); J is 6 rows of 6."


def dls_step_reference(
    J: Sequence[Sequence[float]], dd: Sequence[float], e: Sequence[float], mu: float, k: float
) -> tuple[float, ...]:
    """The same step with numpy, for tests."""
    import numpy as np

    Jc = np.asarray(J, dtype=float) * np.asarray(dd, dtype=float)[None, :]
    A = Jc @ Jc.T + mu * np.eye(len(e))
    return tuple(k * (Jc.T @ np.linalg.solve(A, np.asarray(e, dtype=float))))


def posture_step(
    J: Sequence[Sequence[float]], dd: Sequence[float], mu: float, dev: Sequence[float], k0: float, cap: float
) -> list[float]:
    """The posture term added to :func:`dls_step` when the solver has a rest posture.

    ``-k0 (I - Jc^T (Jc Jc^T + mu I)^-1 Jc) dev`` with ``Jc = J diag(dd)`` and ``dev = ups - ups_rest``
    (the saturated coordinates' distance from the rest posture), its largest component clamped to
    ``cap``. The projector is the damped one of eqs. 12-18, so the term moves the joints (almost)
    only where the task does not see it: the tool's roll about its own axis, which neither task point
    constrains. Without it that one free direction drifts: the pseudo-inverse is not cyclic (a tip
    moved round a closed path does not bring the joints back), and the wrist winds up lap after lap.
    The sums are in ik/_ckernel.c's order (the kernel gives the same bits)."""
    n = N
    c = [[J[r][m] * dd[m] for m in range(n)] for r in range(n)]
    A = [[0.0] * n for _ in range(n)]
    for r in range(n):
        for cc in range(r + 1):
            s = c[r][0] * c[cc][0]
            for m in range(1, n):
                s = s + c[r][m] * c[cc][m]
            A[r][cc] = s + mu if r == cc else s
    L = [[0.0] * n for _ in range(n)]
    il = [0.0] * n
    for i in range(n):
        for j in range(i + 1):
            s = A[i][j]
            for m in range(j):
                s = s - L[i][m] * L[j][m]
            if i == j:
                L[i][i] = math.sqrt(s) if s > 0.0 else 1e-150
                il[i] = 1.0 / L[i][i]
            else:
                L[i][j] = s * il[j]
    w = []
    for r in range(n):
        s = c[r][0] * dev[0]
        for m in range(1, n):
            s = s + c[r][m] * dev[m]
        w.append(s)
    y = [0.0] * n
    for i in range(n):
        s = w[i]
        for m in range(i):
            s = s - L[i][m] * y[m]
        y[i] = s * il[i]
    z = [0.0] * n
    for i in range(n - 1, -1, -1):
        s = y[i]
        for m in range(i + 1, n):
            s = s - L[m][i] * z[m]
        z[i] = s * il[i]
    nd = []
    for i in range(n):
        s = c[0][i] * z[0]
        for r in range(1, n):
            s = s + c[r][i] * z[r]
        nd.append(-k0 * (dev[i] - s))
    big = max(abs(v) for v in nd)
    scale = cap / big if big > cap else 1.0
    return [v * scale for v in nd]
