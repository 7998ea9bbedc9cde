/*
 * Compiled per-cycle summary of a signal group (gatewayd/state.py): each signal's age and
 * freshness, whether all are fresh, the newest source time and the valid_mask, in one call
 * instead of six numpy calls on a seven-element vector (each a few µs of numpy overhead).
 *
 * SignalGroup.summary_reference is the reference (the same rule, SPEC §5: age = now − stamp,
 * fresh = age ≤ max_age and driver-ok); tests/unit/test_state.py compares the two. summary()
 * returns None where an array is not the expected float64 / bool vector, and the group then
 * runs the reference.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#include "_vector.h"

/* summary(now, stamp, max_age, ok, age_out, fresh_out) -> (all fresh, newest, mask) | None */
static PyObject *
summary(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "summary() takes 6 arguments");
        return NULL;
    }
    double now = PyFloat_AsDouble(args[0]);
    if (now == -1.0 && PyErr_Occurred())
        return NULL;
    Py_buffer v[5];
    int held[5] = {0, 0, 0, 0, 0};
    static const char *fmt[5] = {"d", "d", "?", "d", "?"};
    static const Py_ssize_t size[5] = {8, 8, 1, 8, 1};
    int ok = held[0] = get_vector(args[1], &v[0], -1, "d", 8, 0);
    Py_ssize_t n = ok ? v[0].shape[0] : 0;
    for (int k = 1; ok && k < 5; k++)                    /* (age and fresh are written) */
        ok = held[k] = get_vector(args[1 + k], &v[k], n, fmt[k], size[k], k >= 3);
    PyObject *result = Py_None;
    Py_INCREF(result);
    if (ok) {
        const double *stamp = v[0].buf, *max_age = v[1].buf;
        const char *drv_ok = v[2].buf;
        double *age = v[3].buf;
        char *fresh = v[4].buf;
        int all = 1, any_nan = 0;
        double newest = -INFINITY;
        unsigned long long mask = 0;
        for (Py_ssize_t i = 0; i < n; i++) {
            age[i] = now - stamp[i];
            int f = age[i] <= max_age[i] && drv_ok[i];
            fresh[i] = (char)f;
            all &= f;
            if (isnan(stamp[i]))
                any_nan = 1;
            else if (stamp[i] > newest)
                newest = stamp[i];
            if (f && i < 64)
                mask |= 1ULL << i;
        }
        if (n == 0 || any_nan)
            newest = NAN;                        /* (numpy's max: NaN propagates; empty: nan) */
        Py_DECREF(result);
        result = Py_BuildValue("(OdK)", all ? Py_True : Py_False, newest, mask);
    }
    for (int k = 0; k < 5; k++)
        if (held[k])
            PyBuffer_Release(&v[k]);
    return result;
}

static PyMethodDef methods[] = {
    {"summary", (PyCFunction)(void (*)(void))summary, METH_FASTCALL,
     "summary(now, stamp, max_age, ok, age_out, fresh_out) -> (all fresh, newest, mask) | None"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_state",
    "Compiled per-cycle summary of a signal group (reference: SignalGroup.summary_reference).",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__state(void)
{
    return PyModule_Create(&module);
}
