/*
 * Compiled kernels of the momentum estimators (estimators/kalman.py): one call per 1 kHz step
 * instead of ≈ 40 small numpy calls. Plain CPython C API, no numpy headers: arrays come in
 * through the buffer protocol (float64, any strides) and outputs are written in place.
 *
 * The numpy code in kalman.py (``_advance_numpy``, ``_wrench``) is the reference; the symbols
 * and equation numbers below are those of kalman.py's comments (Wahrburg et al.):
 *
 *   kalman_advance  KalmanWrenchEstimator._advance: Q_c,p (16), A_k, Q_k (11), predict (10a),
 *                   R_k (11b), (13), correct, NIS.
 *   gmo_advance     MomentumObserverEstimator._advance + _wrench: residual, Π of (17) by
 *                   Cholesky, f̂ = Π r, P_f = Π Σ_r Πᵀ.
 *   gauss_markov_coefficients   the (g₁, e, c₁, c₂, c₃) of kalman.gauss_markov_coefficients.
 *   rigid_terms     dynamics.MomentumTerms.compute (M, p, Cᵀq̇, J, g, friction, u) for trees of
 *                   revolute joints; the reference is its pinocchio path.
 *   quasi_static_terms   quasi_static.QuasiStaticEstimator._terms (Pilch et al., eqs. 2-14).
 *   contact_projection, wrench_output   contact.p_contact_estimated; the momentum output step.
 *   prefix_product3, shape_integrate, rigid_chain   the FBG shape integration and rigid chain
 *                   (fbg_shape.py, fbg_force.py).
 *
 * Matrices are row-major in the comments: X[i][j] is row i, column j.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

/* ---------------------------------------------------------------------------------------------
 * Arrays: a float64 buffer of any strides (views such as Jᵀ = J[:n].T are read as they are)
 * ------------------------------------------------------------------------------------------- */
typedef struct {
    Py_buffer view;
    double *p;               /* element (i, j) at p[i*rs + j*cs] (vectors: p[i*rs]) */
    Py_ssize_t rs, cs;       /* strides in elements */
} Arr;

/* A float64 array's buffer acquired once and held (``pin(array)``): the estimators build their
   kernels' argument tuples once, from arrays that never move, and pass them pinned, so a call
   does not acquire and release each buffer again (≈ 0.16 µs an array, 16 arrays a Kalman step).
   The pin holds a reference to the array; numpy refuses to resize an array with a buffer held. */
typedef struct {
    PyObject_HEAD
    Py_buffer view;
    int writable;
} Pinned;

static void
pinned_dealloc(Pinned *self)
{
    PyBuffer_Release(&self->view);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *
pinned_array(Pinned *self, void *closure)
{
    (void)closure;
    PyObject *a = self->view.obj ? self->view.obj : Py_None;
    Py_INCREF(a);
    return a;
}

static PyGetSetDef pinned_getset[] = {
    {"array", (getter)pinned_array, NULL, "the pinned array", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject PinnedType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "gatewayd.estimators._momentum.Pinned",
    .tp_basicsize = sizeof(Pinned),
    .tp_dealloc = (destructor)pinned_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "A float64 array's buffer, held for the kernels (pin(array)).",
    .tp_getset = pinned_getset,
};

#define EL(a, i, j) ((a).p[(i) * (a).rs + (j) * (a).cs])
#define VE(a, i) ((a).p[(i) * (a).rs])

#define MAX_ARRAYS 24

typedef struct {             /* the buffers held by one call, released together */
    Arr *held[MAX_ARRAYS];
    int n;
    const char *func;
} Hold;

static void
release_all(Hold *h)
{
    for (int i = 0; i < h->n; i++)
        PyBuffer_Release(&h->held[i]->view);
    h->n = 0;
}

/* Acquire ``obj`` as a float64 array of shape (rows,) (cols < 0) or (rows, cols); rows < 0:
   any length (read back from a->view.shape[0]). ValueError naming the argument otherwise. */
static int
get_arr(Hold *h, PyObject *obj, Arr *a, const char *name, Py_ssize_t rows, Py_ssize_t cols,
        int writable)
{
    int ndim = cols < 0 ? 1 : 2;
    int flags = PyBUF_STRIDES | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    int pinned = Py_IS_TYPE(obj, &PinnedType);
    if (pinned) {                            /* held already: its view, nothing to release */
        if (writable && !((Pinned *)obj)->writable) {
            PyErr_Format(PyExc_ValueError, "%s: %s must be a writable float64 array (pinned "
                         "read-only)", h->func, name);
            return -1;
        }
        a->view = ((Pinned *)obj)->view;
    } else if (PyObject_GetBuffer(obj, &a->view, flags) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_ValueError, "%s: %s must be a%s float64 array, got %.100s", h->func,
                     name, writable ? " writable" : "", Py_TYPE(obj)->tp_name);
        return -1;
    }
    Py_buffer *v = &a->view;
#define PyBuffer_Release(v) do { if (!pinned) PyBuffer_Release(v); } while (0)
    const char *fmt = v->format ? v->format : "B";
    if (fmt[0] == '@' || fmt[0] == '=' || fmt[0] == '<')   /* native little-endian: "d" */
        fmt++;
    if (strcmp(fmt, "d") != 0 || v->itemsize != 8) {
        PyErr_Format(PyExc_ValueError, "%s: %s must be float64, got format '%s'", h->func, name,
                     v->format ? v->format : "B");
        PyBuffer_Release(v);
        return -1;
    }
    int bad = v->ndim != ndim;
    if (!bad && rows >= 0 && v->shape[0] != rows)
        bad = 1;
    if (!bad && ndim == 2 && v->shape[1] != cols)
        bad = 1;
    if (bad) {
        char want[64], got[64];
        if (ndim == 1)
            PyOS_snprintf(want, sizeof want, "(%zd,)", rows);
        else
            PyOS_snprintf(want, sizeof want, "(%zd, %zd)", rows, cols);
        if (v->ndim == 1)
            PyOS_snprintf(got, sizeof got, "(%zd,)", v->shape[0]);
        else if (v->ndim == 2)
            PyOS_snprintf(got, sizeof got, "(%zd, %zd)", v->shape[0], v->shape[1]);
        else
            PyOS_snprintf(got, sizeof got, "%d dimensions", v->ndim);
        PyErr_Format(PyExc_ValueError, "%s: %s must have shape %s, got %s", h->func, name,
                     want, got);
        PyBuffer_Release(v);
        return -1;
    }
    for (int d = 0; d < ndim; d++) {
        if (v->strides[d] % 8 != 0) {
            PyErr_Format(PyExc_ValueError, "%s: %s is not aligned to float64 strides", h->func,
                         name);
            PyBuffer_Release(v);
            return -1;
        }
    }
    a->p = (double *)v->buf;
    a->rs = v->strides[0] / 8;
    a->cs = ndim == 2 ? v->strides[1] / 8 : 0;
    if (!pinned)
        h->held[h->n++] = a;
    return 0;
#undef PyBuffer_Release
}

static int
get_double(Hold *h, PyObject *obj, double *out, const char *name)
{
    *out = PyFloat_AsDouble(obj);
    if (*out == -1.0 && PyErr_Occurred()) {
        PyErr_Format(PyExc_TypeError, "%s: %s must be a float", h->func, name);
        return -1;
    }
    return 0;
}

/* Copy an acquired array into a contiguous row-major one, and back (cols < 0: a vector) */
static void
load(const Arr *a, Py_ssize_t rows, Py_ssize_t cols, double *dst)
{
    if (cols < 0) {
        for (Py_ssize_t i = 0; i < rows; i++)
            dst[i] = VE(*a, i);
        return;
    }
    for (Py_ssize_t i = 0; i < rows; i++)
        for (Py_ssize_t j = 0; j < cols; j++)
            dst[i * cols + j] = EL(*a, i, j);
}

static void
store(Arr *a, Py_ssize_t rows, Py_ssize_t cols, const double *src)
{
    if (cols < 0) {
        for (Py_ssize_t i = 0; i < rows; i++)
            VE(*a, i) = src[i];
        return;
    }
    for (Py_ssize_t i = 0; i < rows; i++)
        for (Py_ssize_t j = 0; j < cols; j++)
            EL(*a, i, j) = src[i * cols + j];
}

/* Scratch memory of one call: on the stack for the usual sizes (D ≤ 13), else the heap */
#define STACK_DOUBLES 2048

static double *
scratch(double *stack, Py_ssize_t need)
{
    if (need <= STACK_DOUBLES)
        return stack;
    double *p = PyMem_Malloc((size_t)need * sizeof(double));
    if (p == NULL)
        PyErr_NoMemory();
    return p;
}

/* ---------------------------------------------------------------------------------------------
 * Dense linear algebra on small contiguous row-major matrices
 * ------------------------------------------------------------------------------------------- */

/* S = L Lᵀ: the lower triangle of L (n×n) and 1/diag(L) in dinv. -1 when S is not numerically
   positive definite (a pivot ≤ 0 or NaN), where LAPACK dpotrf reports info > 0. */
static int
cholesky(const double *S, double *L, double *dinv, Py_ssize_t n)
{
    for (Py_ssize_t j = 0; j < n; j++) {
        double d = S[j * n + j];
        for (Py_ssize_t k = 0; k < j; k++)
            d -= L[j * n + k] * L[j * n + k];
        if (!(d > 0.0))
            return -1;
        L[j * n + j] = sqrt(d);
        dinv[j] = 1.0 / L[j * n + j];
        for (Py_ssize_t i = j + 1; i < n; i++) {
            double s = S[i * n + j];
            for (Py_ssize_t k = 0; k < j; k++)
                s -= L[i * n + k] * L[j * n + k];
            L[i * n + j] = s * dinv[j];
        }
    }
    return 0;
}

/* B ← (L Lᵀ)⁻¹ B in place (B n×m): L Y = B, then Lᵀ X = Y, a row of B at a time */
static void
cholesky_solve(const double *L, const double *dinv, double *B, Py_ssize_t n, Py_ssize_t m)
{
    for (Py_ssize_t i = 0; i < n; i++) {
        double *bi = B + i * m;
        for (Py_ssize_t k = 0; k < i; k++) {
            const double lik = L[i * n + k], *bk = B + k * m;
            for (Py_ssize_t c = 0; c < m; c++)
                bi[c] -= lik * bk[c];
        }
        for (Py_ssize_t c = 0; c < m; c++)
            bi[c] *= dinv[i];
    }
    for (Py_ssize_t i = n - 1; i >= 0; i--) {
        double *bi = B + i * m;
        for (Py_ssize_t k = i + 1; k < n; k++) {
            const double lki = L[k * n + i], *bk = B + k * m;
            for (Py_ssize_t c = 0; c < m; c++)
                bi[c] -= lki * bk[c];
        }
        for (Py_ssize_t c = 0; c < m; c++)
            bi[c] *= dinv[i];
    }
}

/* ---------------------------------------------------------------------------------------------
 * Gauss–Markov wrench discretization (kalman.gauss_markov_coefficients, line for line)
 * ------------------------------------------------------------------------------------------- */
#define GM_SERIES_X 0.2             /* kalman.GM_SERIES_X */
#define GM_TERMS 16                 /* kalman.GM_TERMS */
static double gm_series[4][GM_TERMS];   /* kalman._GM_SERIES, filled by gm_series_init */

static void
gm_series_init(void)
{
    double fact[GM_TERMS + 3];
    fact[0] = 1.0;
    for (int k = 1; k < GM_TERMS + 3; k++)
        fact[k] = fact[k - 1] * k;
    for (int k = 0; k < GM_TERMS; k++) {
        double sgn = (k % 2) ? -1.0 : 1.0, p2 = ldexp(1.0, k);
        gm_series[0][k] = sgn / fact[k + 1];
        gm_series[1][k] = sgn * p2 / fact[k + 1];
        gm_series[2][k] = sgn * (2.0 * p2 - 1.0) / fact[k + 2];
        gm_series[3][k] = sgn * (4.0 * p2 - 2.0) / fact[k + 3];
    }
}

static double
gm_horner(const double *c, double x)
{
    double s = 0.0;
    for (int k = GM_TERMS - 1; k >= 0; k--)
        s = s * x + c[k];
    return s;
}

static void
gm_coefficients(double a, double T, double *g1, double *e, double *c1, double *c2, double *c3)
{
    double x = a * T;
    if (x < GM_SERIES_X) {            /* series: the closed-form c₂, c₃ cancel digits here */
        *g1 = T * gm_horner(gm_series[0], x);
        *c1 = T * gm_horner(gm_series[1], x);
        *c2 = T * T * gm_horner(gm_series[2], x);
        *c3 = T * T * T * gm_horner(gm_series[3], x);
        *e = exp(-x);
        return;
    }
    *g1 = -expm1(-x) / a;
    *c1 = -expm1(-2.0 * x) / (2.0 * a);
    *c2 = (*g1 - *c1) / a;
    *c3 = (T - 2.0 * *g1 + *c1) / (a * a);
    *e = exp(-x);
}

PyDoc_STRVAR(gauss_markov_coefficients_doc,
"gauss_markov_coefficients(a, T) -> (g1, e, c1, c2, c3)\n\n"
"The coefficients kalman_advance uses, as kalman.gauss_markov_coefficients (for tests).");

static PyObject *
py_gauss_markov_coefficients(PyObject *module, PyObject *args)
{
    double a, T, g1, e, c1, c2, c3;
    if (!PyArg_ParseTuple(args, "dd:gauss_markov_coefficients", &a, &T))
        return NULL;
    gm_coefficients(a, T, &g1, &e, &c1, &c2, &c3);
    return Py_BuildValue("(ddddd)", g1, e, c1, c2, c3);
}

/* ---------------------------------------------------------------------------------------------
 * Kalman filter step
 * ------------------------------------------------------------------------------------------- */
PyDoc_STRVAR(kalman_advance_doc,
"kalman_advance(T, T0, a, x, P, p, u_prev, JT_prev, sigma2_prev, M, Qc_f, Q_qdot,\n"
"               qc_p, A, Q, R, nu, K, Sinv_nu) -> float | None\n\n"
"One step of KalmanWrenchEstimator._advance(T) (N joints, n wrench components, D = N + n).\n"
"State, updated in place: x (D,), P (D, D). Inputs: p = M(q_k) q̇_k (N,), u_prev (N,),\n"
"JT_prev (N, n), sigma2_prev (N,) of sample k-1, M (N, N) of sample k, Qc_f (n,), Q_qdot (N,);\n"
"T, T0 (s) and the Gauss–Markov rate a (1/s; 0: random walk). Written for inspection, as the\n"
"numpy path leaves them: qc_p (N,), A (D, D) = A_k, Q (D, D) = Q_k, R (N, N) = R_k, nu (N,),\n"
"K (D, N), Sinv_nu (N,). Returns the NIS νᵀS⁻¹ν, or None (x and P untouched) when S is not\n"
"numerically positive definite: the caller then runs the numpy path with its LU fallback.");

static PyObject *
kalman_advance(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    Hold h = {.n = 0, .func = "kalman_advance"};
    Arr x, P, p, u_prev, JT, s2, M, qf, Qq, qc_p, A, Q, R, nu, K, Sinv_nu;
    double T, T0, a;
    double stack[STACK_DOUBLES], *ws = NULL;
    PyObject *result = NULL;

    if (nargs != 19) {
        PyErr_Format(PyExc_TypeError, "kalman_advance expects 19 arguments, got %zd", nargs);
        return NULL;
    }
    if (get_double(&h, args[0], &T, "T") < 0 || get_double(&h, args[1], &T0, "T0") < 0
            || get_double(&h, args[2], &a, "a") < 0)
        return NULL;
    if (!(T > 0.0) || !(T0 > 0.0) || !(a >= 0.0)) {
        PyErr_SetString(PyExc_ValueError, "kalman_advance: T, T0 must be > 0 and a >= 0");
        return NULL;
    }
    /* N from p, n from Q_c,f; every other shape follows */
    if (get_arr(&h, args[5], &p, "p", -1, -1, 0) < 0 || get_arr(&h, args[10], &qf, "Qc_f", -1, -1, 0) < 0)
        goto done;
    const Py_ssize_t N = p.view.shape[0], n = qf.view.shape[0], D = N + n;
    if (N < 1 || n < 1) {
        PyErr_SetString(PyExc_ValueError, "kalman_advance: p and Qc_f must not be empty");
        goto done;
    }
    if (get_arr(&h, args[3], &x, "x", D, -1, 1) < 0 || get_arr(&h, args[4], &P, "P", D, D, 1) < 0
            || get_arr(&h, args[6], &u_prev, "u_prev", N, -1, 0) < 0
            || get_arr(&h, args[7], &JT, "JT_prev", N, n, 0) < 0
            || get_arr(&h, args[8], &s2, "sigma2_prev", N, -1, 0) < 0
            || get_arr(&h, args[9], &M, "M", N, N, 0) < 0
            || get_arr(&h, args[11], &Qq, "Q_qdot", N, -1, 0) < 0
            || get_arr(&h, args[12], &qc_p, "qc_p", N, -1, 1) < 0
            || get_arr(&h, args[13], &A, "A", D, D, 1) < 0
            || get_arr(&h, args[14], &Q, "Q", D, D, 1) < 0
            || get_arr(&h, args[15], &R, "R", N, N, 1) < 0
            || get_arr(&h, args[16], &nu, "nu", N, -1, 1) < 0
            || get_arr(&h, args[17], &K, "K", D, N, 1) < 0
            || get_arr(&h, args[18], &Sinv_nu, "Sinv_nu", N, -1, 1) < 0)
        goto done;

    /* scratch, contiguous row-major */
    ws = scratch(stack, 4 * D * D + 2 * D + N * n + 3 * N * N + N * (D + 1) + 3 * N);
    if (ws == NULL)
        goto done;
    double *Pk = ws,                  /* P, then P⁻ − K C P⁻           D×D */
           *PAT = Pk + D * D,         /* P A_kᵀ                         D×D */
           *Pm = PAT + D * D,         /* P⁻                             D×D */
           *Qk = Pm + D * D,          /* Q_k                            D×D */
           *xk = Qk + D * D,          /* x̂                              D   */
           *xm = xk + D,              /* x⁻                             D   */
           *G = xm + D,               /* g₁·Jᵀ, the coupling block of A_k  N×n */
           *Mk = G + N * n,           /* M                              N×N */
           *Rk = Mk + N * N,          /* R_k, then S                    N×N */
           *L = Rk + N * N,           /* S = L Lᵀ                       N×N */
           *rhs = L + N * N,          /* [C P⁻ | ν], then [Kᵀ | S⁻¹ν]   N×(D+1) */
           *qcp = rhs + N * (D + 1),  /* Q_c,p                          N   */
           *nuk = qcp + N,            /* ν                              N   */
           *dinv = nuk + N;           /* 1/diag(L)                      N   */
    const Py_ssize_t D1 = D + 1;
    load(&P, D, D, Pk);
    load(&x, D, -1, xk);
    load(&M, N, N, Mk);

    /* -- predict over [t_{k-1}, t_k] with u, J, Q_c,p of sample k−1 (zero-order hold) --------- */
    double g1, e, c1, c2, c3;
    gm_coefficients(a, T, &g1, &e, &c1, &c2, &c3);      /* a = 0: (T, 1, T, T²/2, T³/3) */
    for (Py_ssize_t i = 0; i < N; i++)
        qcp[i] = VE(s2, i) * T0;                        /* Q_c,p = T₀·diag(σ_i²)   (16) */
    for (Py_ssize_t i = 0; i < N; i++)
        for (Py_ssize_t k = 0; k < n; k++)
            G[i * n + k] = g1 * EL(JT, i, k);           /* A_k = [[I, g₁·Jᵀ], [0, e·I]]  (11) */

    /* Q_k = [[T·Q_c,p + c₃·Jᵀ Q_c,f J,  c₂·Jᵀ Q_c,f], [c₂·Q_c,f J,  c₁·Q_c,f]]            (11) */
    memset(Qk, 0, (size_t)(D * D) * sizeof(double));
    for (Py_ssize_t i = 0; i < N; i++) {
        for (Py_ssize_t j = i; j < N; j++) {
            double s = 0.0;
            for (Py_ssize_t k = 0; k < n; k++)
                s += EL(JT, i, k) * VE(qf, k) * EL(JT, j, k);
            Qk[i * D + j] = Qk[j * D + i] = c3 * s;
        }
        Qk[i * D + i] += T * qcp[i];
        for (Py_ssize_t k = 0; k < n; k++)
            Qk[i * D + N + k] = Qk[(N + k) * D + i] = c2 * EL(JT, i, k) * VE(qf, k);
    }
    for (Py_ssize_t k = 0; k < n; k++)
        Qk[(N + k) * D + N + k] = c1 * VE(qf, k);

    /* x⁻ = A_k x + B_k u = [p̂ + g₁·Jᵀ f̂ + T·u;  e·f̂]                                   (10a) */
    for (Py_ssize_t i = 0; i < N; i++) {
        double s = xk[i];
        for (Py_ssize_t k = 0; k < n; k++)
            s += G[i * n + k] * xk[N + k];
        xm[i] = s + T * VE(u_prev, i);
    }
    for (Py_ssize_t k = 0; k < n; k++)
        xm[N + k] = e * xk[N + k];

    /* P⁻ = A_k (P A_kᵀ) + Q_k, with the blocks of A_k */
    for (Py_ssize_t i = 0; i < D; i++) {
        const double *pi = Pk + i * D;
        double *ti = PAT + i * D;
        for (Py_ssize_t j = 0; j < N; j++) {
            double s = pi[j];
            for (Py_ssize_t k = 0; k < n; k++)
                s += pi[N + k] * G[j * n + k];
            ti[j] = s;
        }
        for (Py_ssize_t j = N; j < D; j++)
            ti[j] = e * pi[j];
    }
    for (Py_ssize_t i = 0; i < D; i++) {
        double *mi = Pm + i * D;
        const double *ti = PAT + i * D, *qi = Qk + i * D;
        if (i < N) {
            for (Py_ssize_t j = 0; j < D; j++)
                mi[j] = ti[j];
            for (Py_ssize_t k = 0; k < n; k++) {
                const double gik = G[i * n + k], *tk = PAT + (N + k) * D;
                for (Py_ssize_t j = 0; j < D; j++)
                    mi[j] += gik * tk[j];
            }
        } else {
            for (Py_ssize_t j = 0; j < D; j++)
                mi[j] = e * ti[j];
        }
        for (Py_ssize_t j = 0; j < D; j++)
            mi[j] += qi[j];
    }

    /* -- correct with y = p_meas = M(q_k) q̇_k ---------------------------------------------------- */
    /* R_k = R_c/T = (T₀/T)·M diag(Q_q̇) Mᵀ                                         (11b), (13) */
    const double scale = T0 / T;
    for (Py_ssize_t i = 0; i < N; i++)
        for (Py_ssize_t j = i; j < N; j++) {
            double s = 0.0;
            for (Py_ssize_t k = 0; k < N; k++)
                s += Mk[i * N + k] * VE(Qq, k) * Mk[j * N + k];
            Rk[i * N + j] = Rk[j * N + i] = s * scale;
        }
    store(&R, N, N, Rk);
    store(&qc_p, N, -1, qcp);
    store(&Q, D, D, Qk);
    for (Py_ssize_t i = 0; i < D; i++)                   /* A_k, for inspection */
        for (Py_ssize_t j = 0; j < D; j++)
            EL(A, i, j) = i == j ? (i < N ? 1.0 : e) : (i < N && j >= N ? G[i * n + j - N] : 0.0);

    /* S = C P⁻ Cᵀ + R_k = P⁻_pp + R_k (in place of R_k), rhs = [C P⁻ | ν], ν = y − C x⁻ */
    double *S = Rk;
    for (Py_ssize_t i = 0; i < N; i++) {
        for (Py_ssize_t j = 0; j < N; j++)
            S[i * N + j] += Pm[i * D + j];
        for (Py_ssize_t j = 0; j < D; j++)
            rhs[i * D1 + j] = Pm[i * D + j];
        nuk[i] = VE(p, i) - xm[i];
        rhs[i * D1 + D] = nuk[i];
    }
    store(&nu, N, -1, nuk);
    if (cholesky(S, L, dinv, N) < 0) {                   /* not numerically SPD: numpy + LU */
        Py_INCREF(Py_None);
        result = Py_None;
        goto done;
    }
    cholesky_solve(L, dinv, rhs, N, D1);                 /* [Kᵀ | S⁻¹ν] = S⁻¹ [C P⁻ | ν] */
    for (Py_ssize_t i = 0; i < D; i++)                   /* K = P⁻ Cᵀ S⁻¹ */
        for (Py_ssize_t j = 0; j < N; j++)
            EL(K, i, j) = rhs[j * D1 + i];
    for (Py_ssize_t j = 0; j < N; j++)
        VE(Sinv_nu, j) = rhs[j * D1 + D];

    /* x̂ = x⁻ + K ν */
    for (Py_ssize_t i = 0; i < D; i++)
        xk[i] = xm[i];
    for (Py_ssize_t j = 0; j < N; j++) {
        const double nj = nuk[j], *kj = rhs + j * D1;    /* row j of Kᵀ */
        for (Py_ssize_t i = 0; i < D; i++)
            xk[i] += kj[i] * nj;
    }
    /* P = P⁻ − K C P⁻ (into Pk), then symmetrized: (P + Pᵀ)/2 */
    for (Py_ssize_t i = 0; i < D; i++) {
        double *ri = Pk + i * D;
        for (Py_ssize_t j = 0; j < D; j++)
            ri[j] = Pm[i * D + j];
        for (Py_ssize_t k = 0; k < N; k++) {
            const double kik = rhs[k * D1 + i], *mk = Pm + k * D;
            for (Py_ssize_t j = 0; j < D; j++)
                ri[j] -= kik * mk[j];
        }
    }
    for (Py_ssize_t i = 0; i < D; i++)
        for (Py_ssize_t j = i; j < D; j++)
            Pk[i * D + j] = Pk[j * D + i] = (Pk[i * D + j] + Pk[j * D + i]) * 0.5;
    store(&x, D, -1, xk);
    store(&P, D, D, Pk);
    /* NIS νᵀ S⁻¹ ν ~ χ²_N */
    double nis = 0.0;
    for (Py_ssize_t j = 0; j < N; j++)
        nis += nuk[j] * rhs[j * D1 + D];
    result = PyFloat_FromDouble(nis);

done:
    if (ws != NULL && ws != stack)
        PyMem_Free(ws);
    release_all(&h);
    return result;
}

/* ---------------------------------------------------------------------------------------------
 * Generalized momentum observer step
 * ------------------------------------------------------------------------------------------- */
PyDoc_STRVAR(gmo_advance_doc,
"gmo_advance(T, p_hat, p, u_prev, K_O, r, f, P_f, Sigma_r, JT, M, Q_qdot, KKF, F_diag,\n"
"            sigma2, rcond, weighted, Sigma_r_given) -> bool\n\n"
"MomentumObserverEstimator._advance(T) with its _wrench (N joints, n wrench components).\n"
"Residual, in place: p_hat (N,) += T·(u_prev + r), r (N,) = K_O∘(p − p_hat).\n"
"Wrench: Π = (J W Jᵀ)⁻¹ J W (17) with W = diag(1/sigma2) if weighted else I, by Cholesky of\n"
"J W Jᵀ (JT: (N, n), any strides); f (n,) = Π r, P_f (n, n) = Π Σ_r Πᵀ. Σ_r (N, N) is written\n"
"into Sigma_r as (M diag(Q_qdot) M)∘KKF + diag(sigma2∘F_diag), or read from it when\n"
"Sigma_r_given. Returns False (p_hat, r, Sigma_r updated; f, P_f untouched) when J W Jᵀ is\n"
"singular or its Cholesky diagonal fails the rcond test of weighted_pinv_T: the caller then\n"
"runs the numpy _wrench with its pinv fallback.");

static PyObject *
gmo_advance(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    Hold h = {.n = 0, .func = "gmo_advance"};
    Arr p_hat, p, u_prev, K_O, r, f, P_f, Sig, JT, M, Qq, KKF, Fd, s2;
    double T, rcond;
    double stack[STACK_DOUBLES], *ws = NULL;
    PyObject *result = NULL;

    if (nargs != 18) {
        PyErr_Format(PyExc_TypeError, "gmo_advance expects 18 arguments, got %zd", nargs);
        return NULL;
    }
    if (get_double(&h, args[0], &T, "T") < 0 || get_double(&h, args[15], &rcond, "rcond") < 0)
        return NULL;
    int weighted = PyObject_IsTrue(args[16]), given = PyObject_IsTrue(args[17]);
    if (weighted < 0 || given < 0)
        return NULL;
    if (get_arr(&h, args[2], &p, "p", -1, -1, 0) < 0 || get_arr(&h, args[6], &f, "f", -1, -1, 1) < 0)
        goto done;
    const Py_ssize_t N = p.view.shape[0], n = f.view.shape[0];
    if (N < 1 || n < 1) {
        PyErr_SetString(PyExc_ValueError, "gmo_advance: p and f must not be empty");
        goto done;
    }
    if (get_arr(&h, args[1], &p_hat, "p_hat", N, -1, 1) < 0
            || get_arr(&h, args[3], &u_prev, "u_prev", N, -1, 0) < 0
            || get_arr(&h, args[4], &K_O, "K_O", N, -1, 0) < 0
            || get_arr(&h, args[5], &r, "r", N, -1, 1) < 0
            || get_arr(&h, args[7], &P_f, "P_f", n, n, 1) < 0
            || get_arr(&h, args[8], &Sig, "Sigma_r", N, N, !given) < 0
            || get_arr(&h, args[9], &JT, "JT", N, n, 0) < 0
            || get_arr(&h, args[10], &M, "M", N, N, 0) < 0
            || get_arr(&h, args[11], &Qq, "Q_qdot", N, -1, 0) < 0
            || get_arr(&h, args[12], &KKF, "KKF", N, N, 0) < 0
            || get_arr(&h, args[13], &Fd, "F_diag", N, -1, 0) < 0
            || get_arr(&h, args[14], &s2, "sigma2", N, -1, 0) < 0)
        goto done;

    /* scratch, contiguous row-major */
    ws = scratch(stack, 3 * n * N + 2 * n * n + n + 2 * N * N + 2 * N);
    if (ws == NULL)
        goto done;
    double *Jt = ws,                  /* Jᵀ                              N×n */
           *Pi = Jt + N * n,          /* J W, then Π                     n×N */
           *PiS = Pi + n * N,         /* Π Σ_r                           n×N */
           *w = PiS + n * N,          /* diag(W)                         N   */
           *Gm = w + N,               /* J W Jᵀ                          n×n */
           *L = Gm + n * n,           /* J W Jᵀ = L Lᵀ                   n×n */
           *dinv = L + n * n,         /* 1/diag(L)                       n   */
           *Mk = dinv + n,            /* M                               N×N */
           *Sk = Mk + N * N,          /* Σ_r                             N×N */
           *rk = Sk + N * N;          /* r                               N   */

    /* -- residual: p̂_k = p̂_{k−1} + T·(u_{k−1} + r_{k−1}),  r_k = K_O (p_k − p̂_k) ----------------- */
    for (Py_ssize_t i = 0; i < N; i++) {
        VE(p_hat, i) += (VE(u_prev, i) + VE(r, i)) * T;
        rk[i] = VE(r, i) = (VE(p, i) - VE(p_hat, i)) * VE(K_O, i);
    }

    /* -- Σ_r = (K M Q_q̇ Mᵀ K) ∘ (1 + F) + diag(σ²) ∘ F  (or the given residual_var) ------------ */
    if (given) {
        load(&Sig, N, N, Sk);
    } else {
        load(&M, N, N, Mk);
        for (Py_ssize_t i = 0; i < N; i++) {
            double *si = Sk + i * N;
            for (Py_ssize_t j = 0; j < N; j++)
                si[j] = 0.0;
            for (Py_ssize_t k = 0; k < N; k++) {
                const double mqik = Mk[i * N + k] * VE(Qq, k), *mk = Mk + k * N;
                for (Py_ssize_t j = 0; j < N; j++)
                    si[j] += mqik * mk[j];                                     /* M Q_q̇ Mᵀ */
            }
            for (Py_ssize_t j = 0; j < N; j++)
                si[j] *= EL(KKF, i, j);
            si[i] += VE(s2, i) * VE(Fd, i);
        }
        store(&Sig, N, N, Sk);
    }

    /* -- Π = (J W Jᵀ)⁻¹ J W, W = Q_c,p⁻¹ (16) for gmo_weighted, I for gmo                  (17) */
    load(&JT, N, n, Jt);
    for (Py_ssize_t i = 0; i < N; i++)
        w[i] = weighted ? 1.0 / VE(s2, i) : 1.0;
    for (Py_ssize_t a = 0; a < n; a++)
        for (Py_ssize_t i = 0; i < N; i++)
            Pi[a * N + i] = Jt[i * n + a] * w[i];                                    /* J W */
    for (Py_ssize_t a = 0; a < n; a++)
        for (Py_ssize_t b = 0; b < n; b++) {
            double s = 0.0;
            for (Py_ssize_t i = 0; i < N; i++)
                s += Pi[a * N + i] * Jt[i * n + b];
            Gm[a * n + b] = s;                                                     /* J W Jᵀ */
        }
    if (cholesky(Gm, L, dinv, n) < 0) {
        result = Py_False;
        goto done;
    }
    {                           /* min > rcond·max of the factor's diagonal; cond(G) ≈ (max/min)² */
        double dmax = 0.0;
        for (Py_ssize_t a = 0; a < n; a++)
            dmax = fmax(dmax, fabs(L[a * n + a]));
        const double threshold = rcond * dmax;
        for (Py_ssize_t a = 0; a < n; a++)
            if (!(fabs(L[a * n + a]) > threshold)) {
                result = Py_False;
                goto done;
            }
    }
    cholesky_solve(L, dinv, Pi, n, N);

    /* -- f̂ = Π r,  P_f = Π Σ_r Πᵀ ---------------------------------------------------------------- */
    for (Py_ssize_t a = 0; a < n; a++) {
        double s = 0.0;
        for (Py_ssize_t i = 0; i < N; i++)
            s += Pi[a * N + i] * rk[i];
        VE(f, a) = s;
    }
    for (Py_ssize_t a = 0; a < n; a++) {
        double *ti = PiS + a * N;
        for (Py_ssize_t j = 0; j < N; j++)
            ti[j] = 0.0;
        for (Py_ssize_t i = 0; i < N; i++) {
            const double pai = Pi[a * N + i], *si = Sk + i * N;
            for (Py_ssize_t j = 0; j < N; j++)
                ti[j] += pai * si[j];
        }
    }
    for (Py_ssize_t a = 0; a < n; a++)
        for (Py_ssize_t b = 0; b < n; b++) {
            double s = 0.0;
            for (Py_ssize_t j = 0; j < N; j++)
                s += PiS[a * N + j] * Pi[b * N + j];
            EL(P_f, a, b) = s;
        }
    result = Py_True;

done:
    Py_XINCREF(result);
    if (ws != NULL && ws != stack)
        PyMem_Free(ws);
    release_all(&h);
    return result;
}

/* ---------------------------------------------------------------------------------------------
 * rigid_terms: MomentumTerms.compute in one call, for a tree of 1-DOF revolute joints
 *
 * The reference is the pinocchio path of dynamics.MomentumTerms.compute (crba, the Coriolis
 * matrix, the LOCAL_WORLD_ALIGNED frame Jacobian, generalized gravity, friction (15), u (4)-(5));
 * tests/unit/test_momentum_kernels.py compares both on random states. Everything is in world
 * axes with spatial vectors about the world origin: motion m = (ω, v_O), force f = (n_O, F).
 *
 *   joint i: axis a_i through p_i, motion subspace S_i = (a_i, p_i × a_i)
 *   body velocity      v_i = v_λ(i) + S_i q̇_i
 *   body inertia       (m, h = m c, I_O) applied to (ω, v): F = m v + ω × h, n = I_O ω + h × v
 *   composite inertia  Ic_i = Σ_{b ∈ subtree(i)} I_b;  momentum H_i = Σ_{b ∈ subtree(i)} I_b v_b
 *   M_ij = S_iᵀ Ic_j S_j  (i ancestor of j or i = j), + armature on the diagonal       (CRBA)
 *   (Cᵀq̇)_i = ∂T/∂q_i = (v_λ(i) ×ₘ S_i)ᵀ H_i     (Ṁ = C + Cᵀ: Cᵀq̇ = Ṁq̇ − Cq̇ = ∇_q T)
 *   g_i = −S_iᵀ (h_c,i × g, m_c,i g)                (the torque that holds the subtree still)
 *   J column i (i supports the TCP) = (a_i × (p_tcp − p_i); a_i)   (linear rows first)
 *
 * model: float64 [N, parent_of_tcp, tcp_p(3), gravity(3), then per joint: parent, R(9), p(3),
 * axis(3), mass, lever(3), I(9), armature] (dynamics._rigid_model packs it from pinocchio).
 * ------------------------------------------------------------------------------------------- */
#define RT_HDR 8
#define RT_JOINT 30
#define RT_MAX 64

static inline void
cross3(const double *a, const double *b, double *o)
{
    o[0] = a[1] * b[2] - a[2] * b[1];
    o[1] = a[2] * b[0] - a[0] * b[2];
    o[2] = a[0] * b[1] - a[1] * b[0];
}

static inline double
dot3(const double *a, const double *b)
{
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

static inline void
matmul3(const double *A, const double *B, double *O)      /* O = A B (row-major 3×3) */
{
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            O[3 * i + j] = A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j] + A[3 * i + 2] * B[6 + j];
}

static inline void
matvec3(const double *A, const double *x, double *o)
{
    for (int i = 0; i < 3; i++)
        o[i] = A[3 * i] * x[0] + A[3 * i + 1] * x[1] + A[3 * i + 2] * x[2];
}

typedef struct { double m, h[3], I[9]; } Inertia;           /* about the world origin */

static inline void
inertia_apply(const Inertia *Y, const double *w, const double *v, double *n, double *F)
{
    double t[3];
    cross3(w, Y->h, t);
    for (int k = 0; k < 3; k++)
        F[k] = Y->m * v[k] + t[k];
    cross3(Y->h, v, t);
    matvec3(Y->I, w, n);
    for (int k = 0; k < 3; k++)
        n[k] += t[k];
}

PyDoc_STRVAR(rigid_terms_doc,
"rigid_terms(model, friction, q, dq, tau, M, p, CTdq, J, g, tau_fric, u)\n\n"
"MomentumTerms.compute for a tree of revolute joints (model: dynamics._rigid_model; friction:\n"
"rows c_C, c_S, -1/v_S^2, c_V). Fills M (N, N), p = M dq, CTdq, J (6, N), g, tau_fric (15) and\n"
"u = tau - tau_fric - g + CTdq in place.");

static PyObject *
rigid_terms(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    Hold h = {.n = 0, .func = "rigid_terms"};
    if (nargs != 12) {
        PyErr_Format(PyExc_TypeError, "rigid_terms: expected 12 arguments, got %zd", nargs);
        return NULL;
    }
    Arr mdl, fr, q, dq, tau, M, p, CT, J, g, tf, u;
    if (get_arr(&h, args[0], &mdl, "model", -1, -1, 0) < 0)
        return NULL;
    Py_ssize_t N = (Py_ssize_t)VE(mdl, 0);
    if (N < 1 || N > RT_MAX || mdl.view.shape[0] != RT_HDR + RT_JOINT * N) {
        PyErr_SetString(PyExc_ValueError, "rigid_terms: model is not a packed joint tree");
        release_all(&h);
        return NULL;
    }
    if (get_arr(&h, args[1], &fr, "friction", 4, N, 0) < 0 || get_arr(&h, args[2], &q, "q", N, -1, 0) < 0
            || get_arr(&h, args[3], &dq, "dq", N, -1, 0) < 0 || get_arr(&h, args[4], &tau, "tau", N, -1, 0) < 0
            || get_arr(&h, args[5], &M, "M", N, N, 1) < 0 || get_arr(&h, args[6], &p, "p", N, -1, 1) < 0
            || get_arr(&h, args[7], &CT, "CTdq", N, -1, 1) < 0 || get_arr(&h, args[8], &J, "J", 6, N, 1) < 0
            || get_arr(&h, args[9], &g, "g", N, -1, 1) < 0 || get_arr(&h, args[10], &tf, "tau_fric", N, -1, 1) < 0
            || get_arr(&h, args[11], &u, "u", N, -1, 1) < 0) {
        release_all(&h);
        return NULL;
    }
    double md[RT_HDR + RT_JOINT * RT_MAX];
    load(&mdl, RT_HDR + RT_JOINT * N, -1, md);
    const int tcp_joint = (int)md[1];                     /* pinocchio index, 0 = universe */
    const double *tcp_p = md + 2, *grav = md + 5;
    double R[RT_MAX][9], P[RT_MAX][3], a[RT_MAX][3], s[RT_MAX][3], w[RT_MAX][3], v[RT_MAX][3];
    int par[RT_MAX];
    Inertia Y[RT_MAX], Yc[RT_MAX];
    double Hn[RT_MAX][3], HF[RT_MAX][3];                  /* subtree momentum (n, F) */
    double qd[RT_MAX];
    for (Py_ssize_t i = 0; i < N; i++)
        qd[i] = VE(dq, i);
    /* -- forward: placements, axes, velocities, body inertias ------------------------------ */
    for (Py_ssize_t i = 0; i < N; i++) {
        const double *jd = md + RT_HDR + RT_JOINT * i;
        int pi = (int)jd[0] - 1;                          /* parent as 0-based, −1 = universe */
        par[i] = pi;
        const double *Rp = jd + 1, *pp = jd + 10, *ax = jd + 13, *lever = jd + 17, *Il = jd + 20;
        double R0[9], P0[3];
        if (pi < 0) {
            memcpy(R0, Rp, sizeof R0);
            memcpy(P0, pp, sizeof P0);
        } else {
            matmul3(R[pi], Rp, R0);
            matvec3(R[pi], pp, P0);
            for (int k = 0; k < 3; k++)
                P0[k] += P[pi][k];
        }
        double qi = VE(q, i), cq = cos(qi), sq = sin(qi), vq = 1.0 - cq;
        double Rq[9] = {                                  /* Rodrigues, rotation about ax by q */
            cq + vq * ax[0] * ax[0], vq * ax[0] * ax[1] - sq * ax[2], vq * ax[0] * ax[2] + sq * ax[1],
            vq * ax[1] * ax[0] + sq * ax[2], cq + vq * ax[1] * ax[1], vq * ax[1] * ax[2] - sq * ax[0],
            vq * ax[2] * ax[0] - sq * ax[1], vq * ax[2] * ax[1] + sq * ax[0], cq + vq * ax[2] * ax[2]};
        matmul3(R0, Rq, R[i]);
        memcpy(P[i], P0, sizeof P0);
        matvec3(R0, ax, a[i]);
        cross3(P[i], a[i], s[i]);                         /* S_i = (a_i, p_i × a_i) */
        for (int k = 0; k < 3; k++) {
            w[i][k] = (pi < 0 ? 0.0 : w[pi][k]) + a[i][k] * qd[i];
            v[i][k] = (pi < 0 ? 0.0 : v[pi][k]) + s[i][k] * qd[i];
        }
        /* body inertia about the world origin: c = p + R lever, I_O = R I Rᵀ + m(|c|²E − c cᵀ) */
        double m = jd[16], c[3], RI[9], Rt[9], Iw[9];
        matvec3(R[i], lever, c);
        for (int k = 0; k < 3; k++)
            c[k] += P[i][k];
        matmul3(R[i], Il, RI);
        for (int r = 0; r < 3; r++)
            for (int k = 0; k < 3; k++)
                Rt[3 * r + k] = R[i][3 * k + r];
        matmul3(RI, Rt, Iw);
        double c2 = dot3(c, c);
        Y[i].m = m;
        for (int r = 0; r < 3; r++) {
            Y[i].h[r] = m * c[r];
            for (int k = 0; k < 3; k++)
                Y[i].I[3 * r + k] = Iw[3 * r + k] + m * ((r == k ? c2 : 0.0) - c[r] * c[k]);
        }
    }
    /* -- backward: composite inertias and subtree momenta ---------------------------------- */
    for (Py_ssize_t i = 0; i < N; i++) {
        Yc[i] = Y[i];
        inertia_apply(&Y[i], w[i], v[i], Hn[i], HF[i]);
    }
    for (Py_ssize_t i = N - 1; i >= 0; i--) {
        int pi = par[i];
        if (pi < 0)
            continue;
        Yc[pi].m += Yc[i].m;
        for (int k = 0; k < 3; k++) {
            Yc[pi].h[k] += Yc[i].h[k];
            Hn[pi][k] += Hn[i][k];
            HF[pi][k] += HF[i][k];
        }
        for (int k = 0; k < 9; k++)
            Yc[pi].I[k] += Yc[i].I[k];
    }
    /* -- M (CRBA), Cᵀq̇, g ------------------------------------------------------------------ */
    double Mv[RT_MAX * RT_MAX];
    memset(Mv, 0, sizeof(double) * (size_t)(N * N));
    for (Py_ssize_t j = 0; j < N; j++) {
        double n[3], F[3];
        inertia_apply(&Yc[j], a[j], s[j], n, F);          /* Ic_j S_j */
        for (int i = (int)j; i >= 0; i = par[i]) {
            double mij = dot3(a[i], n) + dot3(s[i], F);
            Mv[i * N + j] = mij;
            Mv[j * N + i] = mij;
        }
        Mv[j * N + j] += md[RT_HDR + RT_JOINT * j + 29];  /* armature */
    }
    for (Py_ssize_t i = 0; i < N; i++) {
        int pi = par[i];
        double ct = 0.0;
        if (pi >= 0) {                                    /* (v_λ ×ₘ S_i) · H_i */
            double t1[3], t2[3], t3[3];
            cross3(w[pi], a[i], t1);
            cross3(w[pi], s[i], t2);
            cross3(v[pi], a[i], t3);
            for (int k = 0; k < 3; k++)
                ct += t1[k] * Hn[i][k] + (t2[k] + t3[k]) * HF[i][k];
        }
        VE(CT, i) = ct;
        double hg[3];
        cross3(Yc[i].h, grav, hg);
        VE(g, i) = -(dot3(a[i], hg) + Yc[i].m * dot3(s[i], grav));
    }
    for (Py_ssize_t i = 0; i < N; i++) {
        double pm = 0.0;
        for (Py_ssize_t j = 0; j < N; j++) {
            EL(M, i, j) = Mv[i * N + j];
            pm += Mv[i * N + j] * qd[j];
        }
        VE(p, i) = pm;
    }
    /* -- J at the TCP (LOCAL_WORLD_ALIGNED) --------------------------------------------------- */
    for (int r = 0; r < 6; r++)
        for (Py_ssize_t j = 0; j < N; j++)
            EL(J, r, j) = 0.0;
    if (tcp_joint > 0) {
        int jt = tcp_joint - 1;
        double pt[3];
        matvec3(R[jt], tcp_p, pt);
        for (int k = 0; k < 3; k++)
            pt[k] += P[jt][k];
        for (int i = jt; i >= 0; i = par[i]) {
            double d[3], lin[3];
            for (int k = 0; k < 3; k++)
                d[k] = pt[k] - P[i][k];
            cross3(a[i], d, lin);
            for (int k = 0; k < 3; k++) {
                EL(J, k, i) = lin[k];
                EL(J, 3 + k, i) = a[i][k];
            }
        }
    }
    /* -- friction (15) and u (4), (5) -------------------------------------------------------- */
    for (Py_ssize_t i = 0; i < N; i++) {
        double x = qd[i], sg = (x > 0.0) - (x < 0.0);
        double e = sg * exp(x * x * EL(fr, 2, i));
        double f = EL(fr, 3, i) * x + EL(fr, 0, i) * sg + EL(fr, 1, i) * e;
        VE(tf, i) = f;
        VE(u, i) = VE(tau, i) - f - VE(g, i) + VE(CT, i);
    }
    release_all(&h);
    Py_RETURN_NONE;
}

/* ---------------------------------------------------------------------------------------------
 * Small per-step helpers of MomentumEstimator.step and the contact decision (numpy/Python
 * references in dynamics.py and contact.py; tests/unit/test_momentum_kernels.py compares them)
 * ------------------------------------------------------------------------------------------- */
PyDoc_STRVAR(speed_variance_doc,
"speed_variance(dq, beta, Q_moving, Q_standstill, out): out_i = Q_standstill_i where\n"
"|dq_i| < beta_i, else Q_moving_i (eq. 16; friction.speed_dependent_variance).");

static PyObject *
speed_variance(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    Hold h = {.n = 0, .func = "speed_variance"};
    if (nargs != 5) {
        PyErr_Format(PyExc_TypeError, "speed_variance: expected 5 arguments, got %zd", nargs);
        return NULL;
    }
    Arr dq, b, qm, qs, out;
    if (get_arr(&h, args[0], &dq, "dq", -1, -1, 0) < 0) return NULL;
    Py_ssize_t n = dq.view.shape[0];
    if (get_arr(&h, args[1], &b, "beta", n, -1, 0) < 0 || get_arr(&h, args[2], &qm, "Q_moving", n, -1, 0) < 0
            || get_arr(&h, args[3], &qs, "Q_standstill", n, -1, 0) < 0
            || get_arr(&h, args[4], &out, "out", n, -1, 1) < 0) {
        release_all(&h);
        return NULL;
    }
    for (Py_ssize_t i = 0; i < n; i++)
        VE(out, i) = fabs(VE(dq, i)) < VE(b, i) ? VE(qs, i) : VE(qm, i);
    release_all(&h);
    Py_RETURN_NONE;
}

PyDoc_STRVAR(copy_pairs_doc,
"copy_pairs(dst, src, dst, src, ...): np.copyto(dst, src) for each pair of float64 arrays of\n"
"one shape (1-D or 2-D, any strides).");

static PyObject *
copy_pairs(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs % 2 != 0 || nargs > MAX_ARRAYS) {
        PyErr_SetString(PyExc_TypeError, "copy_pairs: expected (dst, src) pairs");
        return NULL;
    }
    for (Py_ssize_t k = 0; k < nargs; k += 2) {
        Hold h = {.n = 0, .func = "copy_pairs"};
        Arr d, s;
        Py_buffer peek, *pv = &peek;                   /* the source's shape, then both checked */
        if (Py_IS_TYPE(args[k + 1], &PinnedType))
            pv = &((Pinned *)args[k + 1])->view;
        else if (PyObject_GetBuffer(args[k + 1], &peek, PyBUF_STRIDES) < 0)
            return NULL;
        int nd = pv->ndim;
        Py_ssize_t rows = nd >= 1 ? pv->shape[0] : 0, cols = nd == 2 ? pv->shape[1] : -1;
        if (pv == &peek)
            PyBuffer_Release(&peek);
        if (nd != 1 && nd != 2) {
            PyErr_SetString(PyExc_ValueError, "copy_pairs: arrays must be 1-D or 2-D");
            return NULL;
        }
        if (get_arr(&h, args[k + 1], &s, "src", rows, cols, 0) < 0)
            return NULL;
        if (get_arr(&h, args[k], &d, "dst", rows, cols, 1) < 0) {
            release_all(&h);
            return NULL;
        }
        if (cols < 0)
            for (Py_ssize_t i = 0; i < rows; i++)
                VE(d, i) = VE(s, i);
        else
            for (Py_ssize_t i = 0; i < rows; i++)
                for (Py_ssize_t j = 0; j < cols; j++)
                    EL(d, i, j) = EL(s, i, j);
        release_all(&h);
    }
    Py_RETURN_NONE;
}

/* P_C of N(μ, S) along û = μ/‖μ‖ (eqs. 10-14): out = (p, μ_C, σ_C, d0, d1, d2); returns 6, or 3
   when the direction is undefined (‖μ‖ zero or not finite: out = (0.5, ‖μ‖ or 0, nan)). */
static int
project(double m0, double m1, double m2, const double *s, double level, double *out)
{
    double norm = sqrt(m0 * m0 + m1 * m1 + m2 * m2);                    /* μ_C, (12) */
    if (norm == 0.0 || !isfinite(norm)) {
        out[0] = 0.5;
        out[1] = norm == 0.0 ? 0.0 : norm;
        out[2] = Py_NAN;
        return 3;
    }
    double d0 = m0 / norm, d1 = m1 / norm, d2 = m2 / norm;             /* (10) */
    double var = (d0 * (d0 * s[0] + d1 * s[1] + d2 * s[2])              /* (11) */
                  + d1 * (d0 * s[3] + d1 * s[4] + d2 * s[5])
                  + d2 * (d0 * s[6] + d1 * s[7] + d2 * s[8]));
    double p, sigma, x = norm - level;
    if (var > 0.0 && isfinite(var)) {                                  /* (13), (14) */
        sigma = sqrt(var);
        p = 0.5 * erfc(-(x / sigma) * (1.0 / sqrt(2.0)));          /* (contact._SQRT1_2) */
    } else if (!isfinite(var)) {
        p = 0.5;
        sigma = Py_HUGE_VAL;
    } else {
        p = x > 0.0 ? 1.0 : x == 0.0 ? 0.5 : 0.0;
        sigma = 0.0;
    }
    out[0] = p, out[1] = norm, out[2] = sigma, out[3] = d0, out[4] = d1, out[5] = d2;
    return 6;
}

static PyObject *
projection_tuple(const double *r, int n)
{
    return n == 3 ? Py_BuildValue("(ddd)", r[0], r[1], r[2])
                  : Py_BuildValue("(dddddd)", r[0], r[1], r[2], r[3], r[4], r[5]);
}

PyDoc_STRVAR(contact_projection_doc,
"contact_projection(mu, Sigma, level) -> (p, mu_C, sigma_C, d0, d1, d2) | (p, mu_C, sigma_C)\n\n"
"contact.p_contact_estimated: P_C along the estimated direction, eqs. (10)-(14); the short\n"
"tuple when the direction is undefined (|mu| zero or not finite).");

static PyObject *
contact_projection(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    Hold h = {.n = 0, .func = "contact_projection"};
    if (nargs != 3) {
        PyErr_Format(PyExc_TypeError, "contact_projection: expected 3 arguments, got %zd", nargs);
        return NULL;
    }
    Arr mu, S;
    double level;
    if (get_arr(&h, args[0], &mu, "mu", 3, -1, 0) < 0 || get_arr(&h, args[1], &S, "Sigma", 3, 3, 0) < 0
            || get_double(&h, args[2], &level, "level") < 0) {
        release_all(&h);
        return NULL;
    }
    double m0 = VE(mu, 0), m1 = VE(mu, 1), m2 = VE(mu, 2);
    double s[9], r[6];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            s[3 * i + j] = EL(S, i, j);
    release_all(&h);
    return projection_tuple(r, project(m0, m1, m2, s, level, r));
}

PyDoc_STRVAR(wrench_output_doc,
"wrench_output(f, P_f, kappa, level, force, torque | None, cov) -> contact_projection's tuple\n\n"
"MomentumEstimator._output in one call: force = f[:3], torque = f[3:6] (n_ext = 6), cov = kappa *\n"
"P_f (a copy when kappa is 1), and the contact projection of N(force, cov[:3, :3]) at level.");

static PyObject *
wrench_output(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    Hold h = {.n = 0, .func = "wrench_output"};
    if (nargs != 7) {
        PyErr_Format(PyExc_TypeError, "wrench_output: expected 7 arguments, got %zd", nargs);
        return NULL;
    }
    int six = args[5] != Py_None;
    Py_ssize_t n = six ? 6 : 3;
    Arr f, P, force, torque, cov;
    double kappa, level;
    if (get_arr(&h, args[0], &f, "f", n, -1, 0) < 0 || get_arr(&h, args[1], &P, "P_f", n, n, 0) < 0
            || get_double(&h, args[2], &kappa, "kappa") < 0 || get_double(&h, args[3], &level, "level") < 0
            || get_arr(&h, args[4], &force, "force", 3, -1, 1) < 0
            || (six && get_arr(&h, args[5], &torque, "torque", 3, -1, 1) < 0)
            || get_arr(&h, args[6], &cov, "cov", n, n, 1) < 0) {
        release_all(&h);
        return NULL;
    }
    for (int i = 0; i < 3; i++) {
        VE(force, i) = VE(f, i);
        if (six)
            VE(torque, i) = VE(f, 3 + i);
    }
    for (Py_ssize_t i = 0; i < n; i++)
        for (Py_ssize_t j = 0; j < n; j++)
            EL(cov, i, j) = kappa == 1.0 ? EL(P, i, j) : EL(P, i, j) * kappa;     /* κ·Σ */
    double s[9], r[6];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            s[3 * i + j] = EL(cov, i, j);
    double m0 = VE(force, 0), m1 = VE(force, 1), m2 = VE(force, 2);
    release_all(&h);
    return projection_tuple(r, project(m0, m1, m2, s, level, r));
}

PyDoc_STRVAR(prefix_product3_doc,
"prefix_product3(E, out): out[k] = E[0] E[1] ... E[k] for E, out of shape (n, 9), each row a\n"
"row-major 3x3 matrix (out may be E). fbg_shape._prefix_product: the same products in sequence\n"
"(the reference pairs them as a Hillis-Steele scan: equal to round-off).");

static PyObject *
prefix_product3(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    Hold h = {.n = 0, .func = "prefix_product3"};
    if (nargs != 2) {
        PyErr_Format(PyExc_TypeError, "prefix_product3: expected 2 arguments, got %zd", nargs);
        return NULL;
    }
    Arr E, O;
    if (get_arr(&h, args[0], &E, "E", -1, 9, 0) < 0) {
        release_all(&h);
        return NULL;
    }
    Py_ssize_t n = E.view.shape[0];
    if (get_arr(&h, args[1], &O, "out", n, 9, 1) < 0) {
        release_all(&h);
        return NULL;
    }
    double acc[9], e[9], t[9];
    for (Py_ssize_t k = 0; k < n; k++) {
        for (int i = 0; i < 9; i++)
            e[i] = EL(E, k, i);
        if (k == 0) {
            memcpy(acc, e, sizeof acc);
        } else {
            for (int i = 0; i < 3; i++)
                for (int j = 0; j < 3; j++)
                    t[3 * i + j] = acc[3 * i] * e[j] + acc[3 * i + 1] * e[3 + j] + acc[3 * i + 2] * e[6 + j];
            memcpy(acc, t, sizeof acc);
        }
        for (int i = 0; i < 9; i++)
            EL(O, k, i) = acc[i];
    }
    release_all(&h);
    Py_RETURN_NONE;
}

/* a, b, c of exp(ω̂) = I + a ω̂ + b ω̂² and ∫₀¹ exp(τω̂) dτ e3 = e3 + b ω̂ e3 + c ω̂² e3 for θ² = t2,
   in the regime fbg_shape picks for the whole stack from its largest θ² (t2max): the series to θ⁴
   below θ² = 0.01 (ExpWorkspace), to θ⁶ below 0.09 (_coeffs), else the closed forms (θ < 1e-4:
   two terms) — the same operations in the same order as the numpy code */
static void
exp_coeffs(double t2, double t2max, double *a, double *b, double *c)
{
    if (t2max < 0.01) {
        *a = (t2 * (1.0 / 120.0) + (-1.0 / 6.0)) * t2 + 1.0;
        *b = (t2 * (1.0 / 720.0) + (-1.0 / 24.0)) * t2 + 0.5;
        *c = (t2 * (1.0 / 5040.0) + (-1.0 / 120.0)) * t2 + 1.0 / 6.0;
    } else if (t2max < 0.09) {
        *a = (((t2 * (-1.0 / 5040.0)) + 1.0 / 120.0) * t2 - 1.0 / 6.0) * t2 + 1.0;
        *b = (((t2 * (-1.0 / 40320.0)) + 1.0 / 720.0) * t2 - 1.0 / 24.0) * t2 + 0.5;
        *c = (((t2 * (-1.0 / 362880.0)) + 1.0 / 5040.0) * t2 - 1.0 / 120.0) * t2 + 1.0 / 6.0;
    } else {
        double th = sqrt(t2);
        if (th < 1e-4) {
            *a = 1.0 - t2 / 6.0;
            *b = 0.5 - t2 / 24.0;
            *c = 1.0 / 6.0 - t2 / 120.0;
        } else {
            double sn = sin(th), cs = cos(th);
            *a = sn / th;
            *b = (1.0 - cs) / (th * th);
            *c = (th - sn) / (th * th * th);
        }
    }
}

PyDoc_STRVAR(shape_integrate_doc,
"shape_integrate(kappa_mid, h, w, E, R, dr, r): FbgShape.integrate after κ is interpolated, eqs.\n"
"(15)-(16): w_j = h_j κ_j (M, 2); E[j+1] = exp(ŵ_j) with E[0] = I (M+1, 9, row-major 3x3);\n"
"R[k] = E[0] ... E[k]; dr_j = R_j h_j (b w_y, -b w_x, 1 - c θ²) (M, 3); r[k+1] = Σ_{j<=k} dr_j\n"
"((M+1, 3), r[0] kept). The reference is the numpy path of FbgShape.integrate (equal to round-off).");

static PyObject *
shape_integrate(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    Hold h = {.n = 0, .func = "shape_integrate"};
    if (nargs != 7) {
        PyErr_Format(PyExc_TypeError, "shape_integrate: expected 7 arguments, got %zd", nargs);
        return NULL;
    }
    Arr K, H, W, E, R, D, P;
    if (get_arr(&h, args[0], &K, "kappa_mid", -1, 2, 0) < 0) {
        release_all(&h);
        return NULL;
    }
    Py_ssize_t M = K.view.shape[0];
    if (get_arr(&h, args[1], &H, "h", M, -1, 0) < 0 || get_arr(&h, args[2], &W, "w", M, 2, 1) < 0
            || get_arr(&h, args[3], &E, "E", M + 1, 9, 1) < 0
            || get_arr(&h, args[4], &R, "R", M + 1, 9, 1) < 0
            || get_arr(&h, args[5], &D, "dr", M, 3, 1) < 0
            || get_arr(&h, args[6], &P, "r", M + 1, 3, 1) < 0) {
        release_all(&h);
        return NULL;
    }
    double t2max = 0.0;
    for (Py_ssize_t j = 0; j < M; j++) {
        double hj = VE(H, j);
        double wx = EL(K, j, 0) * hj, wy = EL(K, j, 1) * hj;
        EL(W, j, 0) = wx;
        EL(W, j, 1) = wy;
        double t2 = wx * wx + wy * wy;
        if (t2 > t2max)
            t2max = t2;
    }
    static const double I9[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
    double acc[9], e[9], t[9];
    memcpy(acc, I9, sizeof acc);
    for (int i = 0; i < 9; i++) {
        EL(E, 0, i) = I9[i];
        EL(R, 0, i) = I9[i];
    }
    double px = 0.0, py = 0.0, pz = 0.0;
    for (Py_ssize_t j = 0; j < M; j++) {
        double wx = EL(W, j, 0), wy = EL(W, j, 1), hj = VE(H, j);
        double t2 = wx * wx + wy * wy, a, b, c;
        exp_coeffs(t2, t2max, &a, &b, &c);
        double bxx = b * (wx * wx), bxy = b * (wx * wy), byy = b * (wy * wy);
        double ax = a * wx, ay = a * wy;
        /* dr_j = R_j dl_j with R_j the product so far (before this step's exp) */
        double l0 = hj * (wy * b), l1 = hj * -(wx * b), l2 = hj * (1.0 - c * t2);
        double d0 = (acc[0] * l0 + acc[1] * l1) + acc[2] * l2;
        double d1 = (acc[3] * l0 + acc[4] * l1) + acc[5] * l2;
        double d2 = (acc[6] * l0 + acc[7] * l1) + acc[8] * l2;
        EL(D, j, 0) = d0;
        EL(D, j, 1) = d1;
        EL(D, j, 2) = d2;
        px += d0;
        py += d1;
        pz += d2;
        EL(P, j + 1, 0) = px;
        EL(P, j + 1, 1) = py;
        EL(P, j + 1, 2) = pz;
        e[0] = 1.0 + -byy;          e[1] = bxy;          e[2] = ay;
        e[3] = bxy;                 e[4] = 1.0 + -bxx;   e[5] = -ax;
        e[6] = -ay;                 e[7] = ax;           e[8] = 1.0 + (-bxx + -byy);
        for (int i = 0; i < 9; i++)
            EL(E, j + 1, i) = e[i];
        for (int i = 0; i < 3; i++)
            for (int k = 0; k < 3; k++)
                t[3 * i + k] = acc[3 * i] * e[k] + acc[3 * i + 1] * e[3 + k] + acc[3 * i + 2] * e[6 + k];
        memcpy(acc, t, sizeof acc);
        for (int i = 0; i < 9; i++)
            EL(R, j + 1, i) = acc[i];
    }
    release_all(&h);
    Py_RETURN_NONE;
}

PyDoc_STRVAR(rigid_chain_doc,
"rigid_chain(theta, ell, ell0, half, H, Rmid, t3, d, p, dp, A3): the geometry of the rigid-link\n"
"FBG model, eqs. (3), (13): half = θ/2 (n, 2); H_i = exp(half_i^) (n, 9, row-major 3x3);\n"
"R_mid,i = H_1 (H_1 H_2) ... (H_{i-1} H_i); t3_i = R_mid,i H_i e3; d_i = ℓ_i t3_i; p_0 kept,\n"
"p_{i+1} = Σ_{j<=i} d_j + ℓ0 e3; dp_i = p_n - p_i; A3_i = [R_mid,i e_x × dp_i, R_mid,i e_y × dp_i]\n"
"(n, 6). The reference is the numpy path of RigidLinkForceEstimator._solve (equal to round-off).");

static PyObject *
rigid_chain(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    Hold h = {.n = 0, .func = "rigid_chain"};
    if (nargs != 11) {
        PyErr_Format(PyExc_TypeError, "rigid_chain: expected 11 arguments, got %zd", nargs);
        return NULL;
    }
    double ell0 = PyFloat_AsDouble(args[2]);
    if (ell0 == -1.0 && PyErr_Occurred())
        return NULL;
    Arr Th, L, Hf, Hm, Rm, T3, D, P, DP, A;
    if (get_arr(&h, args[0], &Th, "theta", -1, 2, 0) < 0) {
        release_all(&h);
        return NULL;
    }
    Py_ssize_t n = Th.view.shape[0];
    if (n < 1) {
        release_all(&h);
        PyErr_SetString(PyExc_ValueError, "rigid_chain: theta must have at least one row");
        return NULL;
    }
    if (get_arr(&h, args[1], &L, "ell", n, -1, 0) < 0 || get_arr(&h, args[3], &Hf, "half", n, 2, 1) < 0
            || get_arr(&h, args[4], &Hm, "H", n, 9, 1) < 0
            || get_arr(&h, args[5], &Rm, "Rmid", n, 9, 1) < 0
            || get_arr(&h, args[6], &T3, "t3", n, 3, 1) < 0
            || get_arr(&h, args[7], &D, "d", n, 3, 1) < 0
            || get_arr(&h, args[8], &P, "p", n + 1, 3, 1) < 0
            || get_arr(&h, args[9], &DP, "dp", n, 3, 1) < 0
            || get_arr(&h, args[10], &A, "A3", n, 6, 1) < 0) {
        release_all(&h);
        return NULL;
    }
    double t2max = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double wx = EL(Th, i, 0) * 0.5, wy = EL(Th, i, 1) * 0.5;
        EL(Hf, i, 0) = wx;
        EL(Hf, i, 1) = wy;
        double t2 = wx * wx + wy * wy;
        if (t2 > t2max)
            t2max = t2;
    }
    double acc[9], prev[9], e[9], g[9], t[9];
    double px = 0.0, py = 0.0, pz = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double wx = EL(Hf, i, 0), wy = EL(Hf, i, 1);
        double t2 = wx * wx + wy * wy, a, b, c;
        exp_coeffs(t2, t2max, &a, &b, &c);
        double bxx = b * (wx * wx), bxy = b * (wx * wy), byy = b * (wy * wy);
        double ax = a * wx, ay = a * wy;
        e[0] = 1.0 + -byy;          e[1] = bxy;          e[2] = ay;
        e[3] = bxy;                 e[4] = 1.0 + -bxx;   e[5] = -ax;
        e[6] = -ay;                 e[7] = ax;           e[8] = 1.0 + (-bxx + -byy);
        for (int k = 0; k < 9; k++)
            EL(Hm, i, k) = e[k];
        if (i == 0) {                                    /* G_1 = H_1 */
            memcpy(acc, e, sizeof acc);
        } else {                                         /* G_i = H_{i-1} H_i; R_mid,i = R_mid,i-1 G_i */
            for (int r = 0; r < 3; r++)
                for (int k = 0; k < 3; k++)
                    g[3 * r + k] = prev[3 * r] * e[k] + prev[3 * r + 1] * e[3 + k] + prev[3 * r + 2] * e[6 + k];
            for (int r = 0; r < 3; r++)
                for (int k = 0; k < 3; k++)
                    t[3 * r + k] = acc[3 * r] * g[k] + acc[3 * r + 1] * g[3 + k] + acc[3 * r + 2] * g[6 + k];
            memcpy(acc, t, sizeof acc);
        }
        memcpy(prev, e, sizeof prev);
        for (int k = 0; k < 9; k++)
            EL(Rm, i, k) = acc[k];
        double l = VE(L, i);
        double t0 = (acc[0] * e[2] + acc[1] * e[5]) + acc[2] * e[8];
        double t1 = (acc[3] * e[2] + acc[4] * e[5]) + acc[5] * e[8];
        double tz = (acc[6] * e[2] + acc[7] * e[5]) + acc[8] * e[8];
        EL(T3, i, 0) = t0;
        EL(T3, i, 1) = t1;
        EL(T3, i, 2) = tz;
        double d0 = t0 * l, d1 = t1 * l, d2 = tz * l;
        EL(D, i, 0) = d0;
        EL(D, i, 1) = d1;
        EL(D, i, 2) = d2;
        px += d0;
        py += d1;
        pz += d2;
        EL(P, i + 1, 0) = px;
        EL(P, i + 1, 1) = py;
        EL(P, i + 1, 2) = pz + ell0;
    }
    double tx = EL(P, n, 0), ty = EL(P, n, 1), tzp = EL(P, n, 2);
    for (Py_ssize_t i = 0; i < n; i++) {
        double q0 = tx - EL(P, i, 0), q1 = ty - EL(P, i, 1), q2 = tzp - EL(P, i, 2);
        EL(DP, i, 0) = q0;
        EL(DP, i, 1) = q1;
        EL(DP, i, 2) = q2;
        for (int cc = 0; cc < 2; cc++) {                 /* (R_mid,i e_c) × Δp_i */
            double r0 = EL(Rm, i, cc), r1 = EL(Rm, i, 3 + cc), r2 = EL(Rm, i, 6 + cc);
            EL(A, i, 3 * cc + 0) = r1 * q2 - r2 * q1;
            EL(A, i, 3 * cc + 1) = r2 * q0 - r0 * q2;
            EL(A, i, 3 * cc + 2) = r0 * q1 - r1 * q0;
        }
    }
    release_all(&h);
    Py_RETURN_NONE;
}

PyDoc_STRVAR(quasi_static_terms_doc,
"quasi_static_terms(stacked, p_ext, g, J, dm_k, sqrt_eps, level, tc, tau_ext, Gamma_pinv, F, S,\n"
"                   Sigma_F) -> (stat, dyn) | None | False\n\n"
"QuasiStaticEstimator._terms (eqs. 2-14) after N(q) = g and the TCP Jacobian J (6x7, J_LWA):\n"
"tc = stacked [p; 1] = [tau_act; delta_fric/3], delta_fric clamped at 0; tau_ext = g - tau_act (2);\n"
"Gamma^T = J[:3]; Gamma_pinv = (Gamma^T Gamma + eps I)^-1 Gamma^T by Cholesky, eps = sqrt_eps^2\n"
"(4); F = Gamma_pinv tau_ext (4); S[s] = (delta_fric/3 + dm_k[s])^2 (8); Sigma_F[s] (2x9, each row\n"
"a row-major 3x3) = Gamma_pinv diag(S[s]) Gamma_pinv^T (9); stat, dyn: contact_projection's tuples\n"
"of N(F, Sigma_F[s]) at level (10-14). None: the 3x3 matrix is not positive definite (dposv's\n"
"info > 0); False: F not finite. The reference is the numpy path (equal to round-off).");

static PyObject *
quasi_static_terms(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    Hold h = {.n = 0, .func = "quasi_static_terms"};
    if (nargs != 13) {
        PyErr_Format(PyExc_TypeError, "quasi_static_terms: expected 13 arguments, got %zd", nargs);
        return NULL;
    }
    Arr St, Pe, Gv, J, Dm, Tc, Te, X, Fo, So, Sf;
    double se, level;
    if (get_arr(&h, args[1], &Pe, "p_ext", -1, -1, 0) < 0) {
        release_all(&h);
        return NULL;
    }
    Py_ssize_t m = Pe.view.shape[0];
    if (get_arr(&h, args[0], &St, "stacked", 14, m, 0) < 0 || get_arr(&h, args[2], &Gv, "g", 7, -1, 0) < 0
            || get_arr(&h, args[3], &J, "J", 6, 7, 0) < 0 || get_arr(&h, args[4], &Dm, "dm_k", 2, 7, 0) < 0
            || get_double(&h, args[5], &se, "sqrt_eps") < 0 || get_double(&h, args[6], &level, "level") < 0
            || get_arr(&h, args[7], &Tc, "tc", 14, -1, 1) < 0
            || get_arr(&h, args[8], &Te, "tau_ext", 7, -1, 1) < 0
            || get_arr(&h, args[9], &X, "Gamma_pinv", 3, 7, 1) < 0
            || get_arr(&h, args[10], &Fo, "F", 3, -1, 1) < 0 || get_arr(&h, args[11], &So, "S", 2, 7, 1) < 0
            || get_arr(&h, args[12], &Sf, "Sigma_F", 2, 9, 1) < 0) {
        release_all(&h);
        return NULL;
    }
    double tc[14], te[7], gt[21], Gm[9], L[9], dinv[3];
    for (int i = 0; i < 14; i++) {                          /* [τ_act; δ_fric/3] = stacked [p; 1] */
        double acc = 0.0;
        for (Py_ssize_t j = 0; j < m; j++)
            acc += EL(St, i, j) * VE(Pe, j);
        tc[i] = acc;
    }
    for (int i = 7; i < 14; i++)
        if (tc[i] < 0.0)                                    /* δ_fric ≥ 0 (NaN kept) */
            tc[i] = 0.0;
    for (int i = 0; i < 14; i++)
        VE(Tc, i) = tc[i];
    for (int i = 0; i < 7; i++) {
        te[i] = VE(Gv, i) - tc[i];                          /* τ̂_ext = N(q) − τ_act       (2) */
        VE(Te, i) = te[i];
    }
    for (int r = 0; r < 3; r++)                             /* Γᵀ = J_LWA,trans            (3) */
        for (int k = 0; k < 7; k++)
            gt[7 * r + k] = EL(J, r, k);
    double eps = se * se;
    for (int r = 0; r < 3; r++)                             /* ΓᵀΓ + εI */
        for (int c = 0; c < 3; c++) {
            double acc = 0.0;
            for (int k = 0; k < 7; k++)
                acc += gt[7 * r + k] * gt[7 * c + k];
            Gm[3 * r + c] = r == c ? acc + eps : acc;
        }
    if (cholesky(Gm, L, dinv, 3) < 0) {
        release_all(&h);
        Py_RETURN_NONE;
    }
    cholesky_solve(L, dinv, gt, 3, 7);                      /* Γ_r⁺ = (ΓᵀΓ + εI)⁻¹Γᵀ      (4) */
    double f[3];
    for (int r = 0; r < 3; r++) {
        double acc = 0.0;
        for (int k = 0; k < 7; k++) {
            EL(X, r, k) = gt[7 * r + k];
            acc += gt[7 * r + k] * te[k];
        }
        f[r] = acc;                                         /* F̂ = Γ_r⁺ τ̂_ext            (4) */
        VE(Fo, r) = acc;
    }
    double sig[2][9];
    for (int s = 0; s < 2; s++) {
        double w[7];
        for (int k = 0; k < 7; k++) {
            double v = tc[7 + k] + EL(Dm, s, k);            /* (δ_fric + δ_model,⋆)/3 */
            w[k] = v * v;                                   /* diag Σ_⋆                   (8) */
            EL(So, s, k) = w[k];
        }
        for (int r = 0; r < 3; r++)                         /* Γ_r⁺ Σ_⋆ Γ_r⁺ᵀ             (9) */
            for (int c = 0; c < 3; c++) {
                double acc = 0.0;
                for (int k = 0; k < 7; k++)
                    acc += gt[7 * r + k] * w[k] * gt[7 * c + k];
                sig[s][3 * r + c] = acc;
                EL(Sf, s, 3 * r + c) = acc;
            }
    }
    release_all(&h);
    if (!isfinite(f[0] + f[1] + f[2]))
        Py_RETURN_FALSE;
    double r0[6], r1[6];
    int n0 = project(f[0], f[1], f[2], sig[0], level, r0);
    int n1 = project(f[0], f[1], f[2], sig[1], level, r1);
    PyObject *a = projection_tuple(r0, n0), *b = a ? projection_tuple(r1, n1) : NULL;
    if (b == NULL) {
        Py_XDECREF(a);
        return NULL;
    }
    PyObject *out = PyTuple_Pack(2, a, b);
    Py_DECREF(a);
    Py_DECREF(b);
    return out;
}

PyDoc_STRVAR(pin_doc,
"pin(array) -> Pinned: the array's buffer acquired once, for the kernels' argument tuples (the\n"
"kernels read a Pinned as the array itself, without acquiring its buffer per call).");

static PyObject *
pin(PyObject *module, PyObject *obj)
{
    (void)module;
    Pinned *p = PyObject_New(Pinned, &PinnedType);
    if (p == NULL)
        return NULL;
    p->writable = 1;
    if (PyObject_GetBuffer(obj, &p->view, PyBUF_STRIDES | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
        PyErr_Clear();
        p->writable = 0;
        if (PyObject_GetBuffer(obj, &p->view, PyBUF_STRIDES | PyBUF_FORMAT) < 0) {
            p->view.obj = NULL;
            Py_DECREF(p);            /* (dealloc releases nothing: view.obj is NULL) */
            return NULL;
        }
    }
    return (PyObject *)p;
}

/* --------------------------------------------------------------------------------------------- */
static PyMethodDef momentum_methods[] = {
    {"speed_variance", (PyCFunction)(void (*)(void))speed_variance, METH_FASTCALL, speed_variance_doc},
    {"copy_pairs", (PyCFunction)(void (*)(void))copy_pairs, METH_FASTCALL, copy_pairs_doc},
    {"contact_projection", (PyCFunction)(void (*)(void))contact_projection, METH_FASTCALL,
     contact_projection_doc},
    {"wrench_output", (PyCFunction)(void (*)(void))wrench_output, METH_FASTCALL, wrench_output_doc},
    {"prefix_product3", (PyCFunction)(void (*)(void))prefix_product3, METH_FASTCALL,
     prefix_product3_doc},
    {"shape_integrate", (PyCFunction)(void (*)(void))shape_integrate, METH_FASTCALL,
     shape_integrate_doc},
    {"rigid_chain", (PyCFunction)(void (*)(void))rigid_chain, METH_FASTCALL, rigid_chain_doc},
    {"quasi_static_terms", (PyCFunction)(void (*)(void))quasi_static_terms, METH_FASTCALL,
     quasi_static_terms_doc},
    {"pin", pin, METH_O, pin_doc},
    {"rigid_terms", (PyCFunction)(void (*)(void))rigid_terms, METH_FASTCALL, rigid_terms_doc},
    {"kalman_advance", (PyCFunction)(void (*)(void))kalman_advance, METH_FASTCALL, kalman_advance_doc},
    {"gmo_advance", (PyCFunction)(void (*)(void))gmo_advance, METH_FASTCALL, gmo_advance_doc},
    {"gauss_markov_coefficients", py_gauss_markov_coefficients, METH_VARARGS,
     gauss_markov_coefficients_doc},
    {NULL, NULL, 0, NULL},
};

static int
momentum_exec(PyObject *m)
{
    if (PyType_Ready(&PinnedType) < 0)
        return -1;
    Py_INCREF(&PinnedType);
    if (PyModule_AddObject(m, "Pinned", (PyObject *)&PinnedType) < 0) {
        Py_DECREF(&PinnedType);
        return -1;
    }
    return 0;
}

static PyModuleDef_Slot momentum_slots[] = {
    {Py_mod_exec, momentum_exec},
    {0, NULL},
};

static struct PyModuleDef momentum_module = {
    .m_base = PyModuleDef_HEAD_INIT,
    .m_name = "_momentum",
    .m_doc = "Compiled kernels of the momentum estimators (see estimators/kalman.py, the numpy "
             "reference).",
    .m_size = 0,
    .m_methods = momentum_methods,
    .m_slots = momentum_slots,
};

PyMODINIT_FUNC
PyInit__momentum(void)
{
    gm_series_init();
    return PyModuleDef_Init(&momentum_module);
}
