/*
 * drivers.meca500._sendguard: check a velocity command's approval deadline
 * and write its bytes to the robot's socket in one C call, holding the GIL.
 *
 * Why C: in Python, between MotionSendGuard.admit's clock read and the
 * send() system call of socket.sendall there are dozens of bytecodes, at
 * any of which the interpreter may hand the GIL to another thread, and on a
 * loaded machine the thread may be descheduled there for milliseconds. A
 * SIGSTOP that lands in that gap writes the command when the process runs
 * again, however old its approval is by then (the fault matrix's
 * "SIGSTOP meca500 driver" moved the arm before the operator's re-arm that
 * way, once in about ten CI runs). Here nothing runs between the clock read
 * and the system call but this function: the gap is tens of nanoseconds.
 *
 * send_before(fd, data, deadline_ns) -> int
 *   deadline_ns is on CLOCK_MONOTONIC (Python's time.monotonic_ns()).
 *   Returns the number of bytes the kernel took (all of them, or fewer on a
 *   full socket buffer: the caller then sends the rest, since a command that
 *   has begun must be finished to keep the stream in step), or
 *   EXPIRED (-1): the deadline had passed; nothing was written, or
 *   WOULD_BLOCK (-2): the socket buffer is full; nothing was written, and
 *   the caller waits for the socket and asks again (the deadline is then
 *   checked again). Other errors raise OSError.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <errno.h>
#include <stdint.h>
#include <sys/socket.h>
#include <time.h>

#ifndef MSG_NOSIGNAL
#define MSG_NOSIGNAL 0
#endif

static PyObject *
send_before(PyObject *self, PyObject *args)
{
    (void)self;
    int fd;
    Py_buffer data;
    long long deadline_ns;
    if (!PyArg_ParseTuple(args, "iy*L", &fd, &data, &deadline_ns))
        return NULL;
    struct timespec ts;
    if (clock_gettime(CLOCK_MONOTONIC, &ts) != 0) {
        PyBuffer_Release(&data);
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    long long now_ns = (long long)ts.tv_sec * 1000000000LL + (long long)ts.tv_nsec;
    if (now_ns > deadline_ns) {
        PyBuffer_Release(&data);
        return PyLong_FromLong(-1);
    }
    ssize_t n;
    do {
        n = send(fd, data.buf, (size_t)data.len, MSG_DONTWAIT | MSG_NOSIGNAL);
    } while (n < 0 && errno == EINTR);
    PyBuffer_Release(&data);
    if (n < 0) {
        if (errno == EAGAIN || errno == EWOULDBLOCK)
            return PyLong_FromLong(-2);
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    return PyLong_FromSsize_t(n);
}

static PyMethodDef sendguard_methods[] = {
    {"send_before", send_before, METH_VARARGS,
     PyDoc_STR("send_before(fd, data, deadline_ns) -> bytes written, -1 (deadline passed, nothing written) or "
               "-2 (would block, nothing written); the deadline is checked and the bytes written in one call.")},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef sendguard_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "drivers.meca500._sendguard",
    .m_doc = PyDoc_STR("The deadline check and the write of a velocity command in one call (see send_guard.py)."),
    .m_size = -1,
    .m_methods = sendguard_methods,
};

PyMODINIT_FUNC
PyInit__sendguard(void)
{
    PyObject *m = PyModule_Create(&sendguard_module);
    if (m == NULL)
        return NULL;
    if (PyModule_AddIntConstant(m, "EXPIRED", -1) < 0 || PyModule_AddIntConstant(m, "WOULD_BLOCK", -2) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
