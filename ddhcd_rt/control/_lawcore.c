/* The control law's per-sample path, compiled (ddhcd_rt/control/law.py, Controller._core
 * and Controller.plan): one step is the matrix-vector product out = M w, then the
 * scalar part (saturation, integral action with anti-windup, the two-bit delta-sigma
 * modulators). The pure-Python law in law.py is the reference: this does the same
 * arithmetic in the same order, except that the products' sums run j = 0 .. n_w - 1
 * over M's nonzero entries alone (numpy's BLAS may sum in another order: the two agree
 * to rounding, and the decisions agree unless a modulator sits within rounding of a
 * quantiser threshold). M is kept sparse, by rows: four fifths of it are zeros (the
 * decision histories are delay lines, each row of them a single one), so a step
 * multiplies ~310 entries, not ~1700.
 *
 * Plain C and the CPython API only (no JIT: loadable under systemd's
 * MemoryDenyWriteExecute=yes); built by pip at install (setup.py), optional: without a
 * compiler the package installs and runs the pure-Python law.
 *
 * Per sample k the law needs four numbers that depend on k alone: the position
 * reference r(k) (m), the servo form's offset plus its start bias c(k) (two fractions),
 * the rod pressure's reference (Pa). Python computes them ahead (Controller.prefetch)
 * into a ring of RING rows, kt[k % RING] = k marking a row valid; a step or a plan that
 * finds a row missing returns its sample k (an int) and Python fills it and calls again.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

/* the interface's version: law.py refuses a module of another (another build) */
#define LAWCORE_ABI 2
/* the longest plan (samples); the wire carries 8 */
#define PLAN_MAX 64

typedef struct {
    PyObject_HEAD
    int rows, nw, np_, io, iy, iv, ixi, iub, has_ff;
    Py_ssize_t ring;
    double nm0, nm1, nm3;
    int *rp;        /* rows + 1: row i's entries are rp[i] .. rp[i + 1] - 1 */
    int *cj;        /* each entry's column, ascending within a row */
    double *cv;     /* each entry's value (nonzero) */
    double *out;    /* rows: the product */
    double *wp;     /* nw: the plan's own work vector */
    Py_buffer kt;   /* int64[ring]: the sample of each row */
    Py_buffer kv;   /* float64[ring][4]: r, c0, c1, p_rod_ref */
    int have_kt, have_kv;
} CoreObject;

static void Core_dealloc(CoreObject *s) {
    PyMem_Free(s->rp);
    PyMem_Free(s->cj);
    PyMem_Free(s->cv);
    PyMem_Free(s->out);
    PyMem_Free(s->wp);
    if (s->have_kt) PyBuffer_Release(&s->kt);
    if (s->have_kv) PyBuffer_Release(&s->kv);
    Py_TYPE(s)->tp_free((PyObject *)s);
}

static int Core_init(CoreObject *s, PyObject *args, PyObject *kw) {
    static char *names[] = {"M", "kt", "kv", "n_p", "io", "iy", "iv", "ixi", "iub",
                            "nm0", "nm1", "nm3", "has_ff", NULL};
    PyObject *Mo, *kto, *kvo;
    int np_, io, iy, iv, ixi, iub, has_ff;
    double nm0, nm1, nm3;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOiiiiiidddp", names, &Mo, &kto, &kvo,
                                     &np_, &io, &iy, &iv, &ixi, &iub, &nm0, &nm1, &nm3,
                                     &has_ff))
        return -1;
    Py_buffer mb;
    if (PyObject_GetBuffer(Mo, &mb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_ND) < 0)
        return -1;
    if (mb.ndim != 2 || strcmp(mb.format, "d") != 0) {
        PyBuffer_Release(&mb);
        PyErr_SetString(PyExc_ValueError, "M: a C-contiguous float64 matrix");
        return -1;
    }
    int rows = (int)mb.shape[0], nw = (int)mb.shape[1];
    if (rows != io + nw || np_ < 4 || np_ + 2 != io || iy + 3 > nw || iub + 2 > nw ||
        iv + 2 > nw || ixi + 2 > nw || iv < 0 || ixi < 0 || iy < 0 || iub < 0) {
        PyBuffer_Release(&mb);
        PyErr_SetString(PyExc_ValueError, "M: not the law's layout");
        return -1;
    }
    const double *src = (const double *)mb.buf;   /* row major in, its nonzeros kept */
    size_t nnz = 0;
    for (size_t e = 0; e < (size_t)rows * (size_t)nw; e++) nnz += src[e] != 0.0;
    PyMem_Free(s->rp);   /* __init__ called again: the new matrix replaces the old */
    PyMem_Free(s->cj);
    PyMem_Free(s->cv);
    PyMem_Free(s->out);
    PyMem_Free(s->wp);
    s->rp = PyMem_Malloc(sizeof(int) * (size_t)(rows + 1));
    s->cj = PyMem_Malloc(sizeof(int) * (nnz ? nnz : 1));
    s->cv = PyMem_Malloc(sizeof(double) * (nnz ? nnz : 1));
    s->out = PyMem_Malloc(sizeof(double) * (size_t)rows);
    s->wp = PyMem_Malloc(sizeof(double) * (size_t)nw);
    if (!s->rp || !s->cj || !s->cv || !s->out || !s->wp) {
        PyBuffer_Release(&mb);
        PyErr_NoMemory();
        return -1;
    }
    int e = 0;
    for (int i = 0; i < rows; i++) {
        s->rp[i] = e;
        for (int j = 0; j < nw; j++) {
            double v = src[(size_t)i * nw + j];
            if (v != 0.0) {
                s->cj[e] = j;
                s->cv[e++] = v;
            }
        }
    }
    s->rp[rows] = e;
    PyBuffer_Release(&mb);
    if (s->have_kt) PyBuffer_Release(&s->kt);
    if (s->have_kv) PyBuffer_Release(&s->kv);
    s->have_kt = s->have_kv = 0;
    if (PyObject_GetBuffer(kto, &s->kt, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0)
        return -1;
    s->have_kt = 1;
    if (PyObject_GetBuffer(kvo, &s->kv, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0)
        return -1;
    s->have_kv = 1;
    if (strcmp(s->kt.format, "q") != 0 && strcmp(s->kt.format, "l") != 0) {
        PyErr_SetString(PyExc_ValueError, "kt: int64");
        return -1;
    }
    if (s->kt.itemsize != 8 || strcmp(s->kv.format, "d") != 0 ||
        s->kv.len != 4 * s->kt.len || s->kt.len == 0) {
        PyErr_SetString(PyExc_ValueError, "kt: int64[n], kv: float64[n][4]");
        return -1;
    }
    s->ring = s->kt.len / 8;
    s->rows = rows; s->nw = nw; s->np_ = np_; s->io = io; s->iy = iy; s->iv = iv;
    s->ixi = ixi; s->iub = iub; s->nm0 = nm0; s->nm1 = nm1; s->nm3 = nm3;
    s->has_ff = has_ff;
    return 0;
}

/* the row of sample k, or NULL if it is not filled */
static const double *row_of(CoreObject *s, long long k) {
    Py_ssize_t i = (Py_ssize_t)(((k % s->ring) + s->ring) % s->ring);
    if (((const int64_t *)s->kt.buf)[i] != k) return NULL;
    return (const double *)s->kv.buf + 4 * i;
}

typedef struct { int ub0, ub1, sat, h0, h1; double u0, u1, r; } StepOut;

/* one step of the law on w (n_w, in place) with the measurement (SI) of sample k;
 * 0: done (res filled, xp the estimate if not NULL), 1: a non-finite value (w's
 * measurement slots written, nothing else changed, as the Python law does). hold: the
 * drive holds (Controller.track): u = 0 into the modulators, the integrators as they
 * were, the decisions idle */
static int step1(CoreObject *s, double *w, double y0, double y1, double y2,
                 const double *row, double m0, double m1, int hold, double *xp,
                 StepOut *res) {
    double r = row[0];
    if (!(isfinite(y0) && isfinite(y1) && isfinite(y2) && isfinite(r))) return 1;
    const int nw = s->nw, iy = s->iy;
    w[iy] = y0 / s->nm0;
    w[iy + 1] = y1 / s->nm1;
    w[iy + 2] = y2 / s->nm3;
    /* out = M w over M's nonzeros: each out[i] sums its terms j = 0 .. n_w - 1 in
     * order (a zero entry adds nothing) */
    double *out = s->out;
    const int rows = s->rows;
    const int *rp = s->rp, *cj = s->cj;
    const double *cv = s->cv;
    for (int i = 0; i < rows; i++) {
        double acc = 0.0;
        for (int q = rp[i]; q < rp[i + 1]; q++) acc += cv[q] * w[cj[q]];
        out[i] = acc;
    }
    const int np_ = s->np_;
    double r0 = out[np_], r1 = out[np_ + 1];
    if (s->has_ff) {
        r0 += row[1];
        r1 += row[2];
    }
    if (!(isfinite(r0) && isfinite(r1))) return 1;
    double u0 = r0 > m0 ? m0 : (r0 < -m0 ? -m0 : r0);
    double u1 = r1 > m1 ? m1 : (r1 < -m1 ? -m1 : r1);
    double *wn = out + s->io;
    const int iv = s->iv, ixi = s->ixi, iub = s->iub;
    int sat = 0;
    if (hold) {
        u0 = u1 = 0.0;
    } else if (u0 != r0 || u1 != r1) {
        sat = 1;   /* integral action frozen while a fraction saturates */
    } else {
        wn[ixi] += r / s->nm3 - out[3];
        wn[ixi + 1] += row[3] / s->nm1 - out[1];
    }
    double v0 = wn[iv] + u0, v1 = wn[iv + 1] + u1;
    int ub0 = hold ? 0 : (v0 >= 0.5 ? 1 : (v0 <= -0.5 ? -1 : 0));
    int ub1 = hold ? 0 : (v1 >= 0.5 ? 1 : (v1 <= -0.5 ? -1 : 0));
    res->h0 = (int)w[iub];
    res->h1 = (int)w[iub + 1];
    wn[iv] = v0;
    wn[iv + 1] = v1;
    wn[iub] = (double)ub0;
    wn[iub + 1] = (double)ub1;
    if (xp) memcpy(xp, out, sizeof(double) * (size_t)np_);
    memcpy(w, wn, sizeof(double) * (size_t)nw);
    res->ub0 = ub0; res->ub1 = ub1; res->sat = sat;
    res->u0 = u0; res->u1 = u1; res->r = r;
    return 0;
}

static int get_vec(PyObject *o, Py_buffer *b, Py_ssize_t n, const char *what) {
    if (PyObject_GetBuffer(o, b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0)
        return -1;
    if (strcmp(b->format, "d") != 0 || b->len != (Py_ssize_t)sizeof(double) * n) {
        PyBuffer_Release(b);
        PyErr_Format(PyExc_ValueError, "%s: float64[%zd]", what, n);
        return -1;
    }
    return 0;
}

/* step(w, xp, k, y0, y1, y2, m0, m1, hold) -> (ub0, ub1, u0, u1, saturated, h0, h1,
 * r), None (a non-finite value) or k (its row is missing) */
static PyObject *Core_step(CoreObject *s, PyObject *const *a, Py_ssize_t n) {
    if (n != 9) {
        PyErr_SetString(PyExc_TypeError, "step(w, xp, k, y0, y1, y2, m0, m1, hold)");
        return NULL;
    }
    int hold = PyObject_IsTrue(a[8]);
    if (hold < 0) return NULL;
    long long k = PyLong_AsLongLong(a[2]);
    double y0 = PyFloat_AsDouble(a[3]), y1 = PyFloat_AsDouble(a[4]),
           y2 = PyFloat_AsDouble(a[5]), m0 = PyFloat_AsDouble(a[6]),
           m1 = PyFloat_AsDouble(a[7]);
    if (PyErr_Occurred()) return NULL;
    const double *row = row_of(s, k);
    if (!row) return PyLong_FromLongLong(k);
    Py_buffer wb, xb;
    if (get_vec(a[0], &wb, s->nw, "w") < 0) return NULL;
    if (get_vec(a[1], &xb, s->np_, "xp") < 0) {
        PyBuffer_Release(&wb);
        return NULL;
    }
    StepOut r;
    int bad = step1(s, (double *)wb.buf, y0, y1, y2, row, m0, m1, hold, (double *)xb.buf,
                    &r);
    PyBuffer_Release(&wb);
    PyBuffer_Release(&xb);
    if (bad) Py_RETURN_NONE;
    PyObject *t = PyTuple_New(8);   /* (not Py_BuildValue: no format to parse a sample) */
    if (!t) return NULL;
    PyObject *v[8] = {PyLong_FromLong(r.ub0), PyLong_FromLong(r.ub1), PyFloat_FromDouble(r.u0),
                      PyFloat_FromDouble(r.u1), PyLong_FromLong(r.sat), PyLong_FromLong(r.h0),
                      PyLong_FromLong(r.h1), PyFloat_FromDouble(r.r)};
    for (int i = 0; i < 8; i++) {
        if (!v[i]) {
            for (int j = i + 1; j < 8; j++) Py_XDECREF(v[j]);
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, v[i]);
    }
    return t;
}

/* (ub0, ub1) as a new tuple; the modes are CPython's cached small ints */
static PyObject *pair(int a, int b) {
    PyObject *t = PyTuple_New(2);
    if (!t) return NULL;
    PyTuple_SET_ITEM(t, 0, PyLong_FromLong(a));
    PyTuple_SET_ITEM(t, 1, PyLong_FromLong(b));
    return t;
}

/* plan(w, k, n, m0, m1) -> [(ub0, ub1), ...]: after the step of sample k, the steps of
 * samples k + 1 .. k + n on the predicted measurements (the prior estimate's), on a copy
 * of w; shorter if a value is refused; or the sample whose row is missing (an int) */
static PyObject *Core_plan(CoreObject *s, PyObject *const *a, Py_ssize_t n) {
    if (n != 5) {
        PyErr_SetString(PyExc_TypeError, "plan(w, k, n, m0, m1)");
        return NULL;
    }
    long long k = PyLong_AsLongLong(a[1]);
    long steps = PyLong_AsLong(a[2]);
    double m0 = PyFloat_AsDouble(a[3]), m1 = PyFloat_AsDouble(a[4]);
    if (PyErr_Occurred()) return NULL;
    if (steps < 0 || steps > s->ring || steps > PLAN_MAX) {
        PyErr_SetString(PyExc_ValueError, "plan: n in 0 .. the ring's length (at most 64)");
        return NULL;
    }
    for (long j = 1; j <= steps; j++)
        if (!row_of(s, k + j)) return PyLong_FromLongLong(k + j);
    Py_buffer wb;
    if (get_vec(a[0], &wb, s->nw, "w") < 0) return NULL;
    double *w = s->wp;
    memcpy(w, wb.buf, sizeof(double) * (size_t)s->nw);
    PyBuffer_Release(&wb);
    int ub[2 * PLAN_MAX], got = 0;   /* the plan's modes, then one list of tuples */
    for (long j = 1; j <= steps; j++, got++) {
        StepOut r;
        double y0 = w[0] * s->nm0, y1 = w[1] * s->nm1, y2 = w[3] * s->nm3;
        if (step1(s, w, y0, y1, y2, row_of(s, k + j), m0, m1, 0, NULL, &r)) break;
        ub[2 * got] = r.ub0;
        ub[2 * got + 1] = r.ub1;
    }
    PyObject *out = PyList_New(got);
    if (!out) return NULL;
    for (int j = 0; j < got; j++) {
        PyObject *t = pair(ub[2 * j], ub[2 * j + 1]);
        if (!t) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, j, t);
    }
    return out;
}

static PyMethodDef Core_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Core_step, METH_FASTCALL,
     "step(w, xp, k, y0, y1, y2, m0, m1, hold): one step of the law (Controller._core)."},
    {"plan", (PyCFunction)(void (*)(void))Core_plan, METH_FASTCALL,
     "plan(w, k, n, m0, m1): the plan's n steps after the step of sample k."},
    {NULL, NULL, 0, NULL}};

static PyTypeObject CoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "ddhcd_rt.control._lawcore.Core",
    .tp_basicsize = sizeof(CoreObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The law's per-sample path for one gain set (law.py's Controller).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Core_init,
    .tp_dealloc = (destructor)Core_dealloc,
    .tp_methods = Core_methods,
};

static struct PyModuleDef lawcore_module = {
    PyModuleDef_HEAD_INIT, "_lawcore",
    "The control law's per-sample path, compiled (see ddhcd_rt/control/law.py).", -1,
    NULL};

PyMODINIT_FUNC PyInit__lawcore(void) {
    if (PyType_Ready(&CoreType) < 0) return NULL;
    PyObject *m = PyModule_Create(&lawcore_module);
    if (!m) return NULL;
    Py_INCREF(&CoreType);
    if (PyModule_AddObject(m, "Core", (PyObject *)&CoreType) < 0 ||
        PyModule_AddIntConstant(m, "ABI", LAWCORE_ABI) < 0) {
        Py_DECREF(&CoreType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
