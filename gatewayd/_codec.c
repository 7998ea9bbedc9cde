/*
 * Compiled binary encoders of gatewayd/codec.py: gatewayd.wrench.v1, gatewayd.contact.v1 and
 * gatewayd.joints.v1 packed straight from the float64 arrays the cycle holds, one call per
 * sample instead of tolist(), index gathering and struct.pack of 30–60 Python floats.
 *
 * codec.py is the home of the formats and the reference: each function here returns None for
 * any input that is not exactly the common case (float64 arrays of the expected shapes, a
 * finite time), and the codec then runs its Python code, which also raises the documented
 * errors. tests/unit/test_codec_kernel.py checks the bytes against the Python encoders.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

typedef struct {
    Py_buffer view;
    int held;
} Buf;

/* A float64 array of exactly `rows` (cols < 0) or rows × cols elements; 0: not that. */
static int
get(PyObject *obj, Buf *b, Py_ssize_t rows, Py_ssize_t cols)
{
    b->held = 0;
    if (obj == Py_None || !PyObject_CheckBuffer(obj))
        return 0;
    if (PyObject_GetBuffer(obj, &b->view, PyBUF_STRIDES | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        return 0;
    }
    b->held = 1;
    Py_buffer *v = &b->view;
    const char *f = v->format ? v->format : "B";
    if (f[0] == '@' || f[0] == '=' || f[0] == '<')
        f++;
    int ok = strcmp(f, "d") == 0 && v->itemsize == 8 && v->ndim == (cols < 0 ? 1 : 2)
             && v->shape[0] == rows && (cols < 0 || v->shape[1] == cols);
    for (int d = 0; ok && d < v->ndim; d++)
        ok = v->strides[d] % 8 == 0;
    if (!ok) {
        PyBuffer_Release(v);
        b->held = 0;
    }
    return ok;
}

static void
release(Buf *b)
{
    if (b->held) {
        PyBuffer_Release(&b->view);
        b->held = 0;
    }
}

static inline double
at(const Buf *b, Py_ssize_t i, Py_ssize_t j)
{
    const char *p = (const char *)b->view.buf + i * b->view.strides[0]
                    + (b->view.ndim == 2 ? j * b->view.strides[1] : 0);
    double x;
    memcpy(&x, p, 8);
    return x;
}

/* codec._t_ns: floor(t)·10⁹ + round((t − floor(t))·10⁹), round half to even; 0: not finite */
static int
t_ns(double t, int64_t *out)
{
    if (!isfinite(t) || fabs(t) > 9.2e9)
        return 0;
    double s = floor(t);
    *out = (int64_t)s * 1000000000LL + (int64_t)nearbyint((t - s) * 1e9);
    return 1;
}

static inline unsigned char *
put_u8(unsigned char *o, unsigned v) { *o = (unsigned char)v; return o + 1; }

static inline unsigned char *
put_le(unsigned char *o, uint64_t v, int n)
{
    for (int k = 0; k < n; k++)
        o[k] = (unsigned char)(v >> (8 * k));
    return o + n;
}

static inline unsigned char *
put_d(unsigned char *o, double x)
{
    uint64_t u;
    memcpy(&u, &x, 8);
    return put_le(o, u, 8);
}

/* header <BBHIq: version 1, flags, reserved 0, seq & 0xFFFFFFFF, t in ns */
static unsigned char *
header(unsigned char *o, unsigned flags, unsigned mid16, PyObject *seq, int64_t tns, int *ok)
{
    unsigned long long s = PyLong_AsUnsignedLongLongMask(seq);
    if (s == (unsigned long long)-1 && PyErr_Occurred()) {
        PyErr_Clear();
        *ok = 0;
        return o;
    }
    o = put_u8(o, 1);
    o = put_u8(o, flags);
    o = put_le(o, mid16, 2);
    o = put_le(o, s & 0xFFFFFFFFULL, 4);
    return put_le(o, (uint64_t)tns, 8);
}

/* The scalars of a call: flags = args[0], t = args[it] → ns, the floats args[idx[k]] → out[k];
   0 when one is not a plain number or t is not a finite time (the reference decides). */
static int
scalars(PyObject *const *args, Py_ssize_t it, const int *idx, int n, long *flags, int64_t *tns,
        double *out)
{
    *flags = PyLong_AsLong(args[0]);
    double t = PyFloat_AsDouble(args[it]);
    for (int k = 0; k < n; k++)
        out[k] = PyFloat_AsDouble(args[idx[k]]);
    if (PyErr_Occurred()) {
        PyErr_Clear();
        return 0;
    }
    return t_ns(t, tns);
}

/* wrench_v1(flags, seq, t, force, torque | None, cov, p_contact) -> bytes | None */
static PyObject *
wrench_v1(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    static const int idx[] = {6};
    long flags;
    int64_t tns;
    double pc;
    if (nargs != 7 || !scalars(args, 2, idx, 1, &flags, &tns, &pc))
        Py_RETURN_NONE;
    int has_t = args[4] != Py_None;
    Py_ssize_t n = has_t ? 6 : 3;
    Buf f, tq, cv;
    tq.held = 0;
    if (!get(args[3], &f, 3, -1))
        Py_RETURN_NONE;
    if ((has_t && !get(args[4], &tq, 3, -1)) || !get(args[5], &cv, n, n)) {
        release(&f);
        release(&tq);
        Py_RETURN_NONE;
    }
    unsigned char buf[240], *o = buf;
    int ok = 1;
    o = header(o, (unsigned)flags, 0, args[1], tns, &ok);
    if (ok) {
        for (int k = 0; k < 3; k++)
            o = put_d(o, at(&f, k, 0));
        for (int k = 0; k < 3; k++)
            o = put_d(o, has_t ? at(&tq, k, 0) : Py_NAN);
        for (Py_ssize_t i = 0; i < 6; i++)            /* upper triangle of the 6×6, row by row */
            for (Py_ssize_t j = i; j < 6; j++)
                o = put_d(o, (i < n && j < n) ? at(&cv, i, j) : 0.0);
        o = put_d(o, pc);
    }
    release(&f);
    release(&tq);
    release(&cv);
    if (!ok)
        Py_RETURN_NONE;
    return PyBytes_FromStringAndSize((const char *)buf, (Py_ssize_t)(o - buf));
}

/* contact_v1(flags, seq, t, p_contact, threshold, direction | None) -> bytes | None */
static PyObject *
contact_v1(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    static const int idx[] = {3, 4};
    long flags;
    int64_t tns;
    double v[2];
    if (nargs != 6 || !scalars(args, 2, idx, 2, &flags, &tns, v))
        Py_RETURN_NONE;
    double p = v[0], th = v[1];
    Buf d;
    d.held = 0;
    int has_d = args[5] != Py_None;
    if (has_d && !get(args[5], &d, 3, -1))
        Py_RETURN_NONE;
    unsigned char buf[56], *o = buf;
    int ok = 1;
    o = header(o, (unsigned)flags, 0, args[1], tns, &ok);
    if (ok) {
        o = put_d(o, p);
        o = put_d(o, th);
        for (int k = 0; k < 3; k++)
            o = put_d(o, has_d ? at(&d, k, 0) : Py_NAN);
    }
    release(&d);
    if (!ok)
        Py_RETURN_NONE;
    return PyBytes_FromStringAndSize((const char *)buf, (Py_ssize_t)(o - buf));
}

/* joints_v1(flags, n, seq, t, mask, q, dq, tau | None, current | None) -> bytes | None */
static PyObject *
joints_v1(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    long flags;
    int64_t tns;
    if (nargs != 9 || !scalars(args, 3, NULL, 0, &flags, &tns, NULL))
        Py_RETURN_NONE;
    Py_ssize_t n = PyLong_AsSsize_t(args[1]);
    unsigned long long mask = PyLong_AsUnsignedLongLong(args[4]);
    if (PyErr_Occurred()) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    if (n < 1 || n > 64)
        Py_RETURN_NONE;
    Buf a[4];
    for (int k = 0; k < 4; k++)
        a[k].held = 0;
    int ok = 1;
    for (int k = 0; k < 4 && ok; k++)
        if (k < 2 || args[5 + k] != Py_None)
            ok = get(args[5 + k], &a[k], n, -1);
    PyObject *res = NULL;
    if (ok) {
        Py_ssize_t size = 24 + 32 * n;
        res = PyBytes_FromStringAndSize(NULL, size);
        if (res != NULL) {
            unsigned char *o = (unsigned char *)PyBytes_AS_STRING(res);
            o = header(o, (unsigned)flags, (unsigned)n, args[2], tns, &ok);
            o = put_le(o, mask, 8);
            for (int k = 0; k < 4; k++)
                for (Py_ssize_t i = 0; i < n; i++)
                    o = put_d(o, a[k].held ? at(&a[k], i, 0) : Py_NAN);
            if (!ok)
                Py_CLEAR(res);
        }
    }
    for (int k = 0; k < 4; k++)
        release(&a[k]);
    if (res == NULL) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    return res;
}

static PyMethodDef methods[] = {
    {"wrench_v1", (PyCFunction)(void (*)(void))wrench_v1, METH_FASTCALL,
     "wrench_v1(flags, seq, t, force, torque, cov, p_contact) -> bytes, or None for the reference"},
    {"contact_v1", (PyCFunction)(void (*)(void))contact_v1, METH_FASTCALL,
     "contact_v1(flags, seq, t, p_contact, threshold, direction) -> bytes, or None for the reference"},
    {"joints_v1", (PyCFunction)(void (*)(void))joints_v1, METH_FASTCALL,
     "joints_v1(flags, n, seq, t, mask, q, dq, tau, current) -> bytes, or None for the reference"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_codec",
    "Compiled binary encoders of gatewayd.codec (the Python encoders are the reference).",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__codec(void)
{
    return PyModule_Create(&module);
}
