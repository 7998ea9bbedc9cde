/*
 * Shared by the small compiled kernels (gatewayd/_state.c, drivers/cia402/_update.c): a
 * contiguous vector argument taken through the buffer protocol, or refused so that the caller
 * runs its Python reference.
 */
#ifndef GATEWAYD_VECTOR_H
#define GATEWAYD_VECTOR_H

#include <Python.h>
#include <string.h>

/* Acquire obj as a C-contiguous vector of n items (n < 0: any length) of the struct format fmt
   ("d" float64, "?" bool) and itemsize, writable if asked. 1: acquired (the caller releases
   it); 0: not such a vector, nothing held, no error set. */
static int
get_vector(PyObject *obj, Py_buffer *v, Py_ssize_t n, const char *fmt, Py_ssize_t itemsize,
           int writable)
{
    if (!PyObject_CheckBuffer(obj))
        return 0;
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, v, flags) < 0) {
        PyErr_Clear();
        return 0;
    }
    const char *f = v->format ? v->format : "B";
    if (f[0] == '@' || f[0] == '=' || f[0] == '<')
        f++;
    if (strcmp(f, fmt) != 0 || v->itemsize != itemsize || v->ndim != 1 || (n >= 0 && v->shape[0] != n)) {
        PyBuffer_Release(v);
        return 0;
    }
    return 1;
}

#endif
