/* The model-free path's grid passes around the coder (quantise_f32, scale_f32), fused into one
 * loop each. Included by _ckernel.c only (after Python.h and the i64 type); everything is static. */
#ifndef VCM_GRIDPASS_H
#define VCM_GRIDPASS_H
#include <math.h>

/* ------------------------------------------------------------------ grid passes (model-free path)
 * The numpy passes around the coder, fused into one loop each; the same IEEE operations, so the
 * same values as vcm/codec/residual.py's numpy path (the reference; tests compare them). */

/* quantise_f32(x: float32 [N], s, E, q: int64 [N] (written), out: float32 [N] (written)[, rec:
 *              float32 [N] or None]) -> count
 *   q = rint(x / s) (half to even), out = float32(q * s), with q -+ 1 where that brings out within
 *   E of x and q did not; returns how many values stay beyond E, or -1 for |x / s| >= 2^46. With
 *   rec (a reference chunk's base): q = rint((x - rec) / s), out = float32(q * s + rec), in
 *   float64 (residual._quantise_at's numpy operations). */
static ALWAYS_INLINE void quantise_run(const float *x, const float *rec, Py_ssize_t N, double s, double E, i64 *q,
                                       float *o, Py_ssize_t *bad, int *range) {
    const double lim = 70368744177664.0; /* 2^46, the kernel's index range */
    for (Py_ssize_t i = 0; i < N; i++) {
        double xv = (double)x[i], r = rec ? (double)rec[i] : 0.0, d = rec ? (xv - r) / s : xv / s;
        if (!(d > -lim && d < lim)) {
            *range = 1;
            break;
        }
        /* rint as numpy's (round to nearest, ties to even, in the default rounding mode): adding
         * and removing 1.5 * 2^52 leaves the nearest integer of |d| < 2^51, without a libm call */
        volatile double shifted = d + 6755399441055744.0;
        i64 k = (i64)(shifted - 6755399441055744.0);
        /* rec: (double)k * s + r as apply(); without, k * s (numpy's + 0.0 changes no value of it) */
        float ov = rec ? (float)((double)k * s + r) : (float)((double)k * s);
        if (fabs((double)ov - xv) > E) {
            float lo = rec ? (float)((double)(k - 1) * s + r) : (float)((double)(k - 1) * s);
            float hi = rec ? (float)((double)(k + 1) * s + r) : (float)((double)(k + 1) * s);
            if (fabs((double)lo - xv) <= E) k -= 1, ov = lo;
            else if (fabs((double)hi - xv) <= E) k += 1, ov = hi;
            else (*bad)++;
        }
        q[i] = k, o[i] = ov;
    }
}

static PyObject *py_quantise_f32(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer xb, qb, ob, rb = {0};
    double s, E;
    PyObject *ro = Py_None;
    if (!PyArg_ParseTuple(args, "y*ddw*w*|O", &xb, &s, &E, &qb, &ob, &ro)) return NULL;
    int has_rec = ro != Py_None;
    if (has_rec && PyObject_GetBuffer(ro, &rb, PyBUF_C_CONTIGUOUS) < 0) {
        PyBuffer_Release(&xb), PyBuffer_Release(&qb), PyBuffer_Release(&ob);
        return NULL;
    }
    Py_ssize_t N = xb.len / 4;
    if (xb.len % 4 || qb.len != N * 8 || ob.len != N * 4 || !(s > 0) || !(E >= 0) || (has_rec && rb.len != N * 4)) {
        PyBuffer_Release(&xb), PyBuffer_Release(&qb), PyBuffer_Release(&ob);
        if (has_rec) PyBuffer_Release(&rb);
        PyErr_SetString(PyExc_ValueError, "quantise_f32: buffers do not match");
        return NULL;
    }
    Py_ssize_t bad = 0;
    int range = 0;
    Py_BEGIN_ALLOW_THREADS
    const float *x = (const float *)xb.buf, *rec = has_rec ? (const float *)rb.buf : NULL;
    if (rec) quantise_run(x, rec, N, s, E, (i64 *)qb.buf, (float *)ob.buf, &bad, &range);
    else quantise_run(x, NULL, N, s, E, (i64 *)qb.buf, (float *)ob.buf, &bad, &range);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&xb), PyBuffer_Release(&qb), PyBuffer_Release(&ob);
    if (has_rec) PyBuffer_Release(&rb);
    return PyLong_FromSsize_t(range ? -1 : bad);
}

/* scale_f32(v: int64 [N], unit, out: float32 [N] (written), x: float32 [N] or None) -> max error
 *   out = float32(v * unit); with x, returns max |out - x| (as float64), else 0. */
static PyObject *py_scale_f32(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer vb, ob, xb = {0};
    double unit;
    PyObject *xo;
    if (!PyArg_ParseTuple(args, "y*dw*O", &vb, &unit, &ob, &xo)) return NULL;
    int has_x = xo != Py_None;
    if (has_x && PyObject_GetBuffer(xo, &xb, PyBUF_C_CONTIGUOUS) < 0) {
        PyBuffer_Release(&vb), PyBuffer_Release(&ob);
        return NULL;
    }
    Py_ssize_t N = vb.len / 8;
    if (vb.len % 8 || ob.len != N * 4 || (has_x && xb.len != N * 4)) {
        PyBuffer_Release(&vb), PyBuffer_Release(&ob);
        if (has_x) PyBuffer_Release(&xb);
        PyErr_SetString(PyExc_ValueError, "scale_f32: buffers do not match");
        return NULL;
    }
    double err = 0.0;
    Py_BEGIN_ALLOW_THREADS
    const i64 *v = (const i64 *)vb.buf;
    float *o = (float *)ob.buf;
    const float *x = has_x ? (const float *)xb.buf : NULL;
    for (Py_ssize_t i = 0; i < N; i++) {
        float ov = (float)((double)v[i] * unit);
        o[i] = ov;
        if (x) {
            double e = fabs((double)ov - (double)x[i]);
            if (e > err) err = e;
        }
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&vb), PyBuffer_Release(&ob);
    if (has_x) PyBuffer_Release(&xb);
    return PyFloat_FromDouble(err);
}
/* unpredict_f32(y: int64 [n*F] (rewritten), n, tmode, s, rec: float32 [n*F] or None, limit,
 *               out: float32 [n*F] (written)) -> 0, or -1 for an index k with |k| >= limit
 *   The grid-first decoder's passes after the kernel in one loop, frame by frame: y becomes the
 *   temporal inverse k (vcm.codec.quantize.unpredict of tmode 0 none, 1 delta, 2 order 2, 3
 *   order 3; fewer than 3 frames: delta), in int64 arithmetic that wraps as numpy's does; then
 *   |k| < limit is checked (limit 0: no check) and out = float32(k * s) (rec None) or
 *   float32(k * s + rec), in float64, as residual.apply / scale_f32. */
static PyObject *py_unpredict_f32(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer yb, ob, rb = {0};
    Py_ssize_t n;
    int tmode;
    double s;
    long long limit;
    PyObject *ro;
    if (!PyArg_ParseTuple(args, "w*nidOLw*", &yb, &n, &tmode, &s, &ro, &limit, &ob)) return NULL;
    int has_rec = ro != Py_None;
    if (has_rec && PyObject_GetBuffer(ro, &rb, PyBUF_C_CONTIGUOUS) < 0) {
        PyBuffer_Release(&yb), PyBuffer_Release(&ob);
        return NULL;
    }
    Py_ssize_t N = yb.len / 8;
    Py_ssize_t F = n > 0 ? N / n : 0;
    if (yb.len % 8 || n < 0 || (n > 0 && N % n) || (n == 0 && N) || ob.len != N * 4 ||
        (has_rec && rb.len != N * 4) || tmode < 0 || tmode > 3 || limit < 0 || !(s > 0)) {
        PyBuffer_Release(&yb), PyBuffer_Release(&ob);
        if (has_rec) PyBuffer_Release(&rb);
        PyErr_SetString(PyExc_ValueError, "unpredict_f32: buffers do not match");
        return NULL;
    }
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    uint64_t *k = (uint64_t *)yb.buf; /* unsigned: the wrapping of numpy's int64 sums */
    float *o = (float *)ob.buf;
    const float *rec = has_rec ? (const float *)rb.buf : NULL;
    const int mode = (tmode >= 2 && n < 3) ? 1 : tmode;
    const uint64_t lim = (uint64_t)limit;
    for (Py_ssize_t t = 0; t < n && !bad; t++) {
        uint64_t *c = k + t * F;
        /* the previous frames' k (no pointer before the buffer is formed; each read only where t allows) */
        const uint64_t *p1 = t >= 1 ? c - F : c, *p2 = t >= 2 ? c - 2 * F : c, *p3 = t >= 3 ? c - 3 * F : c;
        if (mode == 1 && t >= 1) {
            for (Py_ssize_t j = 0; j < F; j++) c[j] += p1[j];
        } else if (mode == 2 && t >= 1) {
            if (t == 1)
                for (Py_ssize_t j = 0; j < F; j++) c[j] += p1[j];
            else
                for (Py_ssize_t j = 0; j < F; j++) c[j] += 2 * p1[j] - p2[j];
        } else if (mode == 3 && t >= 1) {
            if (t == 1)
                for (Py_ssize_t j = 0; j < F; j++) c[j] += p1[j];
            else if (t == 2)
                for (Py_ssize_t j = 0; j < F; j++) c[j] += 2 * p1[j] - p2[j];
            else
                for (Py_ssize_t j = 0; j < F; j++) c[j] += 3 * p1[j] - 3 * p2[j] + p3[j];
        }
        float *oc = o + t * F;
        const float *rc = rec ? rec + t * F : NULL;
        for (Py_ssize_t j = 0; j < F; j++) {
            i64 v = (i64)c[j];
            /* |v| >= limit without negating v (INT64_MIN has no negation) */
            if (lim && (v >= (i64)lim || v <= -(i64)lim)) {
                bad = 1;
                break;
            }
            double d = (double)v * s;
            if (rc) d += (double)rc[j];
            oc[j] = (float)d;
        }
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&yb), PyBuffer_Release(&ob);
    if (has_rec) PyBuffer_Release(&rb);
    return PyLong_FromLong(bad ? -1 : 0);
}

/* error_stats(out: float32 [N*3], x: float32 [N*3], norms: float64 [N] (written))
 *     -> (max |out - x|, lo0, lo1, lo2, hi0, hi1, hi2)
 *   The encoder's statistics of a decoded chunk in one pass (encoder._error_stats's numpy passes):
 *   d = float64(out) - float64(x) per value, norms[i] = sqrt((d0 * d0 + d1 * d1) + d2 * d2) in
 *   that order (numpy's, so the caller's numpy sum of norms is the same number), the largest |d|
 *   (0 for none), and x's per-axis minimum and maximum (blocks.column_bounds). */
static PyObject *py_error_stats(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer ob, xb, nb;
    if (!PyArg_ParseTuple(args, "y*y*w*", &ob, &xb, &nb)) return NULL;
    Py_ssize_t N = nb.len / 8;
    if (nb.len % 8 || ob.len != N * 12 || xb.len != N * 12 || N < 1) {
        PyBuffer_Release(&ob), PyBuffer_Release(&xb), PyBuffer_Release(&nb);
        PyErr_SetString(PyExc_ValueError, "error_stats: buffers do not match");
        return NULL;
    }
    double err = 0.0;
    float lo[3], hi[3];
    Py_BEGIN_ALLOW_THREADS
    const float *o = (const float *)ob.buf, *x = (const float *)xb.buf;
    double *nrm = (double *)nb.buf;
    for (int a = 0; a < 3; a++) lo[a] = hi[a] = x[a];
    for (Py_ssize_t i = 0; i < N; i++) {
        const float *oi = o + 3 * i, *xi = x + 3 * i;
        double d0 = (double)oi[0] - (double)xi[0], d1 = (double)oi[1] - (double)xi[1];
        double d2 = (double)oi[2] - (double)xi[2];
        double m = fabs(d0);
        if (fabs(d1) > m) m = fabs(d1);
        if (fabs(d2) > m) m = fabs(d2);
        if (m > err) err = m;
        double sq = d0 * d0 + d1 * d1; /* no contraction (-ffp-contract=off): numpy's rounding */
        sq += d2 * d2;
        nrm[i] = sqrt(sq);
        for (int a = 0; a < 3; a++) {
            if (xi[a] < lo[a]) lo[a] = xi[a];
            if (xi[a] > hi[a]) hi[a] = xi[a];
        }
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&ob), PyBuffer_Release(&xb), PyBuffer_Release(&nb);
    return Py_BuildValue("(ddddddd)", err, (double)lo[0], (double)lo[1], (double)lo[2], (double)hi[0],
                         (double)hi[1], (double)hi[2]);
}

/* temporal_rows(q: int64 [n*F], n, frames: int64 [k], tmode, out: int64 [k*F] (written)) -> 0
 *   out[i] = the temporal difference of order min(tmode, t) of frame t = frames[i] >= 1 (1 delta,
 *   2 order 2, 3 order 3: vcm.codec.quantize.predict's rows), in int64 arithmetic that wraps as
 *   numpy's does; one pass per row. -1 for a frame outside 1..n-1 or a tmode outside 1..3. */
static PyObject *py_temporal_rows(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer qb, fb, ob;
    Py_ssize_t n;
    int tmode;
    if (!PyArg_ParseTuple(args, "y*ny*iw*", &qb, &n, &fb, &tmode, &ob)) return NULL;
    Py_ssize_t N = qb.len / 8, k = fb.len / 8;
    Py_ssize_t F = n > 0 ? N / n : 0;
    if (qb.len % 8 || fb.len % 8 || n < 1 || N % n || ob.len != k * F * 8) {
        PyBuffer_Release(&qb), PyBuffer_Release(&fb), PyBuffer_Release(&ob);
        PyErr_SetString(PyExc_ValueError, "temporal_rows: buffers do not match");
        return NULL;
    }
    const int64_t *fr = (const int64_t *)fb.buf;
    int bad = tmode < 1 || tmode > 3;
    for (Py_ssize_t i = 0; i < k && !bad; i++) bad = fr[i] < 1 || fr[i] >= n;
    if (!bad) {
        Py_BEGIN_ALLOW_THREADS
        const uint64_t *q = (const uint64_t *)qb.buf; /* unsigned: the wrapping of numpy's int64 */
        uint64_t *o = (uint64_t *)ob.buf;
        for (Py_ssize_t i = 0; i < k; i++) {
            Py_ssize_t t = (Py_ssize_t)fr[i];
            int m = tmode < t ? tmode : (int)t;
            const uint64_t *c = q + t * F, *p1 = c - F;
            uint64_t *r = o + i * F;
            if (m == 1) {
                for (Py_ssize_t j = 0; j < F; j++) r[j] = c[j] - p1[j];
            } else if (m == 2) {
                const uint64_t *p2 = c - 2 * F;
                for (Py_ssize_t j = 0; j < F; j++) r[j] = c[j] - 2 * p1[j] + p2[j];
            } else {
                const uint64_t *p2 = c - 2 * F, *p3 = c - 3 * F;
                for (Py_ssize_t j = 0; j < F; j++) r[j] = c[j] - 3 * p1[j] + 3 * p2[j] - p3[j];
            }
        }
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&qb), PyBuffer_Release(&fb), PyBuffer_Release(&ob);
    return PyLong_FromLong(bad ? -1 : 0);
}
#endif
