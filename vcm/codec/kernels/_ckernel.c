/* vcm compiled kernel: traversal-order spatial prediction + adaptive binary range coding of one
 * chunk in one call (stream version 3, residual modes 4-6). The bitstream is specified byte by
 * byte in docs/format.md, section 3.3.4; vcm/codec/kernels/reference.py is the same coder in
 * plain Python (the readable reference; tests check both give identical bytes).
 *
 * Integer-only but for the closed-loop quantiser, whose float64 operations (float32 x / unit, the
 * subtraction, the product with 1 / fine, a power of two, and round half to even by adding and
 * subtracting 1.5 * 2^52) are correctly rounded IEEE operations in the default rounding mode, which
 * numpy assumes too; so the generic build gives the same bits on every machine. The heavy loops
 * run with the GIL released.
 *
 * Every table index is checked before the loop; the range decoder stops at the end of its
 * buffer (reads past it are reported as overrun) and every decoded value is capped, so a
 * hostile stream cannot make the loop read or write out of bounds or overflow int64.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <stdatomic.h>
#include <string.h>

#include "rangecoder.h"

/* ------------------------------------------------------------------ prediction */
typedef struct {
    Py_ssize_t V;
    const int32_t *order, *mptr, *midx, *pptr, *pidx;
    /* optional (NULL: none): the rules merged per vertex (mergedrules.h) */
    const int32_t *gptr, *gidx, *gcoef;
} Tables;

static inline i64 floor_div(i128 num, i128 den) { /* den > 0 */
    if (num >= INT64_MIN && num <= INT64_MAX && den <= INT64_MAX) {
        i64 n = (i64)num, dd = (i64)den;
        i64 q = n / dd;
        if ((n % dd != 0) && (n < 0)) q -= 1;
        return q;
    }
    i128 q = num / den;
    if ((num % den != 0) && (num < 0)) q -= 1;
    return (i64)q;
}

static inline i64 floor_div64(i64 n, i64 d) { /* d > 0 */
    i64 q = n / d;
    return q - ((n % d != 0) & (n < 0));
}

/* Above these counts a vertex's sums may pass 63 bits (decoded values are capped at 2^50; a
 * parallelogram term is at most 3 * 2^51 for motions): the 128-bit path takes over. */
#define FAST_MEAN 1024
#define FAST_PARA 256

/* Parallelogram predictions pp[3] of the vertex at order position i (its rules exist: q > 0). */
#define ALWAYS_INLINE inline __attribute__((always_inline))

/* merged: whether t has merged rules (a constant where the caller is specialised for it, so the
 * plain loops of triangle meshes carry no extra branch). */
static ALWAYS_INLINE void para_pred_m(const Tables *t, Py_ssize_t i, const i64 *f, i64 q, i64 pp[3], int merged) {
    if (merged && t->gptr[i] < t->gptr[i + 1] && q <= FAST_PARA) { /* merged rules: the same sums */
        i64 sp[3] = {0, 0, 0};
        for (int32_t j = t->gptr[i]; j < t->gptr[i + 1]; j++) {
            const i64 *g = f + 3 * (Py_ssize_t)t->gidx[j], c = t->gcoef[j];
            sp[0] += c * g[0], sp[1] += c * g[1], sp[2] += c * g[2];
        }
        for (int a = 0; a < 3; a++) pp[a] = floor_div64(2 * sp[a] + q, 2 * q);
        return;
    }
    if (merged && t->gptr[i] < t->gptr[i + 1]) { /* more rules: 128-bit sums */
        i128 sp[3] = {0, 0, 0};
        for (int32_t j = t->gptr[i]; j < t->gptr[i + 1]; j++) {
            const i64 *g = f + 3 * (Py_ssize_t)t->gidx[j], c = t->gcoef[j];
            sp[0] += (i128)c * g[0], sp[1] += (i128)c * g[1], sp[2] += (i128)c * g[2];
        }
        for (int a = 0; a < 3; a++) pp[a] = floor_div(2 * sp[a] + q, 2 * (i128)q);
        return;
    }
    if (q <= FAST_PARA) { /* the sums fit in 63 bits */
        i64 sp[3] = {0, 0, 0};
        for (int32_t j = t->pptr[i]; j < t->pptr[i + 1]; j++) {
            const int32_t *abo = t->pidx + 3 * (Py_ssize_t)j;
            const i64 *A = f + 3 * (Py_ssize_t)abo[0], *B = f + 3 * (Py_ssize_t)abo[1], *O = f + 3 * (Py_ssize_t)abo[2];
            sp[0] += A[0] + B[0] - O[0], sp[1] += A[1] + B[1] - O[1], sp[2] += A[2] + B[2] - O[2];
        }
        for (int a = 0; a < 3; a++) pp[a] = floor_div64(2 * sp[a] + q, 2 * q);
        return;
    }
    i128 sp[3] = {0, 0, 0};
    for (int32_t j = t->pptr[i]; j < t->pptr[i + 1]; j++) {
        const int32_t *abo = t->pidx + 3 * (Py_ssize_t)j;
        const i64 *A = f + 3 * (Py_ssize_t)abo[0], *B = f + 3 * (Py_ssize_t)abo[1], *O = f + 3 * (Py_ssize_t)abo[2];
        for (int a = 0; a < 3; a++) sp[a] += (i128)A[a] + B[a] - O[a];
    }
    for (int a = 0; a < 3; a++) pp[a] = floor_div(2 * sp[a] + q, 2 * (i128)q);
}

/* The predictions (weight 0 mean, 1 average, 2 parallelogram; p[3], zero, is left as given) of
 * the 3 axes of the vertex at order position i from the field f (one frame, [V][3]). */
static inline void para_pred(const Tables *t, Py_ssize_t i, const i64 *f, i64 q, i64 pp[3]) {
    para_pred_m(t, i, f, q, pp, t->gptr != NULL);
}

static ALWAYS_INLINE void predict_all(const Tables *t, Py_ssize_t i, const i64 *f, i64 p[4][3], int merged) {
    int32_t m0 = t->mptr[i], m1 = t->mptr[i + 1];
    i64 c = m1 - m0, q = t->pptr[i + 1] - t->pptr[i];
    if (c <= FAST_MEAN) {
        i64 sm[3] = {0, 0, 0};
        for (int32_t j = m0; j < m1; j++) {
            const i64 *g = f + 3 * (Py_ssize_t)t->midx[j];
            sm[0] += g[0], sm[1] += g[1], sm[2] += g[2];
        }
        for (int a = 0; a < 3; a++) p[0][a] = p[1][a] = p[2][a] = c ? floor_div64(2 * sm[a] + c, 2 * c) : 0;
    } else {
        i128 sm[3] = {0, 0, 0};
        for (int32_t j = m0; j < m1; j++) {
            const i64 *g = f + 3 * (Py_ssize_t)t->midx[j];
            sm[0] += g[0], sm[1] += g[1], sm[2] += g[2];
        }
        for (int a = 0; a < 3; a++) p[0][a] = p[1][a] = p[2][a] = c ? floor_div(2 * sm[a] + c, 2 * (i128)c) : 0;
    }
    if (q == 0) return;
    para_pred_m(t, i, f, q, p[2], merged);
    for (int a = 0; a < 3; a++) p[1][a] = (p[0][a] + p[2][a] + 1) >> 1; /* floor((pm + pp + 1) / 2) */
}

/* The prediction of weight w only (the chunk loop's hot path; equal to predict_all's p[w]; weight
 * 3 predicts 0, for fields with no spatial correlation) and the context bucket of each axis from
 * absr (saturated |r| of the decoded neighbours, same frame). */
static ALWAYS_INLINE void predict_w(const Tables *t, Py_ssize_t i, const i64 *f, const int32_t *absr, int w, i64 pred[3],
                             int bucket[3]) {
    int32_t m0 = t->mptr[i], m1 = t->mptr[i + 1];
    i64 c = m1 - m0, q = t->pptr[i + 1] - t->pptr[i];
    int use_para = (w == 1 || w == 2) && q > 0;
    int need_mean = w == 0 || w == 1 || (w == 2 && q == 0);
    int fast = c <= FAST_MEAN; /* para_pred picks its own path */
    i64 sa[3] = {0, 0, 0}, sm[3] = {0, 0, 0};
    if (need_mean && fast) {
        for (int32_t j = m0; j < m1; j++) {
            Py_ssize_t u = 3 * (Py_ssize_t)t->midx[j];
            sa[0] += absr[u], sa[1] += absr[u + 1], sa[2] += absr[u + 2];
            sm[0] += f[u], sm[1] += f[u + 1], sm[2] += f[u + 2];
        }
    } else {
        for (int32_t j = m0; j < m1; j++) {
            Py_ssize_t u = 3 * (Py_ssize_t)t->midx[j];
            sa[0] += absr[u], sa[1] += absr[u + 1], sa[2] += absr[u + 2];
        }
    }
    if (need_mean && !fast) {
        i128 wide[3] = {0, 0, 0};
        for (int32_t j = m0; j < m1; j++) {
            const i64 *g = f + 3 * (Py_ssize_t)t->midx[j];
            wide[0] += g[0], wide[1] += g[1], wide[2] += g[2];
        }
        for (int a = 0; a < 3; a++) sm[a] = floor_div(2 * wide[a] + c, 2 * (i128)c);
    }
    for (int a = 0; a < 3; a++) {
        if (c == 0) {
            bucket[a] = N_BUCKETS - 1;
            pred[a] = 0;
            continue;
        }
        /* t = floor(4 sa / c) without dividing: L = floor(log2 t) is the largest L with
         * c * 2^L <= 4 sa, and bit L-1 of t is set iff 4 sa >= c * (2^L + 2^(L-1)). */
        i64 x = 4 * sa[a];
        int b = 0;
        if (x >= c) {
            int L = bitlen64((uint64_t)x) - bitlen64((uint64_t)c);
            if ((c << L) > x) L--;
            b = 1 + 2 * L + (L > 0 && x >= (c << L) + (c << (L - 1)));
        }
        bucket[a] = b > N_BUCKETS - 2 ? N_BUCKETS - 2 : b;
        pred[a] = !need_mean ? 0 : fast ? floor_div64(2 * sm[a] + c, 2 * c) : sm[a];
    }
    if (!use_para) return;
    i64 pp[3];
    para_pred(t, i, f, q, pp);
    /* floor((pm + pp + 1) / 2) as an arithmetic shift: both terms are below 2^53 */
    for (int a = 0; a < 3; a++) pred[a] = w == 2 ? pp[a] : (pred[a] + pp[a] + 1) >> 1;
}

static inline int32_t sat_abs(i64 r) {
    i64 x = r < 0 ? -r : r;
    return x > ABS_SAT ? ABS_SAT : (int32_t)x;
}

/* Round half to even of a double with |x| < 2^51 (the callers check |x| < 2^49 first): adding
 * 1.5 * 2^52 leaves x's nearest integer, ties to even (the sum's ulp is 1, and the constant is
 * even), and subtracting it again is exact. IEEE round-to-nearest, the default mode, which
 * Python and numpy's rint assume too; no libm call, no branch. */
static inline i64 round_even(double x) {
    const double shift = 6755399441055744.0; /* 1.5 * 2^52 */
    return (i64)((x + shift) - shift);
}

/* ------------------------------------------------------------------ chunk loop */
enum { ERR_NONE = 0, ERR_RANGE, ERR_OOM, ERR_OVERRUN, ERR_TRAILING, ERR_VALUE };
/* Vertices ahead in the traversal whose input / output rows the chunk loops prefetch: the
 * loop's long dependency chain (coder state) keeps the CPU from overlapping those misses. */
#define PREFETCH_AHEAD 16
#define R_MAX ((i64)1 << 49)

/* The closed loop's float32 ends (both NULL: the int64 / float64 interface): the encoder's
 * input x [n][V][3], its target x / unit in float64 (as numpy's x.astype(float64) / unit), and
 * the output float32(value * unit) written as each value is decoded, with its largest error
 * against x; so no n x V x 3 float64 target or int64 decoded array exists. */
typedef struct {
    const float *x;
    float *out;
    double unit;
    double err;       /* max |out - x| (encoder) */
    const float *rec; /* NULL (zero), or the base reconstruction [n][V][3]: the target is
                       * (x - rec) / unit and the output float32(value * unit + rec), in float64
                       * (as residual.py's _loop_target and apply) */
} F32Io;

/* The closed-loop target of value k from the float32 ends. */
static inline double f32_target(const F32Io *io, Py_ssize_t k) {
    return io->rec ? ((double)io->x[k] - (double)io->rec[k]) / io->unit : (double)io->x[k] / io->unit;
}

/* enc: a constant where the caller is specialised (the decoder has no x: io->x is NULL). */
static ALWAYS_INLINE void f32_put_k(F32Io *io, Py_ssize_t k, i64 val, const int enc) {
    double d = (double)val * io->unit;
    if (io->rec) d += (double)io->rec[k];
    float ov = (float)d;
    io->out[k] = ov;
    if (enc && io->x) {
        double er = fabs((double)ov - (double)io->x[k]);
        if (er > io->err) io->err = er;
    }
}

static inline void f32_put(F32Io *io, Py_ssize_t k, i64 val) { f32_put_k(io, k, val, 1); }

/* Kernel calls running now in this process (chunks coded or decoded in threads; axisloop.h). */
static atomic_int calls_in_flight;

/* Below this many values per axis a chunk is coded on the calling thread only. */
#define AXIS_THREADS_MIN 16384

/* Where a version-4 chunk begun on one thread (its axes together, chunk_run) goes on with its
 * three axes on three threads (axisloop.h): at a frame boundary once it is the only kernel call
 * left in the process (the other chunks done: a core idles otherwise). The axis loops see the
 * same values, contexts and models, so the bytes and decoded values are the same whether, and
 * wherever, it happens. chunk_run fills it and stops; the caller frees it (handoff_free). */
typedef struct {
    int armed;     /* may hand over (the call may count on two cores or more) */
    Py_ssize_t fr; /* the first frame left to the axis threads (0: not handed over) */
    Models *m;     /* the adaptive models at that frame */
    int8_t *prevr; /* the previous-frame classes, interleaved [3V] */
    i64 *prev;     /* closed loop: the decoded values of frame fr - 1, interleaved [3V] */
} Handoff;

static void handoff_free(Handoff *h) { free(h->m), free(h->prevr), free(h->prev); }

/* Chunks handed over so far in this process (handoffs(): for the tests, which check that the
 * hand-over happened where they compare its bytes). */
static atomic_long handoff_count;
/* 0: hand over as below; k > 0: at frame k of every call that may, whatever else runs (set by
 * handoff_at(), for the tests and the fuzzer: the path then runs on any chunk). */
static atomic_int handoff_test_frame;

/* Whether a chunk of n frames that may hand over does so before frame fr: once it is the only
 * kernel call running, with enough values left to pay for the threads. */
static inline int handoff_now(Py_ssize_t fr, Py_ssize_t n, Py_ssize_t V) {
    int forced = atomic_load(&handoff_test_frame);
    if (forced) return fr == forced;
    return (n - fr) * V >= AXIS_THREADS_MIN && atomic_load(&calls_in_flight) == 1;
}

/* One chunk, frame by frame, vertices in traversal order (the axes of a vertex one after the
 * other: version 3 codes them all with one coder, version 4 on one thread with three). Grid-first (fine == 0): the field
 * y[n][V][3] (already differenced in time) is predicted in space; the encoder (e) codes
 * y - prediction, the decoder (d) writes prediction + residual into y. Closed loop (fine >= 1):
 * frame 0 is predicted in space, later frames as the previous decoded frame plus the
 * neighbours' decoded motion; the encoder quantises its target X[n][V][3] (fine-grid units) to
 * `fine` units inside the loop; both write the decoded fine-grid values into y. With io (closed
 * loop only), the target comes from io->x and the output goes to io->out; y may be NULL then
 * (two frames of decoded values are kept instead). */
/* ENC (encode, es given, else decode, ds), FINE (fine >= 1), IO (io given) and SPLIT (three distinct
 * coders, version 4; version 3 passes one coder three times) are constants in each of chunk_run's
 * specialisations, so that the hot loop carries no test of them. With SPLIT the three coders'
 * states are copied into locals for each frame (and back after it): no store through the loop's
 * int8 / int32 arrays can then alias them, so the compiler keeps them out of memory. */
static ALWAYS_INLINE int chunk_run_k(const Tables *t, Py_ssize_t n, i64 fine, int w0, int w1, const double *X,
                                     Enc *const es[3], Dec *const ds[3], i64 *y, F32Io *io, Handoff *h,
                                     const int ENC, const int FINE, const int IO, const int SPLIT) {
    Py_ssize_t V = t->V;
    const double inv_fine = fine ? 1.0 / (double)fine : 0.0; /* fine is a power of two: exact */
    Models *m = (Models *)malloc(sizeof(Models));
    int32_t *absr = (int32_t *)calloc((size_t)(3 * V + 1), sizeof(int32_t));
    int8_t *prevr = (int8_t *)malloc((size_t)(3 * V + 1));
    i64 *dx = fine ? (i64 *)calloc((size_t)(3 * V + 1), sizeof(i64)) : NULL;
    i64 *ring = (fine && !y) ? (i64 *)malloc(sizeof(i64) * (size_t)(6 * V + 1)) : NULL;
    /* float32 ends: each frame's targets are formed in one sequential pass before its loop and its
     * float32 output written in one after it (the same IEEE operations per value as f32_target /
     * f32_put in the loop, and the maximum error does not depend on the order): the loop then
     * reads one scattered double instead of the input and the base, and stores no float32 */
    double *tgt = (ENC && IO) ? (double *)malloc(sizeof(double) * (size_t)(3 * V + 1)) : NULL;
    int err = (!m || !absr || !prevr || (fine && !dx) || (fine && !y && !ring) || (!fine && !y) || (ENC && IO && !tgt))
                  ? ERR_OOM : ERR_NONE;
    Enc el[3];
    Dec dl[3];
    /* the float64 target (the closed-loop encoder without float32 ends), or NULL: io->x / io->unit */
    const double *tx = (ENC && FINE && !IO) ? X : NULL;
    if (!err) {
        models_init(m);
        memset(prevr, 3 * 4, (size_t)(3 * V)); /* previous class 3 (none), sign 0, as pc * 4 + sc */
        if (y && (!ENC || FINE)) memset(y, 0, sizeof(i64) * (size_t)(n * 3 * V));
    }
    for (Py_ssize_t fr = 0; fr < n && !err; fr++) {
        i64 *cur = ring ? ring + (fr & 1) * 3 * V : y + fr * 3 * V;
        if (ring) memset(cur, 0, sizeof(i64) * (size_t)(3 * V)); /* as the zeroed y */
        const i64 *prv = (fine && fr) ? (ring ? ring + ((fr + 1) & 1) * 3 * V : cur - 3 * V) : NULL;
        const i64 *field = prv ? dx : cur;
        int w = fr == 0 ? w0 : w1;
        if (h && h->armed && fr > 0 && handoff_now(fr, n, V)) {
            /* the models and classes move to the hand-over; the closed loop's previous frame is
             * copied (grid-first carries no frame over) */
            if (!fine || (h->prev = (i64 *)malloc(sizeof(i64) * (size_t)(3 * V + 1))) != NULL) {
                if (fine) memcpy(h->prev, prv, sizeof(i64) * (size_t)(3 * V));
                h->m = m, h->prevr = prevr, m = NULL, prevr = NULL, h->fr = fr;
                break;
            }
        }
        if (ENC && IO)
            for (Py_ssize_t k = 0; k < 3 * V; k++) tgt[k] = f32_target(io, fr * 3 * V + k);
        for (int a = 0; SPLIT && a < 3; a++) {
            if (ENC) el[a] = *es[a];
            else dl[a] = *ds[a];
        }
        for (Py_ssize_t i = 0; i < V && !err; i++) {
            Py_ssize_t v = t->order[i];
            if (i + PREFETCH_AHEAD < V) { /* the traversal's order scatters these rows: fetch them early */
                Py_ssize_t o2 = 3 * (Py_ssize_t)t->order[i + PREFETCH_AHEAD];
                if (ENC && FINE && !IO) __builtin_prefetch(tx + fr * 3 * V + o2);
                else if (ENC && IO) __builtin_prefetch(tgt + o2);
                if (prv) __builtin_prefetch(prv + o2);
                __builtin_prefetch(cur + o2, 1);
            }
            i64 pred[3];
            int bucket[3];
            predict_w(t, i, field, absr, w, pred, bucket);
#pragma GCC unroll 3
            for (int a = 0; a < 3; a++) {
                Py_ssize_t o = 3 * v + a;
                i64 base = prv ? prv[o] + pred[a] : pred[a];
                int pk = prevr[o];
                i64 r;
                if (ENC) {
                    if (FINE) {
                        double xt = IO ? tgt[o] : tx[fr * 3 * V + o];
                        double z = (xt - (double)base) * inv_fine; /* == the division by fine */
                        r = (z > -(double)R_MAX && z < (double)R_MAX) ? round_even(z) : R_MAX;
                    } else {
                        r = cur[o] - base;
                    }
                    if (r >= R_MAX || r <= -R_MAX) {
                        err = ERR_RANGE;
                        break;
                    }
                    enc_value(SPLIT ? &el[a] : es[a], m, a, bucket[a], pk >> 2, pk & 3, r);
                } else {
                    r = dec_value(SPLIT ? &dl[a] : ds[a], m, a, bucket[a], pk >> 2, pk & 3);
                }
                if (FINE || !ENC) {
                    i64 val = base + (FINE ? fine : 1) * r;
                    if (val > VALUE_CAP || val < -VALUE_CAP) {
                        err = ENC ? ERR_RANGE : ERR_VALUE;
                        break;
                    }
                    cur[o] = val;
                    if (prv) dx[o] = val - prv[o];
                }
                absr[o] = sat_abs(r);
                prevr[o] = (int8_t)(prev_class(r) * 4 + sign_class(r));
            }
            if (!ENC && SPLIT && (dl[0].overrun | dl[1].overrun | dl[2].overrun)) err = ERR_OVERRUN;
            if (!ENC && !SPLIT && ds[0]->overrun) err = ERR_OVERRUN;
        }
        for (int a = 0; SPLIT && a < 3; a++) {
            if (ENC) *es[a] = el[a];
            else *ds[a] = dl[a];
        }
        if (IO && !err)
            for (Py_ssize_t k = 0; k < 3 * V; k++) f32_put_k(io, fr * 3 * V + k, cur[k], ENC);
        if (ENC && fr == 0 && !err)
            for (int a = 0; a < 3; a++) es[a]->first_len = enc_flushed_len(es[a]);
    }
    free(m), free(absr), free(prevr), free(dx), free(ring), free(tgt);
    return err;
}

static int chunk_run(const Tables *t, Py_ssize_t n, i64 fine, int w0, int w1, const double *X, Enc *const es[3],
                     Dec *const ds[3], i64 *y, F32Io *io, Handoff *h) {
#define CHUNK_RUN(E, F, I) (split ? chunk_run_k(t, n, fine, w0, w1, X, es, ds, y, io, h, E, F, I, 1) \
                                  : chunk_run_k(t, n, fine, w0, w1, X, es, ds, y, io, h, E, F, I, 0))
    if (es) {
        const int split = es[0] != es[1];
        if (!fine) return CHUNK_RUN(1, 0, 0);
        if (!io) return CHUNK_RUN(1, 1, 0);
        return CHUNK_RUN(1, 1, 1);
    }
    const int split = ds[0] != ds[1];
    if (!fine) return CHUNK_RUN(0, 0, 0);
    if (!io) return CHUNK_RUN(0, 1, 0);
    return CHUNK_RUN(0, 1, 1);
#undef CHUNK_RUN
}

#define NARROW ((uint64_t)1 << 62)
#define IS_NARROW(v) ((uint64_t)(v) + NARROW < 2 * NARROW) /* -2^62 <= v < 2^62, unsigned: no overflow */

/* Traversal positions per block of grid_cost's vertex sample (a stride of k counts blocks
 * 0, k, 2k, ...: every part of the traversal, in runs long enough for the prefetch). */
#define COST_BLOCK 64

/* Whether the prediction of the vertex at order position i reads a vertex marked in nz (a nonzero
 * row of the field): its neighbours decoded before it (the mean) and the vertices of its
 * parallelogram rules, the merged ones where predict_all uses those (mergedrules.h; a vertex whose
 * coefficients cancel there reads as none). */
static ALWAYS_INLINE int reads_nonzero(const Tables *t, Py_ssize_t i, const uint8_t *nz, int merged) {
    uint8_t any = 0;
    for (int32_t j = t->mptr[i]; j < t->mptr[i + 1]; j++) any |= nz[t->midx[j]];
    if (merged && t->gptr[i] < t->gptr[i + 1]) {
        for (int32_t j = t->gptr[i]; j < t->gptr[i + 1]; j++) any |= nz[t->gidx[j]];
    } else {
        const int32_t *abo = t->pidx + 3 * (Py_ssize_t)t->pptr[i], *end = t->pidx + 3 * (Py_ssize_t)t->pptr[i + 1];
        for (; abo < end; abo++) any |= nz[*abo];
    }
    return any != 0;
}

/* One frame f of grid_cost's sums where few of its vertices are nonzero (nz marks them): a
 * position whose vertex and every vertex its prediction reads are zero has residual 0 under every
 * weight (the mean floor((0 + c) / 2c), the parallelogram floor((0 + q) / 2q), their average
 * (0 + 0 + 1) >> 1 and weight 3 are all 0), so its three values add exactly 1 each to every sum
 * without being predicted; the other positions are summed as in a dense frame. A lag chunk,
 * which replays its key chunk, has 0.1-1 % of its vertices nonzero on horse-gallop; a settled
 * cloth's rows 4-40 %. Out of line, with its own sums: the dense loop stays the code it was. */
static __attribute__((noinline)) void grid_cost_sparse(const Tables *t, const i64 *f, const uint8_t *nz, i64 out[4],
                                                     Py_ssize_t run, Py_ssize_t jump) {
    const int merged = t->gptr != NULL;
    Py_ssize_t V = t->V;
    i64 acc[4] = {0, 0, 0, 0};
    for (Py_ssize_t i0 = 0; i0 < V; i0 += jump) {
        const Py_ssize_t end = i0 + run < V ? i0 + run : V;
        for (Py_ssize_t i = i0; i < end; i++) {
            Py_ssize_t v = t->order[i];
            if (!nz[v] && !reads_nonzero(t, i, nz, merged)) {
                acc[0] += 3, acc[1] += 3, acc[2] += 3, acc[3] += 3;
                continue;
            }
            i64 p[4][3];
            p[3][0] = p[3][1] = p[3][2] = 0;
            predict_all(t, i, f, p, merged);
#pragma GCC unroll 4
            for (int w = 0; w < 4; w++)
#pragma GCC unroll 3
                for (int a = 0; a < 3; a++) { /* as in grid_cost_m */
                    i64 fv = f[3 * v + a], pv = p[w][a];
                    uint64_t mag;
                    if (IS_NARROW(fv) && IS_NARROW(pv)) {
                        i64 r = fv - pv;
                        mag = (uint64_t)(r < 0 ? -r : r);
                    } else {
                        i128 r = (i128)fv - pv;
                        mag = (uint64_t)(r < 0 ? -r : r);
                    }
                    acc[w] += 2 * (63 - __builtin_clzll(mag | 1) + (mag != 0)) + 1;
                }
        }
    }
    for (int w = 0; w < 4; w++) out[w] = acc[w];
}

/* Size proxy of the spatial residuals of y[n][V][3] for the four predictor weights: the sum
 * over values of an Exp-Golomb length (1 for 0, 2 * bitlen(|r|) + 1 otherwise), over the
 * traversal positions of every stride-th block of COST_BLOCK (stride 1: all). A residual
 * depends only on the field's values, so the sample's sums are those positions' exact terms.
 * Rows with few nonzero vertices go to grid_cost_sparse (the same sums). */
static ALWAYS_INLINE void grid_cost_m(const Tables *t, Py_ssize_t n, const i64 *y, i64 cost[4], int merged,
                                      Py_ssize_t stride) {
    Py_ssize_t V = t->V;
    /* local sums (cost may alias y: stored through it, every addition would wait on the last) */
    i64 acc[4] = {0, 0, 0, 0};
    const Py_ssize_t run = stride > 1 ? COST_BLOCK : V, jump = stride > 1 ? COST_BLOCK * stride : V;
    uint8_t *nz = (uint8_t *)malloc((size_t)V + 1); /* NULL (out of memory): every row dense, the same sums */
    /* Sparse where the nonzero vertices times the vertices a prediction reads (1 + the mean's and
     * the rules' reads per position) are at most 2 V: a nonzero vertex makes about that many
     * positions need their prediction, and checking a position that needs it anyway costs about as
     * much as predicting it. */
    const i64 reads = 1 + ((i64)t->mptr[V] + (merged ? (i64)t->gptr[V] : 3 * (i64)t->pptr[V])) / (V ? V : 1);
    const i64 limit = 2 * (i64)V;
    for (Py_ssize_t fr = 0; fr < n; fr++) {
        const i64 *f = y + fr * 3 * V;
        if (nz) { /* the scan stops once the row is known to be dense */
            Py_ssize_t count = 0, v = 0;
            for (; v < V && count * reads <= limit; v++) {
                uint8_t m = (f[3 * v] | f[3 * v + 1] | f[3 * v + 2]) != 0;
                nz[v] = m, count += m;
            }
            if (v == V && count * reads <= limit) {
                /* its own sums: acc's address taken would keep acc in memory in the dense loop */
                i64 part[4] = {0, 0, 0, 0};
                grid_cost_sparse(t, f, nz, part, run, jump);
                for (int w = 0; w < 4; w++) acc[w] += part[w];
                continue;
            }
        }
        for (Py_ssize_t i0 = 0; i0 < V; i0 += jump) {
            const Py_ssize_t end = i0 + run < V ? i0 + run : V;
            for (Py_ssize_t i = i0; i < end; i++) {
                Py_ssize_t v = t->order[i];
                if (i + PREFETCH_AHEAD < end) __builtin_prefetch(f + 3 * (Py_ssize_t)t->order[i + PREFETCH_AHEAD]);
                i64 p[4][3]; /* predict_all writes p[0..2]; weight 3 predicts 0 (no initialiser: it compiled
                              * to a string store per vertex, a seventh of grid_cost's time on samba) */
                p[3][0] = p[3][1] = p[3][2] = 0;
                predict_all(t, i, f, p, merged);
                /* unrolled: p and acc then live in registers, not in memory */
    #pragma GCC unroll 4
                for (int w = 0; w < 4; w++)
    #pragma GCC unroll 3
                    for (int a = 0; a < 3; a++) {
                        i64 fv = f[3 * v + a], pv = p[w][a];
                        uint64_t mag;
                        if (IS_NARROW(fv) && IS_NARROW(pv)) {
                            i64 r = fv - pv; /* both within +-2^62: the difference fits in 64 bits */
                            mag = (uint64_t)(r < 0 ? -r : r);
                        } else {
                            i128 r = (i128)fv - pv;
                            mag = (uint64_t)(r < 0 ? -r : r);
                        }
                        /* 2 bitlen(mag) + 1 (1 for a zero), without a branch on the zeros: for
                         * mag >= 1, 63 - clz(mag | 1) + 1 is bitlen(mag); for 0 it is 0 */
                        acc[w] += 2 * (63 - __builtin_clzll(mag | 1) + (mag != 0)) + 1;
                    }
            }
        }
    }
    free(nz);
    for (int w = 0; w < 4; w++) cost[w] = acc[w];
}

static void grid_cost(const Tables *t, Py_ssize_t n, const i64 *y, i64 cost[4], Py_ssize_t stride) {
    if (t->gptr) grid_cost_m(t, n, y, cost, 1, stride);
    else grid_cost_m(t, n, y, cost, 0, stride);
}

/* ------------------------------------------------------------------ Python glue */
typedef struct {
    Py_buffer b[5];
    int n;
} Bufs;

static void bufs_release(Bufs *bs) {
    for (int i = 0; i < bs->n; i++) PyBuffer_Release(&bs->b[i]);
    bs->n = 0;
}

/* Whether every a[j] is in [0, V) (V < 2^31): unsigned comparisons OR-ed together with no exit
 * inside the loop, 8 indices at a time in GCC / Clang vectors (SSE2 on x86, NEON on ARM; the
 * scalar loop elsewhere and for the tail). The rule indices are checked on every call: 1.2 M on
 * the tetrahedral softbody, where the loop that stopped at the first bad index was 0.6 ms of
 * set-up per call (GCC's -O2 does not vectorise it: the trip count is unknown). */
static int indices_below(const int32_t *a, Py_ssize_t n, Py_ssize_t V) {
    const uint32_t lim = (uint32_t)V;
    uint32_t bad = 0;
    Py_ssize_t j = 0;
#if defined(__GNUC__)
    typedef uint32_t u32x4 __attribute__((vector_size(16)));
    typedef int32_t i32x4 __attribute__((vector_size(16)));
    const u32x4 vl = {lim, lim, lim, lim};
    i32x4 acc0 = {0, 0, 0, 0}, acc1 = {0, 0, 0, 0};
    for (; j + 8 <= n; j += 8) {
        u32x4 x0, x1;
        memcpy(&x0, a + j, sizeof x0), memcpy(&x1, a + j + 4, sizeof x1);
        acc0 |= (x0 >= vl), acc1 |= (x1 >= vl);
    }
    acc0 |= acc1;
    bad = (uint32_t)(acc0[0] | acc0[1] | acc0[2] | acc0[3]);
#endif
    for (; j < n; j++) bad |= (uint32_t)((uint32_t)a[j] >= lim);
    return !bad;
}

/* Validate the traversal tables (all int32): order a permutation of [0, V), pointer arrays
 * monotone from 0 to the index lengths, every index in [0, V). */
static int tables_check(Tables *t, Bufs *bs) {
    Py_ssize_t V = bs->b[0].len / 4;
    if (bs->b[0].len % 4 || bs->b[1].len != 4 * (V + 1) || bs->b[3].len != 4 * (V + 1) || bs->b[2].len % 4 ||
        bs->b[4].len % 12 || V >= INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "traversal tables have inconsistent sizes");
        return -1;
    }
    t->V = V;
    t->gptr = t->gidx = t->gcoef = NULL;
    t->order = (const int32_t *)bs->b[0].buf;
    t->mptr = (const int32_t *)bs->b[1].buf;
    t->midx = (const int32_t *)bs->b[2].buf;
    t->pptr = (const int32_t *)bs->b[3].buf;
    t->pidx = (const int32_t *)bs->b[4].buf;
    Py_ssize_t nm = bs->b[2].len / 4, np_ = bs->b[4].len / 12;
    int ok = 1;
    Py_BEGIN_ALLOW_THREADS
    uint8_t *seen = (uint8_t *)calloc((size_t)V + 1, 1);
    if (!seen) ok = 0;
    for (Py_ssize_t i = 0; ok && i < V; i++) {
        int32_t v = t->order[i];
        if (v < 0 || v >= V || seen[v]) ok = 0;
        else seen[v] = 1;
    }
    free(seen);
    if (ok && (t->mptr[0] != 0 || t->mptr[V] != nm || t->pptr[0] != 0 || t->pptr[V] != np_)) ok = 0;
    for (Py_ssize_t i = 0; ok && i < V; i++)
        if (t->mptr[i] > t->mptr[i + 1] || t->pptr[i] > t->pptr[i + 1]) ok = 0;
    if (ok) ok = indices_below(t->midx, nm, V); /* the rules' indices: rules_ok, once the merged rules are known */
    Py_END_ALLOW_THREADS
    if (!ok) {
        PyErr_SetString(PyExc_ValueError, "traversal tables are invalid");
        return -1;
    }
    return 0;
}

static void merged_from_capsule(PyObject *cap, Tables *t);

/* Whether the rule indices a call can read are in [0, V): all of them, or, with merged rules
 * from a capsule (mergedrules.h), those of the positions that have none. A merged position's
 * prediction reads its merged vertices (every one < V, checked when they were built from checked
 * tables) and never its rules: a tetrahedral mesh's calls then check a few per cent of the rules
 * (the softbody's 1.18 M rule indices were 0.14 ms of each call's set-up once vectorised). */
static int rules_ok(const Tables *t) {
    Py_ssize_t V = t->V;
    if (!t->gptr) return indices_below(t->pidx, 3 * (Py_ssize_t)t->pptr[V], V);
    for (Py_ssize_t i = 0; i < V;) {
        if (t->gptr[i] < t->gptr[i + 1]) {
            i++;
            continue;
        }
        Py_ssize_t end = i + 1; /* a run of positions without merged rules: their rules are contiguous */
        while (end < V && t->gptr[end] == t->gptr[end + 1]) end++;
        Py_ssize_t a = 3 * (Py_ssize_t)t->pptr[i], b = 3 * (Py_ssize_t)t->pptr[end];
        if (!indices_below(t->pidx + a, b - a, V)) return 0;
        i = end;
    }
    return 1;
}

/* tables: 5 int32 buffers (order, mptr, midx, pptr, pidx), checked on every call; a sixth item,
 * None or merged_rules()'s capsule of the same tables, gives the merged rules built once (and then
 * only the rules of positions without merged ones are checked: rules_ok). */
static int get_tables(PyObject *tab, Tables *t, Bufs *bs) {
    bs->n = 0;
    if (!PyTuple_Check(tab) || (PyTuple_GET_SIZE(tab) != 5 && PyTuple_GET_SIZE(tab) != 6)) {
        PyErr_SetString(PyExc_TypeError, "tables must be a 5-tuple of int32 buffers (and the merged rules)");
        return -1;
    }
    for (int i = 0; i < 5; i++) {
        if (PyObject_GetBuffer(PyTuple_GET_ITEM(tab, i), &bs->b[i], PyBUF_C_CONTIGUOUS) < 0) {
            bufs_release(bs);
            return -1;
        }
        bs->n++;
    }
    if (tables_check(t, bs) < 0) {
        bufs_release(bs);
        return -1;
    }
    if (PyTuple_GET_SIZE(tab) == 6) merged_from_capsule(PyTuple_GET_ITEM(tab, 5), t);
    int ok;
    Py_BEGIN_ALLOW_THREADS
    ok = rules_ok(t);
    Py_END_ALLOW_THREADS
    if (!ok) {
        bufs_release(bs);
        PyErr_SetString(PyExc_ValueError, "traversal tables are invalid");
        return -1;
    }
    return 0;
}

static PyObject *raise_err(int err) {
    switch (err) {
    case ERR_RANGE: PyErr_SetString(PyExc_OverflowError, "residual out of the coder's range"); break;
    case ERR_OOM: PyErr_NoMemory(); break;
    case ERR_OVERRUN: PyErr_SetString(PyExc_ValueError, "range-coded data ends early (truncated or corrupt)"); break;
    case ERR_TRAILING: PyErr_SetString(PyExc_ValueError, "range-coded data does not end where expected"); break;
    case ERR_VALUE: PyErr_SetString(PyExc_ValueError, "decoded value out of range (corrupt)"); break;
    default: PyErr_SetString(PyExc_RuntimeError, "kernel error");
    }
    return NULL;
}

#include "axisloop.h"
#include "mergedrules.h"

/* The merged rules of t where they pay: meshes with 4 rules per vertex or more on average
 * (tetrahedral: ~96; triangle meshes, ~2, keep the plain loop and no extra branch); t unchanged
 * when out of memory (the plain rules give the same values). */
static void use_merged(Tables *t, Merged *g) {
    if (t->gptr || (i64)t->pptr[t->V] < 4 * (i64)t->V) return; /* built once already (merged_rules) */
    if (merged_build(t, g) == 0 && g->ptr[t->V] > 0) t->gptr = g->ptr, t->gidx = g->idx, t->gcoef = g->coef;
}

/* The merged rules of one set of tables, built once (merged_rules) instead of in every call:
 * on the tetrahedral softbody the build was 0.4 ms of each call's 0.5 ms of set-up. The capsule
 * owns its arrays; a call uses them only for tables of the same vertex and rule counts (every
 * merged index is a vertex < V, checked when built, so other tables of those counts could get
 * other values, never a read out of bounds: the caller keeps the capsule with its own tables). */
#define MERGED_CAPSULE "vcm.codec.kernels.merged_rules"

typedef struct {
    Py_ssize_t V;
    i64 n_rules; /* pptr[V] of the tables it was built from */
    Merged g;
} MergedHold;

static void merged_capsule_free(PyObject *cap) {
    MergedHold *h = (MergedHold *)PyCapsule_GetPointer(cap, MERGED_CAPSULE);
    if (h) merged_free(&h->g), free(h);
}

static void merged_from_capsule(PyObject *cap, Tables *t) {
    if (!PyCapsule_IsValid(cap, MERGED_CAPSULE)) return; /* None (or anything else): built per call */
    const MergedHold *h = (const MergedHold *)PyCapsule_GetPointer(cap, MERGED_CAPSULE);
    if (h && h->V == t->V && h->n_rules == (i64)t->pptr[t->V])
        t->gptr = h->g.ptr, t->gidx = h->g.idx, t->gcoef = h->g.coef;
}

/* merged_rules(tables) -> a capsule of the tables' merged rules for the tables' sixth item, or None
 * where no call would merge them (fewer than 4 rules per vertex, no vertex with MERGE_MIN_RULES, or
 * out of memory: the plain rules give the same values). */
static PyObject *py_merged_rules(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *tab;
    if (!PyArg_ParseTuple(args, "O", &tab)) return NULL;
    Tables t;
    Bufs bs;
    if (get_tables(tab, &t, &bs) < 0) return NULL;
    MergedHold *h = NULL;
    if ((i64)t.pptr[t.V] >= 4 * (i64)t.V && (h = (MergedHold *)calloc(1, sizeof(MergedHold)))) {
        h->V = t.V, h->n_rules = (i64)t.pptr[t.V];
        int built;
        Py_BEGIN_ALLOW_THREADS
        built = merged_build(&t, &h->g) == 0 && h->g.ptr[t.V] > 0;
        Py_END_ALLOW_THREADS
        if (!built) merged_free(&h->g), free(h), h = NULL;
    }
    bufs_release(&bs);
    if (!h) Py_RETURN_NONE;
    PyObject *cap = PyCapsule_New(h, MERGED_CAPSULE, merged_capsule_free);
    if (!cap) merged_free(&h->g), free(h);
    return cap;
}

/* code_chunk(encode, src, n, tables, fine, w0, w1, out[, split, cores, want_first])
 *   encode 1: src = y (int64, fine 0) or X (float64, fine >= 1); returns the coded bytes;
 *             out (writable int64 [n*V*3]) receives the decoded values when fine >= 1.
 *   encode 0: src = coded bytes; out receives the decoded values; returns None.
 *   split 0: version 3's one coder over the chunk; 1: version 4's three axis substreams,
 *   coded on three threads when the cores allow (call_threads; the same bytes for any).
 *   want_first 1 (encode, n >= 1): returns (bytes, the length of the same call on frame 0 alone).
 *   unit > 0 (closed loop only: fine >= 1): the float32 ends (F32Io). Encode: src = float32 x, the
 *   target x / unit; out (writable float32 [n*V*3]) receives float32(decoded * unit); returns
 *   (bytes, frame-0 length, max |out - x|). Decode: out is that float32 array; returns None.
 *   rec (float32 [n*V*3], with unit > 0 only; None: zero): a base reconstruction, the target
 *   (x - rec) / unit and the output float32(decoded * unit + rec) (F32Io). */
static PyObject *py_code_chunk(PyObject *self, PyObject *args) {
    (void)self;
    int encode, w0, w1, split = 0, threads = 1, want_first = 0;
    double unit = 0.0;
    Py_buffer src, ob = {0};
    Py_ssize_t n;
    long long fine;
    PyObject *tab, *out, *reco = Py_None;
    if (!PyArg_ParseTuple(args, "py*nOLiiO|pipdO", &encode, &src, &n, &tab, &fine, &w0, &w1, &out, &split, &threads,
                          &want_first, &unit, &reco))
        return NULL;
    Tables t;
    Bufs bs;
    bs.n = 0;
    int has_out = out != Py_None;
    const char *bad = NULL;
    const int f32 = unit > 0.0; /* NaN: not float32 mode (and refused below as no unit) */
    if (!(unit >= 0.0)) {
        PyBuffer_Release(&src);
        PyErr_SetString(PyExc_ValueError, "unit must be a positive number");
        return NULL;
    }
    if (has_out && PyObject_GetBuffer(out, &ob, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&src);
        return NULL;
    }
    const int has_rec = reco != Py_None;
    Py_buffer rb = {0};
    if (has_rec && PyObject_GetBuffer(reco, &rb, PyBUF_C_CONTIGUOUS) < 0) {
        PyBuffer_Release(&src);
        if (has_out) PyBuffer_Release(&ob);
        return NULL;
    }
    if (w0 < 0 || w0 > 3 || w1 < 0 || w1 > 3) bad = "unknown predictor weight";
    else if (fine < 0 || fine > 256 || (fine & (fine - 1))) bad = "fine-grid factor out of range";
    else if (get_tables(tab, &t, &bs) < 0) bad = "";
    else if (n < 0 || n > PY_SSIZE_T_MAX / (24 * (t.V + 1))) bad = "frame count out of range";
    else if (f32 && (!fine || !(unit < INFINITY))) bad = "float32 output needs a closed loop and a finite unit";
    else if ((has_out && ob.len != n * 3 * t.V * (f32 ? 4 : 8)) || ((!encode || fine) && !has_out))
        bad = f32 ? "output buffer does not match n x V x 3 float32" : "output buffer does not match n x V x 3 int64";
    else if (encode && src.len != n * 3 * t.V * (f32 ? 4 : 8)) bad = "input buffer does not match n x V x 3";
    else if (has_rec && (!f32 || rb.len != n * 3 * t.V * 4))
        bad = "reconstruction buffer needs the float32 ends and n x V x 3 float32";
    if (bad) {
        PyBuffer_Release(&src), bufs_release(&bs);
        if (has_out) PyBuffer_Release(&ob);
        if (has_rec) PyBuffer_Release(&rb);
        if (*bad) PyErr_SetString(PyExc_ValueError, bad);
        return NULL;
    }
    int err;
    Enc e;
    Dec d;
    uint8_t *blob = NULL;
    size_t blob_len = 0, first_len = 0;
    Merged g = {NULL, NULL, NULL};
    F32Io io = {f32 && encode ? (const float *)src.buf : NULL, f32 ? (float *)ob.buf : NULL, unit, 0.0,
                has_rec ? (const float *)rb.buf : NULL};
    F32Io *iop = f32 ? &io : NULL;
    i64 *yout = (has_out && !f32) ? (i64 *)ob.buf : NULL;
    Py_BEGIN_ALLOW_THREADS
    use_merged(&t, &g);
    const int cores = threads;
    threads = call_threads(cores);
    if (split && encode) {
        err = split_encode(&t, n, fine, w0, w1, src.buf, yout, threads, cores, &blob, &blob_len, &first_len, iop);
    } else if (split) {
        err = split_decode(&t, n, fine, w0, w1, (const uint8_t *)src.buf, (size_t)src.len, yout, threads, cores,
                           iop);
    } else if (encode) {
        enc_init(&e);
        i64 *y = fine ? yout : (i64 *)src.buf; /* grid-first encoding only reads y */
        Enc *const es[3] = {&e, &e, &e};
        err = e.oom ? ERR_OOM : chunk_run(&t, n, fine, w0, w1, f32 ? NULL : (const double *)src.buf, es, NULL, y, iop,
                                          NULL);
        if (!err) {
            first_len = e.first_len;
            enc_flush(&e);
            if (e.oom) err = ERR_OOM;
        }
        blob = e.buf, blob_len = e.len;
    } else {
        dec_init(&d, (const uint8_t *)src.buf, (size_t)src.len);
        Dec *const ds[3] = {&d, &d, &d};
        err = chunk_run(&t, n, fine, w0, w1, NULL, NULL, ds, yout, iop, NULL);
        if (!err && d.overrun) err = ERR_OVERRUN;
        if (!err && d.pos != d.len) err = ERR_TRAILING;
    }
    merged_free(&g);
    call_done();
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&src), bufs_release(&bs);
    if (has_out) PyBuffer_Release(&ob);
    if (has_rec) PyBuffer_Release(&rb);
    PyObject *res = NULL;
    if (encode && !err) res = PyBytes_FromStringAndSize((const char *)blob, (Py_ssize_t)blob_len);
    free(blob);
    if (err) return raise_err(err);
    if (!encode) Py_RETURN_NONE;
    if (f32 && res) return Py_BuildValue("(Nnd)", res, (Py_ssize_t)(n ? first_len : blob_len), io.err);
    if (want_first && res) {
        PyObject *pair = Py_BuildValue("(Nn)", res, (Py_ssize_t)(n ? first_len : blob_len));
        return pair;
    }
    return res;
}

/* grid_cost(y: int64 [n*V*3], n, tables[, cores[, stride]]) -> (cost_w0, cost_w1, cost_w2, cost_w3)
 *   stride k >= 1: the sum over the traversal positions of blocks 0, k, 2k, ... of COST_BLOCK. */
static PyObject *py_grid_cost(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer yb;
    Py_ssize_t n, stride = 1;
    PyObject *tab;
    int threads = 1;
    if (!PyArg_ParseTuple(args, "y*nO|in", &yb, &n, &tab, &threads, &stride)) return NULL;
    if (stride < 1) {
        PyBuffer_Release(&yb);
        PyErr_SetString(PyExc_ValueError, "grid_cost: stride must be >= 1");
        return NULL;
    }
    Tables t;
    Bufs bs;
    if (get_tables(tab, &t, &bs) < 0) {
        PyBuffer_Release(&yb);
        return NULL;
    }
    if (n < 0 || n > PY_SSIZE_T_MAX / (24 * (t.V + 1)) || yb.len != n * 3 * t.V * 8) {
        PyBuffer_Release(&yb), bufs_release(&bs);
        PyErr_SetString(PyExc_ValueError, "value buffer does not match n x V x 3 int64");
        return NULL;
    }
    if (stride > t.V) stride = t.V > 1 ? t.V : 1; /* one block either way; no overflow of the jump */
    i64 cost[4];
    Merged g = {NULL, NULL, NULL};
    Py_BEGIN_ALLOW_THREADS
    use_merged(&t, &g);
    grid_cost_threads(&t, n, (const i64 *)yb.buf, cost, call_threads(threads), stride);
    call_done();
    merged_free(&g);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&yb), bufs_release(&bs);
    return Py_BuildValue("(LLLL)", (long long)cost[0], (long long)cost[1], (long long)cost[2], (long long)cost[3]);
}

#include "gridpass.h"
#include "traversal.h"

/* handoffs() -> the chunks handed over to the axis threads so far (Handoff) */
static PyObject *py_handoffs(PyObject *self, PyObject *args) {
    (void)self, (void)args;
    return PyLong_FromLong(atomic_load(&handoff_count));
}

/* handoff_at(k) -> the previous setting: 0 hands over as the calls in flight decide; k >= 1
 * makes every call that begins on one thread with two cores or more hand over at frame k. */
static PyObject *py_handoff_at(PyObject *self, PyObject *args) {
    (void)self;
    int k;
    if (!PyArg_ParseTuple(args, "i", &k)) return NULL;
    if (k < 0) {
        PyErr_SetString(PyExc_ValueError, "hand-over frame must be >= 0");
        return NULL;
    }
    return PyLong_FromLong(atomic_exchange(&handoff_test_frame, k));
}

#ifdef VCM_PROFILE
/* profile_counts(reset) -> the decision counters of rangecoder.h (a profiling build only) */
static PyObject *py_profile_counts(PyObject *self, PyObject *args) {
    (void)self;
    int reset = 0;
    if (!PyArg_ParseTuple(args, "|p", &reset)) return NULL;
    PyObject *res = Py_BuildValue("(KKKKKKKK)", prof_count[0], prof_count[1], prof_count[2], prof_count[3],
                                  prof_count[4], prof_count[5], prof_count[6], prof_count[7]);
    if (reset) memset(prof_count, 0, sizeof(prof_count));
    return res;
}
#endif

static PyMethodDef methods[] = {
    {"code_chunk", py_code_chunk, METH_VARARGS,
     "Encode or decode one chunk (grid-first or closed loop; closed loop with float32 ends and a base reconstruction)."},
    {"grid_cost", py_grid_cost, METH_VARARGS, "Exp-Golomb size proxy of the four predictor weights."},
    {"merged_rules", py_merged_rules, METH_VARARGS, "The parallelogram rules merged per vertex, built once."},
    {"error_stats", py_error_stats, METH_VARARGS, "Error norms, largest error and bounds of a decoded chunk."},
    {"temporal_rows", py_temporal_rows, METH_VARARGS, "Temporal differences of chosen frames of a chunk."},
    {"quantise_f32", py_quantise_f32, METH_VARARGS, "Grid indices and float32 output within E."},
    {"scale_f32", py_scale_f32, METH_VARARGS, "float32(v * unit), with the largest error against x."},
    {"unpredict_f32", py_unpredict_f32, METH_VARARGS, "Temporal inverse, range check and float32 scale."},
    {"greedy_colours", py_greedy_colours, METH_VARARGS, "Greedy colouring inside breadth-first levels."},
    {"parallelogram_rules", py_parallelogram_rules, METH_VARARGS, "Parallelogram rules (v, a, b, o)."},
    {"bfs", py_bfs, METH_VARARGS, "Multi-source breadth-first hop distances."},
    {"components", py_components, METH_VARARGS, "Connected-component labels."},
    {"handoffs", py_handoffs, METH_NOARGS, "Chunks that went on with their axes on three threads."},
    {"handoff_at", py_handoff_at, METH_VARARGS, "Force the hand-over at a frame (tests; 0: off)."},
#ifdef VCM_PROFILE
    {"profile_counts", py_profile_counts, METH_VARARGS, "Decision counters (profiling build)."},
#endif
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "_ckernel", "vcm compiled kernel (see docs/kernels.md)",
                                    -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__ckernel(void) { return PyModule_Create(&moddef); }
