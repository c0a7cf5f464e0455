"""The compiled IK loop (ik/_ckernel.c) gives the Python reference loop's answers (eqs. 10-18).

Every comparison runs the same problem through ``RcmSolver(backend="c")`` and
``RcmSolver(backend="python")`` and requires the same iteration count, the
same convergence flag, and q and both errors equal to 1e-12. The kernel
tests are skipped only when the kernel is not built and no C compiler
exists; with a compiler and no kernel they fail (build it with
``python -m pip install -e . --no-deps --no-build-isolation``).
"""

from __future__ import annotations

import ast
import math
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import ik.rcm as rcm
from ik import DEFAULT_LIMITS, MODIFIED_LIMITS, Meca500, RcmSolver
from ik.kinematics import TOOL_DIR6
from ik.params import MDH, TOOL_A_M
from ik.reparam import UPS_MAX
from ik.tracking import FIG5_ENTRY_M, UPRIGHT_GUESS_Q

ENTRY = np.array(FIG5_ENTRY_M)
LIMITS = {"default": DEFAULT_LIMITS, "modified": MODIFIED_LIMITS}


def _c_compiler_available() -> bool:
    cc = (os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc").split()  # as setuptools picks it
    return bool(cc) and shutil.which(cc[0]) is not None


@pytest.fixture(scope="module")
def needs_kernel():
    if rcm.ckernel() is None:
        if _c_compiler_available():
            pytest.fail(
                "ik._ckernel is not built although a C compiler exists: "
                "run `python -m pip install -e . --no-deps --no-build-isolation`"
            )
        pytest.skip("ik._ckernel is not built and no C compiler exists: only the pure-Python loop is available")


@pytest.fixture(params=["c", "python"])
def backend(request):
    """Each backend in turn; the C one only where the kernel can be tested."""
    if request.param == "c":
        request.getfixturevalue("needs_kernel")
    return request.param


#: the rest postures the agreement tests run with: none (eqs. 10-18 alone) and a home-like pose
POSTURES = {"none": None, "home": (-0.155, 0.058, -0.162, 0.0, 0.104, -1.571)}


def pair(limits=DEFAULT_LIMITS, **kw) -> tuple[RcmSolver, RcmSolver]:
    return RcmSolver(Meca500(), limits, backend="c", **kw), RcmSolver(Meca500(), limits, backend="python", **kw)


def assert_same(c, p) -> None:
    assert c.iterations == p.iterations, (c, p)
    assert c.converged == p.converged, (c, p)
    np.testing.assert_allclose(c.q, p.q, rtol=0.0, atol=1e-12)
    for name in ("tip_error", "rcm_error"):
        a, b = getattr(c, name), getattr(p, name)
        assert abs(a - b) <= 1e-12 * max(1.0, abs(b)), (name, a, b)


def prime_warm_start(solver: RcmSolver, ups) -> np.ndarray:
    """Put ``solver`` in the state its last answer had saturated coordinates ``ups`` (eq. 11); returns that q."""
    ups = tuple(float(u) for u in ups)
    q = [solver._half_range[i] * math.atan(ups[i]) + solver._mid[i] for i in range(6)]
    arr = np.frombuffer(np.array(q).tobytes())
    solver._warm = (arr, arr.tolist(), ups)
    return arr


# ---------------------------------------------------------------- agreement


joint_fraction = st.floats(0.02, 0.98)


@settings(max_examples=25, deadline=None)
@given(
    limits=st.sampled_from(sorted(LIMITS)),
    fractions=st.lists(joint_fraction, min_size=6, max_size=6),
    dc=st.floats(0.0, 0.15),
)
def test_cold_solves_with_restarts_agree_with_the_python_loop(needs_kernel, limits, fractions, dc):
    lim = LIMITS[limits]
    q_true = lim.lower_array + np.array(fractions) * (lim.upper_array - lim.lower_array)
    robot = Meca500()
    tip, c = robot.tip(q_true), robot.point_on_tool(q_true, dc)
    sc, sp = pair(lim)
    assert_same(sc.solve_cold(tip, c, np.zeros(6), max_restarts=4), sp.solve_cold(tip, c, np.zeros(6), max_restarts=4))


@settings(max_examples=80, deadline=None)
@given(
    limits=st.sampled_from(sorted(LIMITS)),
    fractions=st.lists(joint_fraction, min_size=6, max_size=6),
    dc=st.floats(0.0, 0.15),
    q0=st.lists(st.floats(-4.0, 4.0), min_size=6, max_size=6),
    posture=st.sampled_from(sorted(POSTURES)),
)
def test_cold_solves_agree_with_the_python_loop(needs_kernel, limits, fractions, dc, q0, posture):
    lim = LIMITS[limits]
    q_true = lim.lower_array + np.array(fractions) * (lim.upper_array - lim.lower_array)
    robot = Meca500()
    tip, c = robot.tip(q_true), robot.point_on_tool(q_true, dc)
    sc, sp = pair(lim, posture_q=POSTURES[posture])
    assert_same(sc.solve(tip, c, q0), sp.solve(tip, c, q0))
    assert_same(sc.solve_free(tip, q0), sp.solve_free(tip, q0))


@pytest.mark.parametrize("posture", sorted(POSTURES))
@pytest.mark.parametrize("limits", sorted(LIMITS))
def test_warm_tracking_agrees_step_by_step(needs_kernel, limits, posture):
    rng = np.random.default_rng(5)
    sc, sp = pair(LIMITS[limits], posture_q=POSTURES[posture])
    for _ in range(6):
        start = ENTRY + np.r_[rng.uniform(-0.005, 0.005, 2), -rng.uniform(0.02, 0.04)]
        qc = qp = sp.solve(start, ENTRY, sp.solve_free(ENTRY + [0, 0, 0.01], UPRIGHT_GUESS_Q).q).q
        sc._warm = sp._warm  # both start warm from the same answer
        tip = start
        for _ in range(40):
            tip = tip + 0.001 * rng.normal(size=3) / math.sqrt(3)
            rc, rp = sc.solve(tip, ENTRY, qc), sp.solve(tip, ENTRY, qp)
            assert_same(rc, rp)
            qc, qp = rc.q, rp.q


def test_warm_start_from_an_equal_copy_matches_the_python_loop(needs_kernel):
    sc, sp = pair()
    target = ENTRY - [0.0, 0.0, 0.03]
    q = sp.solve(target, ENTRY, sp.solve_free(ENTRY + [0, 0, 0.01], UPRIGHT_GUESS_Q).q).q
    sc.solve(target, ENTRY, q)
    for q0 in (sc._warm[0].copy(), list(sc._warm[1])):  # same values, not our own array
        nxt = target + [0.0005, 0.0, -0.0005]
        assert_same(sc.solve(nxt, ENTRY, q0), sp.solve(nxt, ENTRY, sp._warm[0].copy()))
        sc.solve(target, ENTRY, q)
        sp.solve(target, ENTRY, q)


@pytest.mark.parametrize("limits", sorted(LIMITS))
def test_unreachable_targets_give_the_same_best_effort(needs_kernel, limits):
    sc, sp = pair(LIMITS[limits])
    cases = [
        ([1.0, 1.0, 1.0], ENTRY),  # far outside the workspace
        (ENTRY - [0, 0, 0.2], ENTRY),  # deeper than the tool
        (ENTRY - [0, 0, 0.03], ENTRY + [0.3, -0.2, 0.1]),  # rcm off the reachable shaft
        ([0.0, -0.4, 0.05], [0.0, -0.4, 0.2]),  # tip beyond reach, rcm exactly one tool length away
    ]
    for tip, c in cases:
        rc, rp = sc.solve(tip, c, UPRIGHT_GUESS_Q), sp.solve(tip, c, UPRIGHT_GUESS_Q)
        assert not rp.converged
        assert_same(rc, rp)
        assert LIMITS[limits].contains(rc.q, strict=True)
    # degenerate: both task points at the base origin (dc = L)
    assert_same(sc.solve([0.0] * 3, [0.0] * 3, UPRIGHT_GUESS_Q), sp.solve([0.0] * 3, [0.0] * 3, UPRIGHT_GUESS_Q))
    for tip in ([2.0, -2.0, 5.0], [-0.5, 0.0, -1.0]):
        assert_same(sc.solve_free(tip, UPRIGHT_GUESS_Q), sp.solve_free(tip, UPRIGHT_GUESS_Q))


@pytest.mark.parametrize("mu", [1e-300, 1e-6])
def test_extreme_saturated_coordinates_hit_the_clamp_and_nan_guard_identically(needs_kernel, monkeypatch, mu):
    """Warm starts at |ups| = UPS_MAX make Jc nearly singular; with tiny damping the step overflows to NaN."""
    nan_steps = []
    reference_step = rcm.dls_step

    def counting_step(J, dd, e, mu_, k):
        du = reference_step(J, dd, e, mu_, k)
        nan_steps.append(any(d != d for d in du))
        return du

    monkeypatch.setattr(rcm, "dls_step", counting_step)  # the Python loop's step; the kernel has its own
    rng = np.random.default_rng(21)
    for limits in LIMITS.values():
        for _ in range(15):
            ups = rng.choice([-UPS_MAX, UPS_MAX, 0.0, 1e7, -3e5, 0.5], 6)
            tip, c = rng.uniform(-0.4, 0.4, 3), rng.uniform(-0.4, 0.4, 3)
            sc, sp = pair(limits, mu=mu, max_iterations=25)
            rc = sc.solve(tip, c, prime_warm_start(sc, ups))
            rp = sp.solve(tip, c, prime_warm_start(sp, ups))
            assert_same(rc, rp)
            assert np.all(np.isfinite(rc.q)) and limits.contains(rc.q, strict=True)
            assert sc._warm[2] == tuple(sp._warm[2])
    if mu < 1e-100:
        assert any(nan_steps), "the NaN guard was never exercised"


def test_the_kernel_takes_its_geometry_from_the_arguments(needs_kernel):
    """Raising d_1 by 10 mm in the table given to the kernel lowers the real tip by 10 mm."""
    robot = Meca500()
    solver = RcmSolver(robot, backend="c")
    shift = 0.01
    solver._kernel = rcm.ckernel().Kernel(
        alpha=[r.alpha_rad for r in MDH],
        a=[r.a_m for r in MDH],
        d=[r.d_m + (shift if i == 0 else 0.0) for i, r in enumerate(MDH)],
        offset=[r.theta_offset_rad for r in MDH],
        tool_dir=TOOL_DIR6,
        tool_a=TOOL_A_M,
        half_range=solver._half_range,
        mid=solver._mid,
        ups_max=UPS_MAX,
    )
    target = ENTRY - [0.0, 0.0, 0.03]
    res = solver.solve(target, ENTRY, RcmSolver(robot).solve_free(ENTRY + [0, 0, 0.01], UPRIGHT_GUESS_Q).q)
    assert res.converged
    np.testing.assert_allclose(robot.tip(res.q), target - [0.0, 0.0, shift], atol=1e-6)


def test_kernel_rejects_malformed_arguments(needs_kernel):
    k = RcmSolver(backend="c")._kernel
    good = ([0.1, 0.0, 0.2], [0.1, 0.0, 0.3], 0.05, 0.15, [0.0] * 6, None, 1.0, 1e-6, 1e-7, 0.05, 10, None, 0.0, 0.0)
    assert k.run(*good)[3] >= 0
    with pytest.raises(TypeError, match="14 arguments"):
        k.run(*good[:-1])
    with pytest.raises(ValueError, match="ups_rest must have 6 values"):
        k.run(*good[:11], [0.0] * 5, 0.002, 1e-4)
    with pytest.raises(ValueError, match="ups must have 6 values"):
        k.run(*good[:4], [0.0] * 5, *good[5:])
    with pytest.raises(TypeError):
        k.run(*good[:2], "deep", *good[3:])
    with pytest.raises(ValueError, match="alpha must have 6 values"):
        rcm.ckernel().Kernel([0.0] * 5, [0.0] * 6, [0.0] * 6, [0.0] * 6, (0, 0, 1), 0.0, [1.0] * 6, [0.0] * 6, UPS_MAX)


# ---------------------------------------------------------------- backend selection and the call path


def test_auto_backend_uses_the_kernel_when_built_unless_forced_to_python(monkeypatch):
    monkeypatch.delenv(rcm.PURE_PYTHON_ENV, raising=False)
    assert RcmSolver().backend == ("python" if rcm.ckernel() is None else "c")
    monkeypatch.setenv(rcm.PURE_PYTHON_ENV, "1")
    assert RcmSolver().backend == "python"
    assert RcmSolver(backend="python")._kernel is None


def test_without_the_kernel_auto_falls_back_and_c_is_refused(monkeypatch):
    monkeypatch.delenv(rcm.PURE_PYTHON_ENV, raising=False)
    monkeypatch.setattr(rcm, "ckernel", lambda: None)
    solver = RcmSolver()
    assert solver.backend == "python"
    assert solver.solve_free(ENTRY, UPRIGHT_GUESS_Q).converged
    with pytest.raises(ImportError, match="ik._ckernel"):
        RcmSolver(backend="c")
    with pytest.raises(ValueError, match="backend"):
        RcmSolver(backend="fortran")


def test_returned_joints_can_never_be_made_writable(backend):
    res = RcmSolver(backend=backend).solve_free(ENTRY, UPRIGHT_GUESS_Q)
    with pytest.raises(ValueError):
        res.q[0] = 0.0
    with pytest.raises(ValueError):
        res.q.setflags(write=True)
    assert res.q.dtype == np.float64 and res.q.shape == (6,)
    assert DEFAULT_LIMITS.contains(res.q, strict=True)
    assert res == rcm.IkResult(res.q, res.converged, res.iterations, res.tip_error, res.rcm_error)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(tip_target=np.array([np.nan, 0.0, 0.0])), "tip_target"),
        (dict(rcm_point=np.array([0.0, -np.inf, 0.0])), "rcm_point"),
        (dict(q0=np.array([0.0, 0.0, 0.0, np.inf, 0.0, 0.0])), "q0"),
        (dict(q0=np.zeros(7)), "q0"),
        (dict(q0=np.array(list("abcdef"))), "q0"),
        (dict(tip_target=np.array([0.1, 0.0, 0.1], dtype=object)), None),
    ],
)
def test_array_inputs_are_validated_like_lists(backend, kwargs, name):
    solver = RcmSolver(backend=backend)
    args = dict(tip_target=ENTRY - [0, 0, 0.03], rcm_point=ENTRY, q0=np.array(UPRIGHT_GUESS_Q))
    args.update(kwargs)
    if name is None:  # a numeric object array is fine
        assert solver.solve(**args).iterations >= 0
        return
    with pytest.raises(ValueError, match=name):
        solver.solve(**args)


def test_integer_arrays_are_accepted_as_joint_angles(needs_kernel):
    sc, sp = pair()
    assert_same(sc.solve_free(ENTRY, np.zeros(6, dtype=int)), sp.solve_free(ENTRY, np.zeros(6, dtype=int)))


def _setup_py_flags() -> list[str]:
    """The C flags setup.py builds the kernel with on this platform (its ``_FLAGS`` list)."""
    tree = ast.parse((Path(__file__).resolve().parents[1] / "setup.py").read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "_FLAGS" for t in node.targets):
            value = node.value
            if isinstance(value, ast.IfExp):  # [] if sys.platform == "win32" else [...]
                value = value.body if sys.platform == "win32" else value.orelse
            return list(ast.literal_eval(value))
    raise AssertionError("setup.py has no _FLAGS list")


@pytest.mark.skipif(sys.platform == "win32", reason="the gcc/clang warning flags")
@pytest.mark.parametrize("relpath", ["ik/_ckernel.c", "drivers/meca500/_sendguard.c"])
def test_each_c_extension_compiles_without_a_warning(tmp_path, relpath):
    """Each C source setup.py builds, with its flags plus -Werror: a new compiler warning fails the suite."""
    if not _c_compiler_available():
        pytest.skip("no C compiler")
    flags = _setup_py_flags()
    assert "-Wall" in flags and "-Wextra" in flags
    cc = (os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc").split()
    source = Path(__file__).resolve().parents[1] / relpath
    cmd = [
        *cc,
        *flags,
        "-Werror",
        "-fPIC",
        f"-I{sysconfig.get_paths()['include']}",
        "-c",
        str(source),
        "-o",
        str(tmp_path / "out.o"),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, f"{' '.join(cmd)}\n{done.stdout}{done.stderr}"
    assert (tmp_path / "out.o").stat().st_size > 0
