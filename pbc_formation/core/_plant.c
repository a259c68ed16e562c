/* Batched WMR plant kernel: all RK4 sub-steps of one zero-order-hold period in one call.
 *
 * The C form of pbc_formation.core.dynamics.integrate_hold_numpy (repeated rk4_step),
 * operation for operation (same products, sums and divisions in the same order). Built with
 * -ffp-contract=off so that no multiply-add is fused (that would change the rounding).
 * kernel_fast() runs four robots at a time (GCC vector extensions; an AVX2 clone where the
 * CPU has it, same bits: no FMA either way) with vsincos below, within 1 ulp of libm for
 * |x| <= 1e5, libm's beyond.
 *
 * integrate_hold(state, out, u_s, u_r, mass, inertia, theta, n, h, hh, h6, substeps)
 *   state, out: C-contiguous float64 buffers of shape (B, 6, N) (rows x, y, th, v, w, z);
 *               out may be state (in place).
 *   u_s, u_r:   float64 (B, N), held inputs [N], [N m].
 *   mass, inertia, theta: float64, N values (shared by the batch) or B * N values.
 *   n:          robots per scenario N; h, hh, h6: sub-step, h / 2, h / 6 [s].
 * sincos(x, s, c): sin and cos of a float64 buffer with vsincos.
 * Plain buffers (no numpy C API), so the module builds without numpy headers.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

static int get_buf(PyObject *obj, Py_buffer *view, int writable, const char *name)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        return -1;
    }
    if (view->itemsize != 8 || view->format == NULL || strcmp(view->format, "d") != 0) {
        PyErr_Format(PyExc_TypeError, "%s: expected a C-contiguous float64 buffer", name);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* 4-wide sin/cos (fdlibm kernels, Cody-Waite reduction) with GCC vector extensions. */
typedef double v4d __attribute__((vector_size(32)));
typedef long long v4l __attribute__((vector_size(32)));

#define VSEL(m, a, b) ((v4d)(((v4l)(a) & (m)) | ((v4l)(b) & ~(m))))

/* |x| <= SINCOS_LIMIT: |fn| <= 2^16, so fn * pio2_1 and fn * pio2_2 are exact; within 1 ulp
 * of glibc's sin/cos there (random arguments and the doubles next to k pi/2, measured) */
#define SINCOS_LIMIT 1.0e5

static inline __attribute__((always_inline)) void vsincos(v4d x, v4d *s_out, v4d *c_out)
{
    const v4d invpio2 = {6.36619772367581382433e-01, 6.36619772367581382433e-01,
                         6.36619772367581382433e-01, 6.36619772367581382433e-01};
    const double shifter = 0x1.8p52;
    const double pio2_1 = 1.57079632673412561417e+00;  /* first 33 bits of pi/2 */
    const double pio2_2 = 6.07710050630396597660e-11;  /* the next 33 bits */
    const double pio2_2t = 2.02226624879595063154e-21; /* pi/2 - pio2_1 - pio2_2 */
    const double S1 = -1.66666666666666324348e-01, S2 = 8.33333333332248946124e-03,
                 S3 = -1.98412698298579493134e-04, S4 = 2.75573137070700676789e-06,
                 S5 = -2.50507602534068634195e-08, S6 = 1.58969099521155010221e-10;
    const double C1 = 4.16666666666666019037e-02, C2 = -1.38888888888741095749e-03,
                 C3 = 2.48015872894767294178e-05, C4 = -2.75573143513906633035e-07,
                 C5 = 2.08757232129817482790e-09, C6 = -1.13596475577881948265e-11;
    v4d big = x * invpio2 + shifter;                 /* nearest integer in the low bits */
    v4d fn = big - shifter;
    v4l n = (v4l)big;                                /* low two bits: the quadrant */
    /* fdlibm's second round (__ieee754_rem_pio2, medium case), always: with one round the
     * reduced argument is off by |fn| 3.5e-27, billions of ulp next to a zero of sin or
     * cos; with two, by |fn| 1e-37 */
    v4d t = x - fn * pio2_1;                         /* exact */
    v4d w = fn * pio2_2;                             /* exact */
    v4d r = t - w;
    w = fn * pio2_2t - ((t - r) - w);
    v4d y0 = r - w;
    v4d y1 = (r - y0) - w;                           /* y0 + y1 = x - fn pi/2 */
    v4d z = y0 * y0;
    v4d v = z * y0;
    v4d rs = S2 + z * (S3 + z * (S4 + z * (S5 + z * S6)));
    v4d sn = y0 - ((z * (0.5 * y1 - v * rs) - y1) - v * S1);
    v4d rc = z * (C1 + z * (C2 + z * (C3 + z * (C4 + z * (C5 + z * C6)))));
    v4d hz = 0.5 * z;
    v4d wc = 1.0 - hz;
    v4d cs = wc + (((1.0 - wc) - hz) + (z * rc - y0 * y1));
    v4l swap = (n & 1) != 0;                         /* odd quadrant: sin <-> cos */
    v4d s = VSEL(swap, cs, sn);
    v4d c = VSEL(swap, sn, cs);
    v4l neg_s = (n & 2) != 0;                        /* quadrants 2, 3: -sin */
    v4l neg_c = ((n + 1) & 2) != 0;                  /* quadrants 1, 2: -cos */
    const v4l sign = {(long long)0x8000000000000000ULL, (long long)0x8000000000000000ULL,
                      (long long)0x8000000000000000ULL, (long long)0x8000000000000000ULL};
    *s_out = (v4d)((v4l)s ^ (neg_s & sign));
    *c_out = (v4d)((v4l)c ^ (neg_c & sign));
}

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && defined(__GLIBC__)
#define FAST_TARGETS __attribute__((target_clones("avx2", "default")))
#else
#define FAST_TARGETS
#endif

/* vsincos, with libm for the lanes it does not cover (|x| > SINCOS_LIMIT, inf, NaN) */
static inline __attribute__((always_inline)) void vsincos_safe(v4d x, v4d *s, v4d *c)
{
    const v4l absmask = {0x7fffffffffffffffLL, 0x7fffffffffffffffLL, 0x7fffffffffffffffLL,
                         0x7fffffffffffffffLL};
    const v4d limit = {SINCOS_LIMIT, SINCOS_LIMIT, SINCOS_LIMIT, SINCOS_LIMIT};
    vsincos(x, s, c);
    v4l ok = (v4d)((v4l)x & absmask) <= limit;
    if (!(ok[0] & ok[1] & ok[2] & ok[3])) {
        for (int k = 0; k < 4; k++) {
            if (!ok[k]) {
                (*s)[k] = sin(x[k]);
                (*c)[k] = cos(x[k]);
            }
        }
    }
}

/* The RK4 of rk4_step four robots at a time, with vsincos. */
FAST_TARGETS
static void kernel_fast(const double *st, double *out, const double *us_, const double *ur_,
                        const double *mass, const double *inertia, const double *theta,
                        Py_ssize_t nb, Py_ssize_t n, int per_scenario, double h, double hh,
                        double h6, long substeps)
{
    Py_ssize_t total = nb * n;
    for (Py_ssize_t e0 = 0; e0 < total; e0 += 4) {
        Py_ssize_t so[4], po[4], uo[4];
        v4d x, y, th, v, w, z, us, ur, m, in, tq;
        for (int l = 0; l < 4; l++) {
            Py_ssize_t e = e0 + l < total ? e0 + l : total - 1;
            Py_ssize_t b = e / n, j = e - b * n;
            so[l] = 6 * n * b + j;
            po[l] = per_scenario ? e : j;
            uo[l] = e;
            x[l] = st[so[l]];
            y[l] = st[so[l] + n];
            th[l] = st[so[l] + 2 * n];
            v[l] = st[so[l] + 3 * n];
            w[l] = st[so[l] + 4 * n];
            z[l] = st[so[l] + 5 * n];
            us[l] = us_[uo[l]];
            ur[l] = ur_[uo[l]];
            m[l] = mass[po[l]];
            in[l] = inertia[po[l]];
            tq[l] = theta[po[l]];
        }
        for (long k = 0; k < substeps; k++) {
            v4d cs, sn;
            vsincos_safe(th, &sn, &cs);
            v4d a1 = v * cs;
            v4d b1 = v * sn;
            v4d d1 = (us + tq * w * w) / m;
            v4d e1 = (ur - tq * w * v) / in;
            v4d th2 = th + hh * w;
            v4d v2 = v + hh * d1;
            v4d w2 = w + hh * e1;
            vsincos_safe(th2, &sn, &cs);
            v4d a2 = v2 * cs;
            v4d b2 = v2 * sn;
            v4d d2 = (us + tq * w2 * w2) / m;
            v4d e2 = (ur - tq * w2 * v2) / in;
            v4d th3 = th + hh * w2;
            v4d v3 = v + hh * d2;
            v4d w3 = w + hh * e2;
            vsincos_safe(th3, &sn, &cs);
            v4d a3 = v3 * cs;
            v4d b3 = v3 * sn;
            v4d d3 = (us + tq * w3 * w3) / m;
            v4d e3 = (ur - tq * w3 * v3) / in;
            v4d th4 = th + h * w3;
            v4d v4 = v + h * d3;
            v4d w4 = w + h * e3;
            vsincos_safe(th4, &sn, &cs);
            v4d a4 = v4 * cs;
            v4d b4 = v4 * sn;
            v4d d4 = (us + tq * w4 * w4) / m;
            v4d e4 = (ur - tq * w4 * v4) / in;
            x = x + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
            y = y + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4);
            z = z + h6 * (v * v + 2.0 * (v2 * v2) + 2.0 * (v3 * v3) + v4 * v4);
            th = th + h6 * (w + 2.0 * w2 + 2.0 * w3 + w4);
            v = v + h6 * (d1 + 2.0 * d2 + 2.0 * d3 + d4);
            w = w + h6 * (e1 + 2.0 * e2 + 2.0 * e3 + e4);
        }
        for (int l = 0; l < 4 && e0 + l < total; l++) {
            out[so[l]] = x[l];
            out[so[l] + n] = y[l];
            out[so[l] + 2 * n] = th[l];
            out[so[l] + 3 * n] = v[l];
            out[so[l] + 4 * n] = w[l];
            out[so[l] + 5 * n] = z[l];
        }
    }
}

static PyObject *integrate_hold(PyObject *self, PyObject *args)
{
    PyObject *objs[7];
    Py_buffer bufs[7];
    static const char *names[7] = {"state", "out", "u_s", "u_r", "mass", "inertia", "theta"};
    Py_ssize_t n;
    double h, hh, h6;
    long substeps;
    int got = 0;
    PyObject *result = NULL;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOOOndddl", &objs[0], &objs[1], &objs[2], &objs[3],
                          &objs[4], &objs[5], &objs[6], &n, &h, &hh, &h6, &substeps)) {
        return NULL;
    }
    for (; got < 7; got++) {
        if (get_buf(objs[got], &bufs[got], got == 1, names[got]) < 0) {
            goto done;
        }
    }
    if (n < 1 || substeps < 0) {
        PyErr_SetString(PyExc_ValueError, "n >= 1 and substeps >= 0 required");
        goto done;
    }
    Py_ssize_t m = bufs[2].len / 8;
    Py_ssize_t pn = bufs[4].len / 8;
    if (m % n || bufs[3].len != bufs[2].len || bufs[0].len != 6 * 8 * m
            || bufs[1].len != bufs[0].len || (pn != n && pn != m)
            || bufs[5].len != bufs[4].len || bufs[6].len != bufs[4].len) {
        PyErr_SetString(PyExc_ValueError, "integrate_hold: inconsistent buffer sizes");
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    kernel_fast((const double *)bufs[0].buf, (double *)bufs[1].buf, (const double *)bufs[2].buf,
           (const double *)bufs[3].buf, (const double *)bufs[4].buf,
           (const double *)bufs[5].buf, (const double *)bufs[6].buf, m / n, n, pn != n,
           h, hh, h6, substeps);
    Py_END_ALLOW_THREADS
    result = Py_None;
    Py_INCREF(result);
done:
    for (int k = 0; k < got; k++) {
        PyBuffer_Release(&bufs[k]);
    }
    return result;
}

FAST_TARGETS
static void sincos_fast(const double *x, double *s, double *c, Py_ssize_t total)
{
    Py_ssize_t e0 = 0;
    for (; e0 + 4 <= total; e0 += 4) {
        v4d a, sn, cs;
        memcpy(&a, x + e0, sizeof a);
        vsincos_safe(a, &sn, &cs);
        memcpy(s + e0, &sn, sizeof sn);
        memcpy(c + e0, &cs, sizeof cs);
    }
    if (e0 < total) {       /* the last 1-3 values, the lanes beyond repeat the last one */
        v4d a, sn, cs;
        for (int l = 0; l < 4; l++) {
            a[l] = x[e0 + l < total ? e0 + l : total - 1];
        }
        vsincos_safe(a, &sn, &cs);
        for (int l = 0; e0 + l < total; l++) {
            s[e0 + l] = sn[l];
            c[e0 + l] = cs[l];
        }
    }
}

static PyObject *py_sincos(PyObject *self, PyObject *args)
{
    PyObject *objs[3];
    Py_buffer bufs[3];
    static const char *names[3] = {"x", "s", "c"};
    int got = 0;
    PyObject *result = NULL;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOO", &objs[0], &objs[1], &objs[2])) {
        return NULL;
    }
    for (; got < 3; got++) {
        if (get_buf(objs[got], &bufs[got], got > 0, names[got]) < 0) {
            goto done;
        }
    }
    if (bufs[1].len != bufs[0].len || bufs[2].len != bufs[0].len) {
        PyErr_SetString(PyExc_ValueError, "sincos: x, s, c must have the same size");
        goto done;
    }
    if (bufs[0].len > 0) {
        Py_BEGIN_ALLOW_THREADS
        sincos_fast((const double *)bufs[0].buf, (double *)bufs[1].buf, (double *)bufs[2].buf,
                    bufs[0].len / 8);
        Py_END_ALLOW_THREADS
    }
    result = Py_None;
    Py_INCREF(result);
done:
    for (int k = 0; k < got; k++) {
        PyBuffer_Release(&bufs[k]);
    }
    return result;
}

static PyMethodDef methods[] = {
    {"sincos", py_sincos, METH_VARARGS,
     "sincos(x, s, c)\nWrites sin(x) to s and cos(x) to c (float64 buffers of one size),"
     " the kernel's 4-wide sin/cos."},
    {"integrate_hold", integrate_hold, METH_VARARGS,
     "integrate_hold(state, out, u_s, u_r, mass, inertia, theta, n, h, hh, h6, substeps)\n"
     "RK4 sub-steps of one hold period for a (B, 6, N) batch; writes out (4-wide sin/cos)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_plant", "Batched RK4 plant kernel (see dynamics.py).", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__plant(void)
{
    return PyModule_Create(&module);
}
