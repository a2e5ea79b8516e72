/* The rigid pose predictor of stream version 8 (docs/format.md 3.3.8) in C: the encoder's
 * prediction pass (the kernel's field from the chunk's binary integers) and the decoder's
 * rebuild pass (the frames from the kernel's decoded field and the remainder bits); and version
 * 9's grid pass (3.3.9: the same prediction on a grid-first block's integers, as float64).
 *
 * The readable twin is vcm/codec/lossless_rigid.py (numpy, vectorised per traversal group): the
 * same integers and the same float32 frames. Every prediction is float64 IEEE arithmetic in the
 * order the format spells (setup.py builds with -ffp-contract=off: no fused multiply-add).
 *
 * Untrusted input: the tables are checked (a permutation, indices in range, every rule and
 * neighbour decoded before its vertex) before any loop uses them; the field's length against
 * the vertex count; every decoded k against 2^24 before it is used, every remainder read
 * against the bit string's end, every value against float32's range and for NaN. The work
 * buffer (the candidates' predicted k of one frame, int32) is at most min(W, n - 1) * V * 3
 * values: less than the output the caller allocated. The GIL is released while coding.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define K_LIMIT (1 << 24)
#define K_PRED_LIMIT ((double)(K_LIMIT - 1))
#define MAX_WINDOW 64
#define Q_BIAS 149
#define GRID_LIMIT ((int64_t)1 << 46) /* |k| bound of a grid-first block (version 9) */
#define GRID_PRED_LIMIT ((double)(GRID_LIMIT - 1))
#define POW2_BIAS (Q_BIAS + 32) /* the lowest exponent of a remainder's unit: Q - 32 */

typedef struct {
    int64_t V;
    const int32_t *order, *mptr, *midx, *pptr, *pidx;
} Tables;

/* Frame t's side of one rule (a, b, o): its parallelogram and its triangle's frame. */
typedef struct {
    double pt[3], e1[3], e2[3], n[3];
    int bad;
} RuleX;

typedef struct {
    int64_t n, V, window;
    int q[3];
    double scale[3]; /* 2^-Q, exact */
    double pow2[POW2_BIAS + 105]; /* 2^e for e = -POW2_BIAS .. 104 */
    const Tables *tab;
    /* encoder: x (float32 frames) and k (int64); y written. decoder: y read, x written. */
    float *x;
    const int64_t *k_in;
    int64_t *y;
    const uint8_t *rem;
    uint64_t rem_bits, pos;
    int64_t *kt;  /* decoder: frame t's k [V * 3] */
    int32_t *kp;  /* [refs][V][3] */
    RuleX *rx;    /* [most rules of a vertex] */
    const int64_t *frames; /* encoder: only these frames' rows (ascending, checked), or NULL: all */
    int64_t n_frames;
    const char *err;
    /* version 9's grid pass: the frames' integers as float64 [n][V][3], the candidates' predicted
     * integers [refs][V][3], the decoder's output integers */
    double *xd;
    int64_t *kp64;
    int64_t *k_out;
} Pass;

static inline double dot3(const double *p, const double *q) { return (p[0] * q[0] + p[1] * q[1]) + p[2] * q[2]; }

static inline void cross3(const double *p, const double *q, double *out) {
    out[0] = p[1] * q[2] - p[2] * q[1];
    out[1] = p[2] * q[0] - p[0] * q[2];
    out[2] = p[0] * q[1] - p[1] * q[0];
}

/* Orthonormal frame (e1, e2, n) of edges u, w; 1 when degenerate (u.u = 0 or n.n = 0). */
static inline int frame3(const double *u, const double *w, double *e1, double *e2, double *nh) {
    double n[3];
    double uu = dot3(u, u);
    cross3(u, w, n);
    double nn = dot3(n, n);
    if (uu == 0.0 || nn == 0.0) return 1;
    double su = sqrt(uu), sn = sqrt(nn);
    for (int j = 0; j < 3; j++) {
        e1[j] = u[j] / su;
        nh[j] = n[j] / sn;
    }
    cross3(nh, e1, e2);
    return 0;
}

/* rules_x: frame X's side of the rules of the vertex at traversal position i (the same for
 * every reference, so computed once per vertex). predict_vertex: the rigid prediction P of
 * vertex v (traversal position i) of frame X from reference S; ``rx`` holds frame X's side of
 * its rules (rules_x). Both are made for float32 positions (version 8's values) and, with the
 * suffix _d, for float64 ones (version 9's grid integers, §3.3.9): one text, so the operations
 * and their order are the same, only the inputs' type differs. */
#define RIGID_PREDICTION(SUFFIX, T) \
static void rules_x##SUFFIX(const Tables *tb, int64_t i, const T *X, RuleX *rx) {                                 \
    for (int32_t r = tb->pptr[i]; r < tb->pptr[i + 1]; r++, rx++) {                                               \
        int32_t a = tb->pidx[3 * r], b = tb->pidx[3 * r + 1], o = tb->pidx[3 * r + 2];                            \
        double ut[3], wt[3];                                                                                      \
        for (int j = 0; j < 3; j++) {                                                                             \
            double Xa = X[3 * a + j], Xb = X[3 * b + j], Xo = X[3 * o + j];                                       \
            rx->pt[j] = (Xa + Xb) - Xo;                                                                           \
            ut[j] = Xa - Xo;                                                                                      \
            wt[j] = Xb - Xo;                                                                                      \
        }                                                                                                         \
        rx->bad = frame3(ut, wt, rx->e1, rx->e2, rx->n);                                                          \
    }                                                                                                             \
}                                                                                                                 \
static void predict_vertex##SUFFIX(const Tables *tb, int64_t i, int32_t v, const T *X, const T *S,                \
                                   const RuleX *rx, double *P) {                                                  \
    int32_t r0 = tb->pptr[i], r1 = tb->pptr[i + 1];                                                               \
    if (r1 > r0) {                                                                                                \
        double sr[3] = {0.0, 0.0, 0.0}, sd[3] = {0.0, 0.0, 0.0};                                                  \
        int bad = 0;                                                                                              \
        for (int32_t r = r0; r < r1; r++, rx++) {                                                                 \
            int32_t a = tb->pidx[3 * r], b = tb->pidx[3 * r + 1], o = tb->pidx[3 * r + 2];                        \
            double off[3], us[3], ws[3];                                                                          \
            for (int j = 0; j < 3; j++) {                                                                         \
                double Sa = S[3 * a + j], Sb = S[3 * b + j], So = S[3 * o + j];                                   \
                off[j] = (double)S[3 * v + j] - ((Sa + Sb) - So);                                                 \
                us[j] = Sa - So;                                                                                  \
                ws[j] = Sb - So;                                                                                  \
            }                                                                                                     \
            for (int j = 0; j < 3; j++) sd[j] += rx->pt[j] + off[j];                                              \
            if (bad) continue;                                                                                    \
            double e1s[3] = {0}, e2s[3] = {0}, ns[3] = {0};                                                       \
            if (rx->bad || frame3(us, ws, e1s, e2s, ns)) {                                                        \
                bad = 1;                                                                                          \
                continue;                                                                                         \
            }                                                                                                     \
            double l0 = dot3(e1s, off), l1 = dot3(e2s, off), l2 = dot3(ns, off);                                  \
            for (int j = 0; j < 3; j++) sr[j] += rx->pt[j] + ((rx->e1[j] * l0 + rx->e2[j] * l1) + rx->n[j] * l2); \
        }                                                                                                         \
        double q = (double)(r1 - r0);                                                                             \
        for (int j = 0; j < 3; j++) P[j] = (bad ? sd[j] : sr[j]) / q;                                             \
        return;                                                                                                   \
    }                                                                                                             \
    int32_t m0 = tb->mptr[i], m1 = tb->mptr[i + 1];                                                               \
    if (m1 > m0) {                                                                                                \
        double acc[3] = {0.0, 0.0, 0.0};                                                                          \
        for (int32_t m = m0; m < m1; m++) {                                                                       \
            int32_t u = tb->midx[m];                                                                              \
            for (int j = 0; j < 3; j++) acc[j] += (double)X[3 * u + j] - (double)S[3 * u + j];                    \
        }                                                                                                         \
        double c = (double)(m1 - m0);                                                                             \
        for (int j = 0; j < 3; j++) P[j] = (double)S[3 * v + j] + acc[j] / c;                                     \
    } else {                                                                                                      \
        for (int j = 0; j < 3; j++) P[j] = S[3 * v + j];                                                          \
    }                                                                                                             \
}

RIGID_PREDICTION(, float)
RIGID_PREDICTION(_d, double)

static inline int32_t to_k(double p, double scale) {
    double s = p * scale;
    if (s < -K_PRED_LIMIT) s = -K_PRED_LIMIT;
    if (s > K_PRED_LIMIT) s = K_PRED_LIMIT;
    return (int32_t)s; /* truncation toward zero */
}

static inline int width_of(int64_t k, int q) {
    if (k == 0) return 32;
    uint64_t m = (uint64_t)(k < 0 ? -k : k);
    int e = 63 - __builtin_clzll(m);
    int w = 23 - e, cap = q + Q_BIAS;
    return w < cap ? w : cap;
}

/* The decoder's value of (k, remainder) on axis d, or -1 (p->err set). */
static int read_value(Pass *p, int64_t k, int d, float *out) {
    int w = width_of(k, p->q[d]);
    if (p->pos + (uint64_t)w > p->rem_bits) {
        p->err = "corrupt lossless remainder bits (length)";
        return -1;
    }
    uint64_t r = 0;
    for (int left = w; left > 0;) { /* MSB first, a byte's share at a time (all inside: checked above) */
        unsigned byte = p->rem[p->pos >> 3];
        int avail = 8 - (int)(p->pos & 7), take = left < avail ? left : avail;
        r = (r << take) | ((byte >> (avail - take)) & ((1u << take) - 1u));
        p->pos += (uint64_t)take;
        left -= take;
    }
    if (k == 0) {
        uint32_t bits = (uint32_t)r;
        float f;
        memcpy(&f, &bits, 4);
        if (!isfinite(f)) {
            p->err = "lossless value not finite";
            return -1;
        }
        *out = f;
        return 0;
    }
    int q = p->q[d];
    /* exact: powers of two times integers below 2^32, a sum of at most 24 significant bits */
    double mag = (double)(k < 0 ? -k : k) * p->pow2[q + POW2_BIAS] + (double)r * p->pow2[q - w + POW2_BIAS];
    if (mag > (double)FLT_MAX) {
        p->err = "lossless value out of range";
        return -1;
    }
    *out = (float)(k < 0 ? -mag : mag);
    return 0;
}

/* One pass over the chunk; encode: p->y from p->k_in and p->x; decode: p->x from p->y. */
static int run_pass(Pass *p, int decode) {
    const Tables *tb = p->tab;
    int64_t V = tb->V, n = p->n;
    int64_t steps = p->frames ? p->n_frames : n;
    for (int64_t step = 0; step < steps; step++) {
        int64_t t = p->frames ? p->frames[step] : step;
        float *X = p->x + (size_t)t * V * 3;
        const int64_t *kin = decode ? NULL : p->k_in + (size_t)t * V * 3;
        int64_t *yt = p->y + (size_t)t * V * 3;
        int64_t s0 = (p->window && t > p->window) ? t - p->window : 0;
        int64_t nr = t - s0;
        for (int64_t i = 0; i < V; i++) {
            int32_t v = tb->order[i];
            int64_t kv[3];
            if (t == 0) {
                for (int d = 0; d < 3; d++) kv[d] = decode ? yt[3 * v + d] : kin[3 * v + d];
            } else {
                rules_x(tb, i, X, p->rx);
                for (int64_t ri = 0; ri < nr; ri++) {
                    double P[3];
                    predict_vertex(tb, i, v, X, p->x + (size_t)(s0 + ri) * V * 3, p->rx, P);
                    int32_t *kpv = p->kp + ((size_t)ri * V + v) * 3;
                    for (int d = 0; d < 3; d++) kpv[d] = to_k(P[d], p->scale[d]);
                }
                const int64_t *kn = decode ? p->kt : kin; /* frame t's decoded k */
                int32_t m0 = tb->mptr[i], m1 = tb->mptr[i + 1];
                for (int d = 0; d < 3; d++) {
                    int64_t best = 0, best_cost = 0;
                    for (int64_t ri = 0; ri < nr; ri++) {
                        const int32_t *kpr = p->kp + (size_t)ri * V * 3;
                        int64_t c = 0;
                        for (int32_t m = m0; m < m1; m++) {
                            int32_t u = tb->midx[m];
                            int64_t diff = kn[3 * u + d] - kpr[3 * u + d];
                            c += diff < 0 ? -diff : diff;
                        }
                        if (ri == 0 || c < best_cost) {
                            best = ri;
                            best_cost = c;
                        }
                    }
                    int64_t kh = p->kp[((size_t)best * V + v) * 3 + d];
                    if (decode) {
                        int64_t yv = yt[3 * v + d];
                        if (yv <= -2 * (int64_t)K_LIMIT || yv >= 2 * (int64_t)K_LIMIT) {
                            p->err = "lossless value out of range";
                            return -1;
                        }
                        kv[d] = kh + yv;
                    } else {
                        yt[3 * v + d] = kin[3 * v + d] - kh;
                    }
                }
            }
            if (!decode) continue;
            for (int d = 0; d < 3; d++) {
                if (kv[d] <= -(int64_t)K_LIMIT || kv[d] >= (int64_t)K_LIMIT) {
                    p->err = "lossless value out of range";
                    return -1;
                }
                p->kt[3 * v + d] = kv[d];
            }
            for (int d = 0; d < 3; d++)
                if (read_value(p, kv[d], d, X + 3 * v + d) < 0) return -1;
        }
    }
    return 0;
}


static inline int64_t grid_k(double p) {
    if (p < -GRID_PRED_LIMIT) p = -GRID_PRED_LIMIT;
    if (p > GRID_PRED_LIMIT) p = GRID_PRED_LIMIT;
    return (int64_t)floor(p + 0.5); /* ties upward; exact below 2^52 */
}

/* Version 9's pass over a grid-first block (docs/format.md 3.3.9): the prediction on the grid
 * integers as float64. encode: p->y from p->k_in (p->xd holds every frame's k); decode:
 * p->k_out and p->xd from p->y. */
static int run_grid_pass(Pass *p, int decode) {
    const Tables *tb = p->tab;
    int64_t V = tb->V, n = p->n;
    int64_t steps = p->frames ? p->n_frames : n;
    for (int64_t step = 0; step < steps; step++) {
        int64_t t = p->frames ? p->frames[step] : step;
        double *X = p->xd + (size_t)t * V * 3;
        const int64_t *kin = decode ? NULL : p->k_in + (size_t)t * V * 3;
        int64_t *kout = decode ? p->k_out + (size_t)t * V * 3 : NULL;
        int64_t *yt = p->y + (size_t)t * V * 3;
        int64_t s0 = (p->window && t > p->window) ? t - p->window : 0;
        int64_t nr = t - s0;
        for (int64_t i = 0; i < V; i++) {
            int32_t v = tb->order[i];
            int64_t kv[3];
            if (decode)
                for (int d = 0; d < 3; d++)
                    if (yt[3 * v + d] <= -GRID_LIMIT || yt[3 * v + d] >= GRID_LIMIT) {
                        p->err = "residual out of range";
                        return -1;
                    }
            if (t == 0) {
                for (int d = 0; d < 3; d++) kv[d] = decode ? yt[3 * v + d] : kin[3 * v + d];
            } else {
                rules_x_d(tb, i, X, p->rx);
                for (int64_t ri = 0; ri < nr; ri++) {
                    double P[3];
                    predict_vertex_d(tb, i, v, X, p->xd + (size_t)(s0 + ri) * V * 3, p->rx, P);
                    int64_t *kpv = p->kp64 + ((size_t)ri * V + v) * 3;
                    for (int d = 0; d < 3; d++) kpv[d] = grid_k(P[d]);
                }
                const int64_t *kn = decode ? kout : kin; /* frame t's decoded k */
                int32_t m0 = tb->mptr[i], m1 = tb->mptr[i + 1];
                for (int d = 0; d < 3; d++) {
                    int64_t best = 0, best_cost = 0;
                    for (int64_t ri = 0; ri < nr; ri++) {
                        const int64_t *kpr = p->kp64 + (size_t)ri * V * 3;
                        int64_t c = 0;
                        for (int32_t m = m0; m < m1; m++) {
                            int32_t u = tb->midx[m];
                            int64_t diff = kn[3 * u + d] - kpr[3 * u + d];
                            c += diff < 0 ? -diff : diff;
                        }
                        if (ri == 0 || c < best_cost) {
                            best = ri;
                            best_cost = c;
                        }
                    }
                    int64_t kh = p->kp64[((size_t)best * V + v) * 3 + d];
                    if (decode)
                        kv[d] = kh + yt[3 * v + d];
                    else
                        yt[3 * v + d] = kin[3 * v + d] - kh;
                }
            }
            if (!decode) continue;
            for (int d = 0; d < 3; d++) {
                if (kv[d] <= -GRID_LIMIT || kv[d] >= GRID_LIMIT) {
                    p->err = "residual out of range";
                    return -1;
                }
                kout[3 * v + d] = kv[d];
                X[3 * v + d] = (double)kv[d];
            }
        }
    }
    return 0;
}

/* ------------------------------------------------------------------ Python glue */
typedef struct {
    Py_buffer b[5];
    int held;
} TableBufs;

static void release_tables(TableBufs *tb) {
    for (int i = 0; i < tb->held; i++) PyBuffer_Release(&tb->b[i]);
    tb->held = 0;
}

/* The five int32 arrays (order, mptr, midx, pptr, pidx), checked. */
static int get_tables(PyObject *obj, TableBufs *bufs, Tables *t) {
    bufs->held = 0;
    if (!PyTuple_Check(obj) || PyTuple_GET_SIZE(obj) < 5) {
        PyErr_SetString(PyExc_ValueError, "tables must be a tuple of five int32 arrays");
        return -1;
    }
    for (int i = 0; i < 5; i++) {
        if (PyObject_GetBuffer(PyTuple_GET_ITEM(obj, i), &bufs->b[i], PyBUF_CONTIG_RO) < 0) {
            release_tables(bufs);
            return -1;
        }
        bufs->held++;
        if (bufs->b[i].itemsize != 4 || bufs->b[i].len % 4) {
            PyErr_SetString(PyExc_ValueError, "tables must be int32");
            release_tables(bufs);
            return -1;
        }
    }
    int64_t V = bufs->b[0].len / 4;
    t->V = V;
    t->order = bufs->b[0].buf;
    t->mptr = bufs->b[1].buf;
    t->midx = bufs->b[2].buf;
    t->pptr = bufs->b[3].buf;
    t->pidx = bufs->b[4].buf;
    int64_t n_mean = bufs->b[2].len / 4, n_para = bufs->b[4].len / 4;
    const char *bad = NULL;
    if (V < 1 || V > INT32_MAX / 3 || bufs->b[1].len / 4 != V + 1 || bufs->b[3].len / 4 != V + 1 || n_para % 3)
        bad = "invalid tables (lengths)";
    int64_t *pos = bad ? NULL : malloc((size_t)V * sizeof(int64_t));
    if (!bad && !pos) {
        release_tables(bufs);
        PyErr_NoMemory();
        return -1;
    }
    if (!bad) {
        for (int64_t v = 0; v < V; v++) pos[v] = -1;
        for (int64_t i = 0; i < V && !bad; i++) {
            int32_t v = t->order[i];
            if (v < 0 || v >= V || pos[v] >= 0) bad = "invalid tables (order)";
            else pos[v] = i;
        }
        if (!bad && (t->mptr[0] != 0 || t->mptr[V] != n_mean || t->pptr[0] != 0 || 3 * (int64_t)t->pptr[V] != n_para))
            bad = "invalid tables (pointers)";
        for (int64_t i = 0; i < V && !bad; i++) {
            if (t->mptr[i + 1] < t->mptr[i] || t->pptr[i + 1] < t->pptr[i]) {
                bad = "invalid tables (pointers)";
                break;
            }
            for (int32_t m = t->mptr[i]; m < t->mptr[i + 1] && !bad; m++) {
                int32_t u = t->midx[m];
                if (u < 0 || u >= V || pos[u] >= i) bad = "invalid tables (neighbours)";
            }
            for (int32_t r = 3 * t->pptr[i]; r < 3 * t->pptr[i + 1] && !bad; r++) {
                int32_t u = t->pidx[r];
                if (u < 0 || u >= V || pos[u] >= i) bad = "invalid tables (rules)";
            }
        }
    }
    free(pos);
    if (bad) {
        PyErr_SetString(PyExc_ValueError, bad);
        release_tables(bufs);
        return -1;
    }
    return 0;
}

static int setup_pass(Pass *p, const Tables *t, Py_ssize_t field_len, PyObject *qs, long long window) {
    memset(p, 0, sizeof(*p));
    p->tab = t;
    p->V = t->V;
    if (field_len % (3 * t->V)) {
        PyErr_SetString(PyExc_ValueError, "field length is not a multiple of the vertex count");
        return -1;
    }
    p->n = field_len / (3 * t->V);
    if (window < 0 || window > MAX_WINDOW) {
        PyErr_SetString(PyExc_ValueError, "rigid window out of range");
        return -1;
    }
    p->window = window;
    for (int e = 0; e < POW2_BIAS + 105; e++) p->pow2[e] = ldexp(1.0, e - POW2_BIAS);
    if (!PyTuple_Check(qs) || PyTuple_GET_SIZE(qs) != 3) {
        PyErr_SetString(PyExc_ValueError, "qs must be a tuple of three exponents");
        return -1;
    }
    for (int d = 0; d < 3; d++) {
        long q = PyLong_AsLong(PyTuple_GET_ITEM(qs, d));
        if (q == -1 && PyErr_Occurred()) return -1;
        if (q < -Q_BIAS || q > 104) {
            PyErr_SetString(PyExc_ValueError, "binary exponent out of range");
            return -1;
        }
        p->q[d] = (int)q;
        p->scale[d] = ldexp(1.0, (int)-q);
    }
    int64_t most = 1;
    for (int64_t i = 0; i < t->V; i++)
        if (t->pptr[i + 1] - t->pptr[i] > most) most = t->pptr[i + 1] - t->pptr[i];
    p->rx = malloc((size_t)most * sizeof(RuleX));
    if (!p->rx) {
        PyErr_NoMemory();
        return -1;
    }
    int64_t refs = p->n > 1 ? p->n - 1 : 0;
    if (p->window && refs > p->window) refs = p->window;
    p->kp = refs ? malloc((size_t)refs * (size_t)t->V * 3 * sizeof(int32_t)) : NULL;
    if (refs && !p->kp) {
        PyErr_NoMemory();
        return -1;
    }
    return 0;
}

static PyObject *py_encode(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *tobj, *qs, *frames_obj = Py_None;
    Py_buffer x, k, y, fr;
    long long window;
    if (!PyArg_ParseTuple(args, "Oy*y*w*OL|O", &tobj, &x, &k, &y, &qs, &window, &frames_obj)) return NULL;
    PyObject *res = NULL;
    TableBufs bufs;
    Tables t;
    Pass p;
    memset(&p, 0, sizeof(p));
    int has_frames = frames_obj != Py_None;
    if (has_frames && PyObject_GetBuffer(frames_obj, &fr, PyBUF_CONTIG_RO) < 0) {
        PyBuffer_Release(&x);
        PyBuffer_Release(&k);
        PyBuffer_Release(&y);
        return NULL;
    }
    if (get_tables(tobj, &bufs, &t) < 0) goto done_nobufs;
    if (x.itemsize != 4 || k.itemsize != 8 || y.itemsize != 8 || x.len / 4 != k.len / 8 || y.len != k.len) {
        PyErr_SetString(PyExc_ValueError, "encode: x float32, k and y int64 of one shape");
        goto done;
    }
    if (setup_pass(&p, &t, k.len / 8, qs, window) < 0) goto done;
    if (has_frames) {
        if (fr.itemsize != 8 || fr.len % 8) {
            PyErr_SetString(PyExc_ValueError, "encode: frames must be int64");
            goto done;
        }
        p.frames = fr.buf;
        p.n_frames = fr.len / 8;
        for (int64_t i = 0; i < p.n_frames; i++)
            if (p.frames[i] < 1 || p.frames[i] >= p.n || (i && p.frames[i] <= p.frames[i - 1])) {
                PyErr_SetString(PyExc_ValueError, "encode: frames must ascend within 1 .. n - 1");
                goto done;
            }
    }
    p.x = x.buf; /* read only in the encoder */
    p.k_in = k.buf;
    p.y = y.buf;
    const int64_t *kin = k.buf;
    for (Py_ssize_t i = 0; i < k.len / 8; i++)
        if (kin[i] <= -(int64_t)K_LIMIT || kin[i] >= (int64_t)K_LIMIT) {
            PyErr_SetString(PyExc_ValueError, "encode: k out of range");
            goto done;
        }
    memcpy(y.buf, k.buf, (size_t)k.len); /* frame 0: k itself */
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = run_pass(&p, 0);
    Py_END_ALLOW_THREADS
    if (rc < 0)
        PyErr_SetString(PyExc_ValueError, p.err);
    else {
        Py_INCREF(Py_None);
        res = Py_None;
    }
done:
    release_tables(&bufs);
done_nobufs:
    free(p.kp);
    free(p.rx);
    if (has_frames) PyBuffer_Release(&fr);
    PyBuffer_Release(&x);
    PyBuffer_Release(&k);
    PyBuffer_Release(&y);
    return res;
}

static PyObject *py_decode(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *tobj, *qs;
    Py_buffer y, rem, out;
    long long window;
    if (!PyArg_ParseTuple(args, "Oy*y*w*OL", &tobj, &y, &rem, &out, &qs, &window)) return NULL;
    PyObject *res = NULL;
    TableBufs bufs;
    Tables t;
    Pass p;
    memset(&p, 0, sizeof(p));
    if (get_tables(tobj, &bufs, &t) < 0) goto done_nobufs;
    if (y.itemsize != 8 || out.itemsize != 4 || out.len / 4 != y.len / 8 || y.len % 8) {
        PyErr_SetString(PyExc_ValueError, "decode: y int64 and out float32 of one shape");
        goto done;
    }
    if (setup_pass(&p, &t, y.len / 8, qs, window) < 0) goto done;
    if ((uint64_t)rem.len > UINT64_MAX / 8) {
        PyErr_SetString(PyExc_ValueError, "corrupt lossless remainder bits (length)");
        goto done;
    }
    p.y = y.buf; /* read only in the decoder */
    p.x = out.buf;
    p.rem = rem.buf;
    p.rem_bits = 8 * (uint64_t)rem.len;
    p.kt = malloc((size_t)t.V * 3 * sizeof(int64_t));
    if (!p.kt) {
        PyErr_NoMemory();
        goto done;
    }
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = run_pass(&p, 1);
    Py_END_ALLOW_THREADS
    if (rc < 0)
        PyErr_SetString(PyExc_ValueError, p.err);
    else
        res = PyLong_FromUnsignedLongLong(p.pos);
done:
    release_tables(&bufs);
done_nobufs:
    free(p.kp);
    free(p.kt);
    free(p.rx);
    PyBuffer_Release(&y);
    PyBuffer_Release(&rem);
    PyBuffer_Release(&out);
    return res;
}


/* setup_pass for a grid pass: no exponents; the candidates' buffer in int64. */
static int setup_grid_pass(Pass *p, const Tables *t, Py_ssize_t field_len, long long window) {
    PyObject *qs = Py_BuildValue("(iii)", 0, 0, 0);
    if (!qs) return -1;
    int rc = setup_pass(p, t, field_len, qs, window);
    Py_DECREF(qs);
    if (rc < 0) return -1;
    free(p->kp);
    p->kp = NULL;
    int64_t refs = p->n > 1 ? p->n - 1 : 0;
    if (p->window && refs > p->window) refs = p->window;
    p->kp64 = refs ? malloc((size_t)refs * (size_t)t->V * 3 * sizeof(int64_t)) : NULL;
    p->xd = malloc((size_t)(p->n ? p->n : 1) * (size_t)t->V * 3 * sizeof(double));
    if ((refs && !p->kp64) || !p->xd) {
        PyErr_NoMemory();
        return -1;
    }
    return 0;
}

static PyObject *py_grid_encode(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *tobj, *frames_obj = Py_None;
    Py_buffer k, y, fr;
    long long window;
    if (!PyArg_ParseTuple(args, "Oy*w*L|O", &tobj, &k, &y, &window, &frames_obj)) return NULL;
    PyObject *res = NULL;
    TableBufs bufs;
    Tables t;
    Pass p;
    memset(&p, 0, sizeof(p));
    int has_frames = frames_obj != Py_None;
    if (has_frames && PyObject_GetBuffer(frames_obj, &fr, PyBUF_CONTIG_RO) < 0) {
        PyBuffer_Release(&k);
        PyBuffer_Release(&y);
        return NULL;
    }
    if (get_tables(tobj, &bufs, &t) < 0) goto done_nobufs;
    if (k.itemsize != 8 || y.itemsize != 8 || y.len != k.len || k.len % 8) {
        PyErr_SetString(PyExc_ValueError, "grid_encode: k and y int64 of one shape");
        goto done;
    }
    if (setup_grid_pass(&p, &t, k.len / 8, window) < 0) goto done;
    if (has_frames) {
        if (fr.itemsize != 8 || fr.len % 8) {
            PyErr_SetString(PyExc_ValueError, "grid_encode: frames must be int64");
            goto done;
        }
        p.frames = fr.buf;
        p.n_frames = fr.len / 8;
        for (int64_t i = 0; i < p.n_frames; i++)
            if (p.frames[i] < 1 || p.frames[i] >= p.n || (i && p.frames[i] <= p.frames[i - 1])) {
                PyErr_SetString(PyExc_ValueError, "grid_encode: frames must ascend within 1 .. n - 1");
                goto done;
            }
    }
    p.k_in = k.buf;
    p.y = y.buf;
    const int64_t *kin = k.buf;
    for (Py_ssize_t i = 0; i < k.len / 8; i++) {
        if (kin[i] <= -GRID_LIMIT || kin[i] >= GRID_LIMIT) {
            PyErr_SetString(PyExc_ValueError, "grid_encode: k out of range");
            goto done;
        }
        p.xd[i] = (double)kin[i];
    }
    memcpy(y.buf, k.buf, (size_t)k.len); /* frame 0: k itself */
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = run_grid_pass(&p, 0);
    Py_END_ALLOW_THREADS
    if (rc < 0)
        PyErr_SetString(PyExc_ValueError, p.err);
    else {
        Py_INCREF(Py_None);
        res = Py_None;
    }
done:
    release_tables(&bufs);
done_nobufs:
    free(p.kp64);
    free(p.xd);
    free(p.rx);
    if (has_frames) PyBuffer_Release(&fr);
    PyBuffer_Release(&k);
    PyBuffer_Release(&y);
    return res;
}

static PyObject *py_grid_decode(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *tobj;
    Py_buffer y, out;
    long long window;
    if (!PyArg_ParseTuple(args, "Oy*w*L", &tobj, &y, &out, &window)) return NULL;
    PyObject *res = NULL;
    TableBufs bufs;
    Tables t;
    Pass p;
    memset(&p, 0, sizeof(p));
    if (get_tables(tobj, &bufs, &t) < 0) goto done_nobufs;
    if (y.itemsize != 8 || out.itemsize != 8 || out.len != y.len || y.len % 8) {
        PyErr_SetString(PyExc_ValueError, "grid_decode: y and k int64 of one shape");
        goto done;
    }
    if (setup_grid_pass(&p, &t, y.len / 8, window) < 0) goto done;
    p.y = y.buf; /* read only in the decoder */
    p.k_out = out.buf;
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = run_grid_pass(&p, 1);
    Py_END_ALLOW_THREADS
    if (rc < 0)
        PyErr_SetString(PyExc_ValueError, p.err);
    else {
        Py_INCREF(Py_None);
        res = Py_None;
    }
done:
    release_tables(&bufs);
done_nobufs:
    free(p.kp64);
    free(p.xd);
    free(p.rx);
    PyBuffer_Release(&y);
    PyBuffer_Release(&out);
    return res;
}

static PyMethodDef methods[] = {
    {"encode", py_encode, METH_VARARGS,
     "encode(tables, x_f32, k_i64, y_i64_out, qs, window, frames_i64=None): the kernel's field of a rigid "
     "block into y (with frames: those rows only; the others stay k)"},
    {"decode", py_decode, METH_VARARGS,
     "decode(tables, y_i64, remainder_bytes, out_f32, qs, window) -> remainder bits read; ValueError if "
     "corrupt"},
    {"grid_encode", py_grid_encode, METH_VARARGS,
     "grid_encode(tables, k_i64, y_i64_out, window, frames_i64=None): the kernel's field of a rigid grid-first "
     "block (version 9) into y (with frames: those rows only; the others stay k)"},
    {"grid_decode", py_grid_decode, METH_VARARGS,
     "grid_decode(tables, y_i64, k_i64_out, window): the grid integers of a rigid grid-first block; "
     "ValueError if corrupt"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_crigid",
                                    "The rigid pose predictor of stream version 8 (docs/format.md 3.3.8), compiled.",
                                    -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__crigid(void) { return PyModule_Create(&module); }
