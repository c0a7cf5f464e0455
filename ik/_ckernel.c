/*
 * ik._ckernel: the iteration loop of ik.rcm.RcmSolver._run in C (paper eqs. 1-18).
 *
 * This is a line-by-line transcription of the Python reference loop
 * (ik/rcm.py RcmSolver._run_python, ik/kinematics.py joint_axes, tool_point,
 * task_jacobian_rows, ik/dls.py dls_step): every floating-point
 * expression is evaluated in the same order with the same libm calls, so on
 * IEEE-754 doubles without floating-point contraction (setup.py passes
 * -ffp-contract=off; clang also honours the pragma below) the results agree
 * with the Python loop to the last bit in practice. The tests
 * (unit_tests/test_ik_ckernel.py) check the agreement.
 *
 * No geometry is written down here: the MDH table (alpha_{i-1}, a_{i-1},
 * d_i, theta offset; eq. 1), the tool direction in frame 6 and a_6 (eqs.
 * 4-5), the reparametrisation constants (eq. 11) and the bound on |ups|
 * (ik.reparam.UPS_MAX) are given to Kernel()
 * by ik.rcm from ik.params.
 *
 * Kernel(alpha, a, d, offset, tool_dir, tool_a, half_range, mid, ups_max)
 * Kernel.run(tip_d, c_d, dc, tool_length, ups, q, k, mu, tol_m, emax, n_max, ups_rest, k0, cap)
 *     -> (q_bytes, ups, converged, iterations, tip_error, rcm_error)
 *
 * q_bytes is the best iterate's joints as 6 native doubles (the caller wraps
 * it with numpy.frombuffer: a read-only array); ups its saturated
 * coordinates (tuple of 6 floats); converged is the raw tolerance test (the
 * caller adds feasibility). If q is None it is computed from ups (eq. 11).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#endif

#define NJ 6

typedef struct {
    PyObject_HEAD
    double ca[NJ], sa[NJ], a[NJ], d[NJ], off[NJ];
    double tool_dir[3];
    double tool_a;
    double hr[NJ], mid[NJ];
    double ups_max;
} KernelObject;

/* ------------------------------------------------------------------ parsing */

static int
read_doubles(PyObject *obj, double *out, Py_ssize_t n, const char *name)
{
    PyObject *seq = PySequence_Fast(obj, name);
    if (seq == NULL) {
        PyErr_Format(PyExc_TypeError, "%s must be a sequence of %zd floats", name, n);
        return -1;
    }
    if (PySequence_Fast_GET_SIZE(seq) != n) {
        PyErr_Format(PyExc_ValueError, "%s must have %zd values, got %zd", name, n, PySequence_Fast_GET_SIZE(seq));
        Py_DECREF(seq);
        return -1;
    }
    PyObject **items = PySequence_Fast_ITEMS(seq);
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *it = items[i];
        double v = PyFloat_CheckExact(it) ? PyFloat_AS_DOUBLE(it) : PyFloat_AsDouble(it);
        if (v == -1.0 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return -1;
        }
        out[i] = v;
    }
    Py_DECREF(seq);
    return 0;
}

static int
read_double(PyObject *obj, double *out)
{
    double v = PyFloat_CheckExact(obj) ? PyFloat_AS_DOUBLE(obj) : PyFloat_AsDouble(obj);
    if (v == -1.0 && PyErr_Occurred())
        return -1;
    *out = v;
    return 0;
}

/* ------------------------------------------------------------------ Kernel() */

static int
Kernel_init(KernelObject *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"alpha", "a", "d", "offset", "tool_dir", "tool_a", "half_range", "mid", "ups_max", NULL};
    PyObject *alpha, *a, *d, *off, *tool_dir, *half_range, *mid;
    double tool_a, ups_max, alpha_v[NJ];
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OOOOOdOOd:Kernel", kwlist, &alpha, &a, &d, &off, &tool_dir, &tool_a,
                                     &half_range, &mid, &ups_max))
        return -1;
    if (read_doubles(alpha, alpha_v, NJ, "alpha") || read_doubles(a, self->a, NJ, "a") || read_doubles(d, self->d, NJ, "d") ||
        read_doubles(off, self->off, NJ, "offset") || read_doubles(tool_dir, self->tool_dir, 3, "tool_dir") ||
        read_doubles(half_range, self->hr, NJ, "half_range") || read_doubles(mid, self->mid, NJ, "mid"))
        return -1;
    for (int i = 0; i < NJ; i++) {
        /* exactly ik.kinematics: _CA = cos(alpha), _SA = sin(alpha) */
        self->ca[i] = cos(alpha_v[i]);
        self->sa[i] = sin(alpha_v[i]);
    }
    self->tool_a = tool_a;
    self->ups_max = ups_max;
    return 0;
}

/* ------------------------------------------------------------------ the maths */

/* ik.kinematics.joint_axes: origins and z axes of frames 1..6 and R6 (eq. 1). */
static void
chain(const KernelObject *K, const double q[NJ], double org[NJ][3], double zax[NJ][3], double R6[9])
{
    double r00 = 1.0, r01 = 0.0, r02 = 0.0, r10 = 0.0, r11 = 1.0, r12 = 0.0, r20 = 0.0, r21 = 0.0, r22 = 1.0;
    double px = 0.0, py = 0.0, pz = 0.0;
    for (int i = 0; i < NJ; i++) {
        double th = q[i] + K->off[i];
        double ct = cos(th), st = sin(th);
        double ca = K->ca[i], sa = K->sa[i], a = K->a[i], d = K->d[i];
        double tx = a, ty = -sa * d, tz = ca * d;
        double npx = px + r00 * tx + r01 * ty + r02 * tz;
        double npy = py + r10 * tx + r11 * ty + r12 * tz;
        double npz = pz + r20 * tx + r21 * ty + r22 * tz;
        px = npx;
        py = npy;
        pz = npz;
        double l10 = st * ca, l11 = ct * ca, l12 = -sa;
        double l20 = st * sa, l21 = ct * sa, l22 = ca;
        double n0, n1, n2;
        n0 = r00 * ct + r01 * l10 + r02 * l20;
        n1 = -r00 * st + r01 * l11 + r02 * l21;
        n2 = r01 * l12 + r02 * l22;
        r00 = n0; r01 = n1; r02 = n2;
        n0 = r10 * ct + r11 * l10 + r12 * l20;
        n1 = -r10 * st + r11 * l11 + r12 * l21;
        n2 = r11 * l12 + r12 * l22;
        r10 = n0; r11 = n1; r12 = n2;
        n0 = r20 * ct + r21 * l10 + r22 * l20;
        n1 = -r20 * st + r21 * l11 + r22 * l21;
        n2 = r21 * l12 + r22 * l22;
        r20 = n0; r21 = n1; r22 = n2;
        org[i][0] = px; org[i][1] = py; org[i][2] = pz;
        zax[i][0] = r02; zax[i][1] = r12; zax[i][2] = r22;
    }
    R6[0] = r00; R6[1] = r01; R6[2] = r02;
    R6[3] = r10; R6[4] = r11; R6[5] = r12;
    R6[6] = r20; R6[7] = r21; R6[8] = r22;
}

/* ik.kinematics.tool_point (eqs. 4-5). */
static void
tool_point(const KernelObject *K, const double o6[3], const double R[9], double dist, double out[3])
{
    double ux = K->tool_dir[0], uy = K->tool_dir[1], uz = K->tool_dir[2];
    double lx = K->tool_a + dist * ux, ly = dist * uy, lz = dist * uz;
    out[0] = o6[0] + R[0] * lx + R[1] * ly + R[2] * lz;
    out[1] = o6[1] + R[3] * lx + R[4] * ly + R[5] * lz;
    out[2] = o6[2] + R[6] * lx + R[7] * ly + R[8] * lz;
}

/* ik.kinematics.task_jacobian_rows (eq. 9): dp/dq_i = z_i x (p - o_i). */
static void
task_jacobian(const double tip[3], const double cpt[3], double org[NJ][3], double zax[NJ][3], double J[6][NJ])
{
    for (int i = 0; i < NJ; i++) {
        double zx = zax[i][0], zy = zax[i][1], zz = zax[i][2];
        double ox = org[i][0], oy = org[i][1], oz = org[i][2];
        double dx = tip[0] - ox, dy = tip[1] - oy, dz = tip[2] - oz;
        J[0][i] = zy * dz - zz * dy;
        J[1][i] = zz * dx - zx * dz;
        J[2][i] = zx * dy - zy * dx;
        dx = cpt[0] - ox; dy = cpt[1] - oy; dz = cpt[2] - oz;
        J[3][i] = zy * dz - zz * dy;
        J[4][i] = zz * dx - zx * dz;
        J[5][i] = zx * dy - zy * dx;
    }
}

/* x = (L L^T)^-1 b: L y = b, then L^T x = y (il: the inverses of L's diagonal). */
static void
chol_solve(double L[6][6], const double il[6], const double b[6], double x[6])
{
    double y[6];
    for (int i = 0; i < 6; i++) {
        double s = b[i];
        for (int m = 0; m < i; m++)
            s = s - L[i][m] * y[m];
        y[i] = s * il[i];
    }
    for (int i = 5; i >= 0; i--) {
        double s = y[i];
        for (int m = i + 1; m < 6; m++)
            s = s - L[m][i] * x[m];
        x[i] = s * il[i];
    }
}

/* ik.dls.dls_step: du = k Jc^T (Jc Jc^T + mu I)^-1 e, Jc = J diag(dd)
 * (eqs. 12-18), with the sums in the generated code's order.
 * With dev (ups - ups_rest, else NULL), the posture term of ik.dls.posture_step is added:
 * -k0 (I - Jc^T A^-1 Jc) dev, its largest component clamped to cap. */
static void
dls_step(double J[6][NJ], const double dd[NJ], const double e[6], double mu, double k, double du[NJ],
         const double *dev, double k0, double cap)
{
    double c[6][NJ], A[6][6], L[6][6], il[6], z[6];
    for (int r = 0; r < 6; r++)
        for (int cc = 0; cc < NJ; cc++)
            c[r][cc] = J[r][cc] * dd[cc];
    for (int r = 0; r < 6; r++)
        for (int cc = 0; cc <= r; cc++) {
            double s = c[r][0] * c[cc][0];
            for (int m = 1; m < NJ; m++)
                s = s + c[r][m] * c[cc][m];
            A[r][cc] = (r == cc) ? s + mu : s;
        }
    for (int i = 0; i < 6; i++)
        for (int j = 0; j <= i; j++) {
            double s = A[i][j];
            for (int m = 0; m < j; m++)
                s = s - L[i][m] * L[j][m];
            if (i == j) {
                L[i][i] = s > 0.0 ? sqrt(s) : 1e-150;
                il[i] = 1.0 / L[i][i];
            } else {
                L[i][j] = s * il[j];
            }
        }
    chol_solve(L, il, e, z);
    for (int i = 0; i < NJ; i++) {
        double s = c[0][i] * z[0];
        for (int r = 1; r < 6; r++)
            s = s + c[r][i] * z[r];
        du[i] = k * s;
    }
    if (dev == NULL)
        return;
    /* the posture term: w = Jc dev; A z2 = w (the same factor); n = -k0 (dev - Jc^T z2) */
    double w[6], z2[6], nd[NJ], big = 0.0;
    for (int r = 0; r < 6; r++) {
        double s = c[r][0] * dev[0];
        for (int m = 1; m < NJ; m++)
            s = s + c[r][m] * dev[m];
        w[r] = s;
    }
    chol_solve(L, il, w, z2);
    for (int i = 0; i < NJ; i++) {
        double s = c[0][i] * z2[0];
        for (int r = 1; r < 6; r++)
            s = s + c[r][i] * z2[r];
        nd[i] = -k0 * (dev[i] - s);
        double a = fabs(nd[i]);
        if (a > big)
            big = a;
    }
    double scale = big > cap ? cap / big : 1.0;
    for (int i = 0; i < NJ; i++)
        du[i] = du[i] + nd[i] * scale;
}

/* ------------------------------------------------------------------ run() */

static PyObject *
Kernel_run(KernelObject *K, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 14) {
        PyErr_Format(PyExc_TypeError, "run() takes 14 arguments (tip_d, c_d, dc, tool_length, ups, q, k, mu, tol_m, emax, n_max, ups_rest, k0, cap), got %zd", nargs);
        return NULL;
    }
    double tip_d[3], c_d[3], dc, Lt, ups[NJ], q[NJ], k, mu, tol, emax;
    long long n_max;
    if (read_doubles(args[0], tip_d, 3, "tip_d") || read_doubles(args[1], c_d, 3, "c_d") || read_double(args[2], &dc) ||
        read_double(args[3], &Lt) || read_doubles(args[4], ups, NJ, "ups"))
        return NULL;
    if (args[5] == Py_None) {
        for (int i = 0; i < NJ; i++)
            q[i] = K->hr[i] * atan(ups[i]) + K->mid[i];
    } else if (read_doubles(args[5], q, NJ, "q")) {
        return NULL;
    }
    if (read_double(args[6], &k) || read_double(args[7], &mu) || read_double(args[8], &tol) || read_double(args[9], &emax))
        return NULL;
    n_max = PyLong_AsLongLong(args[10]);
    if (n_max == -1 && PyErr_Occurred())
        return NULL;
    double ups_rest[NJ], k0 = 0.0, cap = 0.0, dev[NJ];
    int posture = args[11] != Py_None;
    if (posture && (read_doubles(args[11], ups_rest, NJ, "ups_rest") || read_double(args[12], &k0) || read_double(args[13], &cap)))
        return NULL;

    const double tol2 = tol * tol, UPS_MAX = K->ups_max;
    double org[NJ][3], zax[NJ][3], R6[9], tip[3], cpt[3], e[6], J[6][NJ], dd[NJ], du[NJ];
    double best_score = 0.0, best_q[NJ], best_tip[3], best_o6[3], best_ups[NJ];
    int have_best = 0, converged = 0;
    long long it = 0;
    for (;;) {
        chain(K, q, org, zax, R6);
        tool_point(K, org[5], R6, Lt, tip);
        tool_point(K, org[5], R6, dc, cpt);
        e[0] = tip_d[0] - tip[0]; e[1] = tip_d[1] - tip[1]; e[2] = tip_d[2] - tip[2];
        e[3] = c_d[0] - cpt[0]; e[4] = c_d[1] - cpt[1]; e[5] = c_d[2] - cpt[2];
        double et2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2];
        double ec2 = e[3] * e[3] + e[4] * e[4] + e[5] * e[5];
        double score = et2 + ec2;
        if (!have_best || score < best_score) {
            have_best = 1;
            best_score = score;
            memcpy(best_q, q, sizeof best_q);
            memcpy(best_tip, tip, sizeof best_tip);
            memcpy(best_o6, org[5], sizeof best_o6);
            memcpy(best_ups, ups, sizeof best_ups);
        }
        if (et2 < tol2 && ec2 < tol2) {
            converged = 1;
            break;
        }
        if (it >= n_max)
            break;
        it += 1;
        double en = sqrt(score);
        if (en > emax) { /* task-error clamp */
            double s = emax / en;
            for (int i = 0; i < 6; i++)
                e[i] = e[i] * s;
        }
        task_jacobian(tip, cpt, org, zax, J);
        for (int i = 0; i < NJ; i++)
            dd[i] = K->hr[i] / (1.0 + ups[i] * ups[i]); /* eq. 14 */
        int pull = posture && it == 1; /* the posture term: once a solve (a tick's share, however many iterations) */
        if (pull)
            for (int i = 0; i < NJ; i++)
                dev[i] = ups[i] - ups_rest[i];
        dls_step(J, dd, e, mu, k, du, pull ? dev : NULL, k0, cap); /* eqs. 12-18 (+ posture) */
        for (int i = 0; i < NJ; i++) {
            double u = ups[i] + du[i];
            if (u > UPS_MAX)
                u = UPS_MAX;
            else if (u < -UPS_MAX)
                u = -UPS_MAX;
            else if (u != u) /* NaN guard: keep the previous iterate */
                u = ups[i];
            ups[i] = u;
        }
        for (int i = 0; i < NJ; i++)
            q[i] = K->hr[i] * atan(ups[i]) + K->mid[i]; /* eq. 11 */
    }

    /* errors of the best iterate: |tip - tip_d| and ik.rcm.point_to_segment_distance(c_d, flange, tip) */
    double tdx = best_tip[0] - tip_d[0], tdy = best_tip[1] - tip_d[1], tdz = best_tip[2] - tip_d[2];
    double tip_err = sqrt(tdx * tdx + tdy * tdy + tdz * tdz);
    double abx = best_tip[0] - best_o6[0], aby = best_tip[1] - best_o6[1], abz = best_tip[2] - best_o6[2];
    double apx = c_d[0] - best_o6[0], apy = c_d[1] - best_o6[1], apz = c_d[2] - best_o6[2];
    double den = abx * abx + aby * aby + abz * abz;
    double t = 0.0;
    if (!(den <= 0.0)) {
        t = (apx * abx + apy * aby + apz * abz) / den;
        t = t < 1.0 ? t : 1.0; /* Python's min(1.0, t) */
        t = t > 0.0 ? t : 0.0; /* max(0.0, .) */
    }
    double dx = apx - t * abx, dy = apy - t * aby, dz = apz - t * abz;
    double rcm_err = sqrt(dx * dx + dy * dy + dz * dz);

    PyObject *qb = PyBytes_FromStringAndSize((const char *)best_q, sizeof best_q);
    PyObject *ut = PyTuple_New(NJ);
    if (qb == NULL || ut == NULL) {
        Py_XDECREF(qb);
        Py_XDECREF(ut);
        return NULL;
    }
    for (int i = 0; i < NJ; i++) {
        PyObject *f = PyFloat_FromDouble(best_ups[i]);
        if (f == NULL) {
            Py_DECREF(qb);
            Py_DECREF(ut);
            return NULL;
        }
        PyTuple_SET_ITEM(ut, i, f);
    }
    return Py_BuildValue("(NNOLdd)", qb, ut, converged ? Py_True : Py_False, it, tip_err, rcm_err);
}

static PyMethodDef Kernel_methods[] = {
    {"run", (PyCFunction)(void (*)(void))Kernel_run, METH_FASTCALL,
     "run(tip_d, c_d, dc, tool_length, ups, q, k, mu, tol_m, emax, n_max, ups_rest, k0, cap) -> "
     "(q_bytes, ups, converged, iterations, tip_error, rcm_error): the loop of RcmSolver._run (eqs. 10-18)."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject KernelType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "ik._ckernel.Kernel",
    .tp_doc = PyDoc_STR("Kernel(alpha, a, d, offset, tool_dir, tool_a, half_range, mid, ups_max): the RCM IK loop for one robot and limit set."),
    .tp_basicsize = sizeof(KernelObject),
    .tp_itemsize = 0,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Kernel_init,
    .tp_methods = Kernel_methods,
};

static struct PyModuleDef ckernel_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "ik._ckernel",
    .m_doc = PyDoc_STR("Compiled iteration loop of ik.rcm.RcmSolver (paper eqs. 10-18)."),
    .m_size = -1,
};

PyMODINIT_FUNC
PyInit__ckernel(void)
{
    if (PyType_Ready(&KernelType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&ckernel_module);
    if (m == NULL)
        return NULL;
    Py_INCREF(&KernelType);
    if (PyModule_AddObject(m, "Kernel", (PyObject *)&KernelType) < 0) {
        Py_DECREF(&KernelType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
