/*
 * Compiled cycle update of the CiA 402 driver (drivers/cia402/driver.py): the raw TPDO
 * registers of all drives to SI joint values, the velocity from position differences over SYNC
 * periods, the plausibility check of each position step and the heartbeat supervision, in one
 * call per cycle instead of a few dozen numpy calls and Python loops over seven joints.
 *
 * Cia402Driver.update_reference is the reference: the same steps on the same lists and arrays,
 * in the same order of floating-point operations, so the results are equal bit for bit
 * (tests/unit/test_cia402_kernel.py). This code holds no state of its own: the registers, the
 * previous samples and the heartbeat flags stay in the driver's lists and node objects, so the
 * two paths can take turns. update() returns None where an array is not the expected float64 /
 * bool vector, and the driver then runs the reference.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#include "_vector.h"

#define MAX_JOINTS 63

typedef struct {
    Py_buffer view;
    int held;
} Buf;

/* a vector argument (gatewayd/_vector.h), writable: every array the update touches is */
static int
get(PyObject *obj, Buf *b, Py_ssize_t n, const char *fmt, Py_ssize_t itemsize)
{
    return b->held = get_vector(obj, &b->view, n, fmt, itemsize, 1);
}

static void
release(Buf *b, int n)
{
    for (int k = 0; k < n; k++)
        if (b[k].held)
            PyBuffer_Release(&b[k].view);
}

static inline double *D(Buf *b) { return (double *)b->view.buf; }
static inline const char *B(Buf *b) { return (const char *)b->view.buf; }

/* list[i] = float(x) (a new reference is stored) */
static int
set_float(PyObject *list, Py_ssize_t i, double x)
{
    PyObject *v = PyFloat_FromDouble(x);
    if (v == NULL)
        return -1;
    PyList_SetItem(list, i, v);         /* steals v, releases the old item */
    return 0;
}

static PyObject *s_statusword, *s_hb_state, *s_hb_t, *s_hb_was_ok, *s_hb_lost;

/* Node heartbeat alive (Cia402Driver._hb_alive) and the loss count (_hb_ok); -1: error */
static int
hb_ok(PyObject *nd, double now, PyObject *timeout, long operational)
{
    int alive = 1;
    if (timeout != Py_None) {
        PyObject *st = PyObject_GetAttr(nd, s_hb_state);
        if (st == NULL)
            return -1;
        alive = 0;
        if (st != Py_None) {
            long s = PyLong_AsLong(st);
            if (s == -1 && PyErr_Occurred()) {
                Py_DECREF(st);
                return -1;
            }
            if (s == operational) {
                PyObject *ht = PyObject_GetAttr(nd, s_hb_t);
                if (ht == NULL) {
                    Py_DECREF(st);
                    return -1;
                }
                double t = PyFloat_AsDouble(ht);
                Py_DECREF(ht);
                double to = PyFloat_AsDouble(timeout);
                if (PyErr_Occurred()) {
                    Py_DECREF(st);
                    return -1;
                }
                alive = now - t <= to;
            }
        }
        Py_DECREF(st);
    }
    PyObject *was = PyObject_GetAttr(nd, s_hb_was_ok);
    if (was == NULL)
        return -1;
    int was_ok = PyObject_IsTrue(was);
    Py_DECREF(was);
    if (was_ok < 0)
        return -1;
    if (was_ok && !alive) {
        PyObject *lost = PyObject_GetAttr(nd, s_hb_lost);
        if (lost == NULL)
            return -1;
        long n = PyLong_AsLong(lost);
        Py_DECREF(lost);
        if (n == -1 && PyErr_Occurred())
            return -1;
        PyObject *nv = PyLong_FromLong(n + 1);
        if (nv == NULL || PyObject_SetAttr(nd, s_hb_lost, nv) < 0) {
            Py_XDECREF(nv);
            return -1;
        }
        Py_DECREF(nv);
    }
    if (PyObject_SetAttr(nd, s_hb_was_ok, alive ? Py_True : Py_False) < 0)
        return -1;
    return alive;
}

static inline long
item_long(PyObject *seq, Py_ssize_t i)
{
    return PyLong_AsLong(PyTuple_GET_ITEM(seq, i));
}

/*
 * update(static, raw, slot_t, slot_sync, now, q, dq, tau, cur, blk_stamp, stamp, blk_ok)
 *   -> int (bit j: joint j's position step was implausible this cycle) | None
 *
 * static: the driver's update plan, see Cia402Driver._c_static (a tuple, built once).
 */
static PyObject *
update(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 12) {
        PyErr_SetString(PyExc_TypeError, "update() takes 12 arguments");
        return NULL;
    }
    PyObject *st = args[0], *raw = args[1], *slot_t = args[2], *slot_sync = args[3];
    if (!PyTuple_Check(st) || PyTuple_GET_SIZE(st) != 30 || !PyList_Check(raw)
        || !PyList_Check(slot_t) || !PyList_Check(slot_sync))
        Py_RETURN_NONE;
    double now = PyFloat_AsDouble(args[4]);
    if (now == -1.0 && PyErr_Occurred())
        return NULL;
    PyObject *plan = PyTuple_GET_ITEM(st, 0), *sw_field = PyTuple_GET_ITEM(st, 1),
             *slot_node = PyTuple_GET_ITEM(st, 2), *nodes = PyTuple_GET_ITEM(st, 3),
             *node_slots = PyTuple_GET_ITEM(st, 4), *first_slot = PyTuple_GET_ITEM(st, 5),
             *regs = PyTuple_GET_ITEM(st, 7), *v_max = PyTuple_GET_ITEM(st, 19),
             *tol = PyTuple_GET_ITEM(st, 20), *dl = PyTuple_GET_ITEM(st, 21),
             *t_prev = PyTuple_GET_ITEM(st, 22), *q_prev = PyTuple_GET_ITEM(st, 23),
             *s_prev = PyTuple_GET_ITEM(st, 24), *bad = PyTuple_GET_ITEM(st, 25),
             *timeout = PyTuple_GET_ITEM(st, 27);
    int one_slot = PyObject_IsTrue(PyTuple_GET_ITEM(st, 6));
    int no_vel = PyObject_IsTrue(PyTuple_GET_ITEM(st, 17));
    int all_cur = PyObject_IsTrue(PyTuple_GET_ITEM(st, 18));
    double T = PyFloat_AsDouble(PyTuple_GET_ITEM(st, 26));
    double margin = PyFloat_AsDouble(PyTuple_GET_ITEM(st, 28));
    long operational = PyLong_AsLong(PyTuple_GET_ITEM(st, 29));
    if (PyErr_Occurred())
        return NULL;
    Py_ssize_t ns = PyList_GET_SIZE(raw), n = PyList_GET_SIZE(nodes);
    Py_ssize_t nr = PyList_GET_SIZE(regs);
    if (n > MAX_JOINTS || nr != 4 * n || PyTuple_GET_SIZE(plan) != ns || PyList_GET_SIZE(slot_t) != ns
        || PyList_GET_SIZE(slot_sync) != ns || PyTuple_GET_SIZE(first_slot) != n)
        Py_RETURN_NONE;

    /* the arrays: [0] R (4n), [1..6] k_pos k_vel k_cur k_tq k_i2t offset, [7, 8] has_vel has_cur,
       [9..15] q dq tau cur blk_stamp stamp, [16] blk_ok */
    Buf b[17];
    memset(b, 0, sizeof b);
    int ok = get(PyTuple_GET_ITEM(st, 8), &b[0], 4 * n, "d", 8);
    for (int k = 0; ok && k < 6; k++)
        ok = get(PyTuple_GET_ITEM(st, 9 + k), &b[1 + k], n, "d", 8);
    ok = ok && get(PyTuple_GET_ITEM(st, 15), &b[7], n, "?", 1)
         && get(PyTuple_GET_ITEM(st, 16), &b[8], n, "?", 1);
    for (int k = 0; ok && k < 6; k++)
        ok = get(args[5 + k], &b[9 + k], n, "d", 8);
    ok = ok && get(args[11], &b[16], n, "?", 1);
    if (!ok) {
        release(b, 17);
        Py_RETURN_NONE;
    }
    double *R = D(&b[0]), *k_pos = D(&b[1]), *k_vel = D(&b[2]), *k_cur = D(&b[3]),
           *k_tq = D(&b[4]), *k_i2t = D(&b[5]), *offset = D(&b[6]);
    const char *has_vel = B(&b[7]), *has_cur = B(&b[8]);
    double *q = D(&b[9]), *dq = D(&b[10]), *tau = D(&b[11]), *cur = D(&b[12]),
           *blk_stamp = D(&b[13]), *stamp_out = D(&b[14]);
    char *blk_ok = (char *)b[16].view.buf;
    double stamp[MAX_JOINTS], d[MAX_JOINTS];
    unsigned long long implausible = 0;
    PyObject *result = NULL;

    /* the frames' values into the register list [pos…, vel…, cur…, tq…]; statuswords */
    for (Py_ssize_t s = 0; s < ns; s++) {
        PyObject *vals = PyList_GET_ITEM(raw, s);
        if (vals == Py_None)
            continue;
        if (!PyTuple_Check(vals))
            goto fail_type;
        PyObject *p = PyTuple_GET_ITEM(plan, s);
        Py_ssize_t np_ = PyTuple_GET_SIZE(p), nv = PyTuple_GET_SIZE(vals);
        for (Py_ssize_t i = 0; i + 1 < np_; i += 2) {
            long k = item_long(p, i), r = item_long(p, i + 1);
            if (k < 0 || k >= nv || r < 0 || r >= nr)
                goto fail_type;
            PyObject *v = PyTuple_GET_ITEM(vals, k);
            Py_INCREF(v);
            PyList_SetItem(regs, r, v);
        }
        long sw = item_long(sw_field, s);
        if (sw >= 0) {
            if (sw >= nv)
                goto fail_type;
            PyObject *nd = PyList_GET_ITEM(nodes, item_long(slot_node, s));
            if (PyObject_SetAttr(nd, s_statusword, PyTuple_GET_ITEM(vals, sw)) < 0)
                goto done;
        }
    }
    for (Py_ssize_t i = 0; i < nr; i++) {
        R[i] = PyFloat_AsDouble(PyList_GET_ITEM(regs, i));
        if (R[i] == -1.0 && PyErr_Occurred())
            goto done;
    }
    const double *pos_raw = R, *vel_raw = R + n, *cur_raw = R + 2 * n, *tq_raw = R + 3 * n;

    /* each joint's sample time: its cycle slot's receive time (the oldest of several) */
    for (Py_ssize_t j = 0; j < n; j++) {
        if (one_slot) {
            stamp[j] = PyFloat_AsDouble(PyList_GET_ITEM(slot_t, item_long(first_slot, j)));
        } else {
            PyObject *sl = PyTuple_GET_ITEM(node_slots, j);
            double m = INFINITY;
            for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(sl); i++) {
                double x = PyFloat_AsDouble(PyList_GET_ITEM(slot_t, item_long(sl, i)));
                if (i == 0 || x < m)
                    m = x;
            }
            stamp[j] = m;
        }
    }
    if (PyErr_Occurred())
        goto done;
    for (Py_ssize_t j = 0; j < n; j++)
        q[j] = pos_raw[j] * k_pos[j] + offset[j];

    /* velocity: the position difference over SYNC periods (frame times without SYNC), and the
       plausibility of the step against the joint's velocity limit */
    for (Py_ssize_t j = 0; j < n; j++) {
        double t = stamp[j], tp = PyFloat_AsDouble(PyList_GET_ITEM(t_prev, j));
        d[j] = PyFloat_AsDouble(PyList_GET_ITEM(dl, j));
        if (PyErr_Occurred())
            goto done;
        if (!(t > tp))
            continue;
        PyList_SetItem(bad, j, Py_NewRef(Py_False));
        long sl = item_long(first_slot, j);
        long sync_now = PyLong_AsLong(PyList_GET_ITEM(slot_sync, sl));
        if (tp > -INFINITY) {
            long n_sync = sync_now - PyLong_AsLong(PyList_GET_ITEM(s_prev, j));
            double dt = n_sync > 0 ? (double)n_sync * T : t - tp;
            if (dt > 0) {
                double step = q[j] - PyFloat_AsDouble(PyList_GET_ITEM(q_prev, j));
                double vm = PyFloat_AsDouble(PyList_GET_ITEM(v_max, j));
                double tl = PyFloat_AsDouble(PyList_GET_ITEM(tol, j));
                d[j] = step / dt;
                if (set_float(dl, j, d[j]) < 0)
                    goto done;
                if (fabs(step) > margin * vm * dt + tl) {
                    PyList_SetItem(bad, j, Py_NewRef(Py_True));   /* faster than the joint can move */
                    implausible |= 1ULL << j;
                }
            }
        } else {
            d[j] = 0.0;
            if (set_float(dl, j, 0.0) < 0)
                goto done;
        }
        PyObject *sv = PyLong_FromLong(sync_now);
        if (sv == NULL || set_float(t_prev, j, t) < 0 || set_float(q_prev, j, q[j]) < 0) {
            Py_XDECREF(sv);
            goto done;
        }
        PyList_SetItem(s_prev, j, sv);
        if (PyErr_Occurred())
            goto done;
    }
    for (Py_ssize_t j = 0; j < n; j++)
        dq[j] = (no_vel || !has_vel[j]) ? d[j] : vel_raw[j] * k_vel[j];
    for (Py_ssize_t j = 0; j < n; j++) {                   /* τ = gear · k_t · I */
        if (all_cur || has_cur[j]) {
            cur[j] = cur_raw[j] * k_cur[j];
            tau[j] = cur[j] * k_i2t[j];
        } else {
            cur[j] = tq_raw[j] * k_tq[j] / k_i2t[j];
            tau[j] = tq_raw[j] * k_tq[j];
        }
    }
    for (Py_ssize_t j = 0; j < n; j++)
        blk_stamp[j] = stamp_out[j] = stamp[j];
    for (Py_ssize_t j = 0; j < n; j++) {
        int alive = hb_ok(PyList_GET_ITEM(nodes, j), now, timeout, operational);
        if (alive < 0)
            goto done;
        blk_ok[j] = (char)(alive && PyList_GET_ITEM(bad, j) != Py_True);
    }
    result = PyLong_FromUnsignedLongLong(implausible);
    goto done;
fail_type:
    PyErr_SetString(PyExc_ValueError, "CiA 402 update: a raw register does not match the plan");
done:
    release(b, 17);
    return result;
}

static PyMethodDef methods[] = {
    {"update", (PyCFunction)(void (*)(void))update, METH_FASTCALL,
     "update(static, raw, slot_t, slot_sync, now, q, dq, tau, cur, blk_stamp, stamp, blk_ok)"
     " -> implausible bits | None"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_update",
    "Compiled cycle update of the CiA 402 driver (reference: Cia402Driver.update_reference).",
    -1, methods,
};

PyMODINIT_FUNC
PyInit__update(void)
{
    s_statusword = PyUnicode_InternFromString("statusword");
    s_hb_state = PyUnicode_InternFromString("hb_state");
    s_hb_t = PyUnicode_InternFromString("hb_t");
    s_hb_was_ok = PyUnicode_InternFromString("_hb_was_ok");
    s_hb_lost = PyUnicode_InternFromString("hb_lost");
    if (!s_statusword || !s_hb_state || !s_hb_t || !s_hb_was_ok || !s_hb_lost)
        return NULL;
    return PyModule_Create(&module);
}
