/* Stream version 4's chunk loop (docs/format.md, 3.3.4): the three axes coded as three
 * independent range-coded substreams, each by its own loop over the traversal, so that they can
 * run on three threads. Every axis sees exactly the values, contexts and adaptive models of
 * version 3's single loop (the models, buckets and previous-frame classes were already per axis;
 * only the coder state was shared), so the bits per value are those of version 3; the bytes
 * differ by the two substream lengths and two more coder flushes per block.
 *
 * Each axis works on planar O(V) arrays of its own (the current and previous frame, the motion
 * field, |r| and the previous-frame classes) and copies each finished frame into the caller's
 * interleaved [n][V][3] output, so the threads share no cache line while they code. Included by
 * _ckernel.c after the prediction helpers (floor_div, floor_div64, sat_abs, round_even, Tables). */
#ifndef VCM_AXISLOOP_H
#define VCM_AXISLOOP_H
#include <pthread.h>
#include <stdatomic.h>

/* calls_in_flight (in _ckernel.c): kernel calls running now in this process. */

/* The threads a call may start, given `cores` (the caller's budget): 3 while few calls run
 * (3 per call up to cores + 1: the cores would idle otherwise), else 1 (chunk threads already
 * keep the cores busy, and three axis loops cost more CPU than one). Call call_done after. */
static int call_threads(int cores) {
    int k = atomic_fetch_add(&calls_in_flight, 1) + 1;
    return (cores >= 2 && 3 * k <= cores + 1) ? 3 : 1;
}

static void call_done(void) { atomic_fetch_sub(&calls_in_flight, 1); }

/* Parallelogram prediction of one axis (planar field f[V]) of the vertex at order position i. */
static inline i64 para_axis(const Tables *t, Py_ssize_t i, const i64 *f, i64 q) {
    if (t->gptr && t->gptr[i] < t->gptr[i + 1]) { /* merged rules (mergedrules.h): the same sum */
        if (q <= FAST_PARA) {
            i64 sp = 0;
            for (int32_t j = t->gptr[i]; j < t->gptr[i + 1]; j++) sp += (i64)t->gcoef[j] * f[t->gidx[j]];
            return floor_div64(2 * sp + q, 2 * q);
        }
        i128 sp = 0;
        for (int32_t j = t->gptr[i]; j < t->gptr[i + 1]; j++) sp += (i128)t->gcoef[j] * f[t->gidx[j]];
        return floor_div(2 * sp + q, 2 * (i128)q);
    }
    const int32_t *abo = t->pidx + 3 * (Py_ssize_t)t->pptr[i];
    if (q <= FAST_PARA) { /* the sum fits in 63 bits */
        i64 sp = 0;
        for (i64 j = 0; j < q; j++, abo += 3) sp += f[abo[0]] + f[abo[1]] - f[abo[2]];
        return floor_div64(2 * sp + q, 2 * q);
    }
    i128 sp = 0;
    for (i64 j = 0; j < q; j++, abo += 3) sp += (i128)f[abo[0]] + f[abo[1]] - f[abo[2]];
    return floor_div(2 * sp + q, 2 * (i128)q);
}

/* predict_w (in _ckernel.c) for one axis: the prediction of weight w and the context bucket. */
static ALWAYS_INLINE i64 predict_axis(const Tables *t, Py_ssize_t i, const i64 *f, const int32_t *absr, int w,
                               int *bucket) {
    int32_t m0 = t->mptr[i], m1 = t->mptr[i + 1];
    i64 c = m1 - m0, q = t->pptr[i + 1] - t->pptr[i];
    int use_para = (w == 1 || w == 2) && q > 0;
    int need_mean = w == 0 || w == 1 || (w == 2 && q == 0);
    i64 sa = 0, sm = 0;
    if (need_mean && c <= FAST_MEAN) {
        for (int32_t j = m0; j < m1; j++) {
            int32_t u = t->midx[j];
            sa += absr[u], sm += f[u];
        }
    } else {
        for (int32_t j = m0; j < m1; j++) sa += absr[t->midx[j]];
    }
    i64 pred = 0;
    if (c == 0) {
        *bucket = N_BUCKETS - 1;
    } else {
        i64 x = 4 * sa; /* bucket of floor(4 sa / c), as in predict_w */
        int b = 0;
        if (x >= c) {
            int L = bitlen64((uint64_t)x) - bitlen64((uint64_t)c);
            if ((c << L) > x) L--;
            b = 1 + 2 * L + (L > 0 && x >= (c << L) + (c << (L - 1)));
        }
        *bucket = b > N_BUCKETS - 2 ? N_BUCKETS - 2 : b;
        if (need_mean && c <= FAST_MEAN) {
            pred = floor_div64(2 * sm + c, 2 * c);
        } else if (need_mean) {
            i128 wide = 0;
            for (int32_t j = m0; j < m1; j++) wide += f[t->midx[j]];
            pred = floor_div(2 * wide + c, 2 * (i128)c);
        }
    }
    if (!use_para) return pred;
    i64 pp = para_axis(t, i, f, q);
    return w == 2 ? pp : (pred + pp + 1) >> 1; /* both terms below 2^53 */
}

typedef struct {
    const Tables *t;
    Py_ssize_t n;
    i64 fine;
    int w0, w1, axis;
    const double *X; /* closed-loop encoder: targets [n][V][3] (fine-grid units) */
    const i64 *yin;  /* grid-first encoder: the field [n][V][3] */
    i64 *yout;       /* decoder and closed-loop encoder: decoded values [n][V][3] (this axis written) */
    Enc *e;
    Dec *d;
    int err;
    F32Io io; /* the closed loop's float32 ends (chunk_run's io; io.out NULL: none), err per axis */
    const Handoff *h; /* NULL: from frame 0; else from frame h->fr, in the state chunk_run left */
} AxisJob;

/* chunk_run (in _ckernel.c) for one axis, with its own coder. ENC (encode: jb->e, else decode:
 * jb->d), FINE (closed loop, fine >= 1) and IO (float32 ends) are constants in each of axis_run's
 * specialisations, as in chunk_run_k, so that the hot loop tests none of them. The coder's state
 * lives in a local for the whole call (first_len set on it; written back at the end): the loop's
 * int8 / int32 stores (prevr, absr) could alias *jb->e otherwise, and the compiler would store and
 * reload the state around each of them. With float32 ends each frame's targets are formed in one
 * sequential pass before its loop (the same IEEE operations per value as f32_target in the loop),
 * so the loop reads one planar double instead of the strided float32 input (and base). */
static ALWAYS_INLINE int axis_run_k(AxisJob *jb, const int ENC, const int FINE, const int IO) {
    const Tables *t = jb->t;
    Py_ssize_t V = t->V, n = jb->n;
    const int a = jb->axis;
    const i64 fine = jb->fine;
    Enc el;
    Dec dl;
    if (ENC) el = *jb->e;
    else dl = *jb->d;
    Models *m = (Models *)malloc(sizeof(Models));
    int32_t *absr = (int32_t *)calloc((size_t)V + 1, sizeof(int32_t));
    int8_t *prevr = (int8_t *)malloc((size_t)V + 1);
    i64 *cur = (i64 *)calloc((size_t)V + 1, sizeof(i64));
    i64 *prv = FINE ? (i64 *)calloc((size_t)V + 1, sizeof(i64)) : NULL;
    i64 *dx = FINE ? (i64 *)calloc((size_t)V + 1, sizeof(i64)) : NULL;
    double *tgt = (ENC && IO) ? (double *)malloc(sizeof(double) * ((size_t)V + 1)) : NULL;
    int err = (!m || !absr || !prevr || !cur || (FINE && (!prv || !dx)) || (ENC && IO && !tgt)) ? ERR_OOM
                                                                                                  : ERR_NONE;
    const Handoff *h = jb->h;
    if (!err && h) { /* this axis's part of the interleaved state (cur: frame h->fr - 1) */
        memcpy(m, h->m, sizeof(Models));
        for (Py_ssize_t v = 0; v < V; v++) prevr[v] = h->prevr[3 * v + a];
        if (FINE)
            for (Py_ssize_t v = 0; v < V; v++) cur[v] = h->prev[3 * v + a];
    } else if (!err) {
        models_init(m);
        memset(prevr, 3 * 4, (size_t)V); /* previous class 3 (none), sign 0, as pc * 4 + sc */
    }
    const double inv_fine = FINE ? 1.0 / (double)fine : 0.0; /* fine is a power of two: exact */
    const double *X = jb->X;
    for (Py_ssize_t fr = h ? h->fr : 0; fr < n && !err; fr++) {
        const Py_ssize_t off = fr * 3 * V + a;
        const int motion = FINE && fr;
        if (motion) { /* the frame just decoded becomes the previous one */
            i64 *tmp = prv;
            prv = cur, cur = tmp;
        }
        if (ENC && !FINE) {
            for (Py_ssize_t v = 0; v < V; v++) cur[v] = jb->yin[off + 3 * v];
        } else {
            memset(cur, 0, sizeof(i64) * (size_t)V); /* as version 3's zeroed output frame */
        }
        if (ENC && IO)
            for (Py_ssize_t v = 0; v < V; v++) tgt[v] = f32_target(&jb->io, off + 3 * v);
        const i64 *field = motion ? dx : cur;
        int w = fr == 0 ? jb->w0 : jb->w1;
        for (Py_ssize_t i = 0; i < V && !err; i++) {
            Py_ssize_t v = t->order[i];
            if (i + PREFETCH_AHEAD < V) { /* the traversal's order scatters these: fetch them early */
                Py_ssize_t v2 = t->order[i + PREFETCH_AHEAD];
                if (ENC && IO) __builtin_prefetch(tgt + v2);
                else if (ENC && FINE) __builtin_prefetch(X + off + 3 * v2);
                __builtin_prefetch(cur + v2, 1);
            }
            int bucket;
            i64 pred = predict_axis(t, i, field, absr, w, &bucket);
            i64 base = motion ? prv[v] + pred : pred;
            int pk = prevr[v];
            i64 r;
            if (ENC) {
                if (FINE) {
                    double xt = IO ? tgt[v] : X[off + 3 * v];
                    double z = (xt - (double)base) * inv_fine; /* == the division by fine */
                    r = (z > -(double)R_MAX && z < (double)R_MAX) ? round_even(z) : R_MAX;
                } else {
                    r = cur[v] - base;
                }
                if (r >= R_MAX || r <= -R_MAX) {
                    err = ERR_RANGE;
                    break;
                }
                enc_value(&el, m, a, bucket, pk >> 2, pk & 3, r);
            } else {
                r = dec_value(&dl, m, a, bucket, pk >> 2, pk & 3);
                if (dl.overrun) err = ERR_OVERRUN; /* as before: a bad value after it still says so */
            }
            if (FINE || !ENC) {
                i64 val = base + (FINE ? fine : 1) * r;
                if (val > VALUE_CAP || val < -VALUE_CAP) {
                    err = ENC ? ERR_RANGE : ERR_VALUE;
                    break;
                }
                cur[v] = val;
                if (motion) dx[v] = val - prv[v];
            }
            absr[v] = sat_abs(r);
            prevr[v] = (int8_t)(prev_class(r) * 4 + sign_class(r));
        }
        if (!err && jb->yout)
            for (Py_ssize_t v = 0; v < V; v++) jb->yout[off + 3 * v] = cur[v];
        if (IO && !err)
            for (Py_ssize_t v = 0; v < V; v++) f32_put_k(&jb->io, off + 3 * v, cur[v], ENC);
        if (ENC && fr == 0 && !err) el.first_len = enc_flushed_len(&el);
    }
    if (ENC) *jb->e = el; /* always: enc_byte may have moved the buffer */
    else *jb->d = dl;
    free(m), free(absr), free(prevr), free(cur), free(prv), free(dx), free(tgt);
    return err;
}

static int axis_run(AxisJob *jb) {
    const int io = jb->io.out != NULL;
    if (jb->e) {
        if (!jb->fine) return axis_run_k(jb, 1, 0, 0);
        return io ? axis_run_k(jb, 1, 1, 1) : axis_run_k(jb, 1, 1, 0);
    }
    if (!jb->fine) return axis_run_k(jb, 0, 0, 0);
    return io ? axis_run_k(jb, 0, 1, 1) : axis_run_k(jb, 0, 1, 0);
}

static void *axis_thread(void *p) {
    AxisJob *jb = (AxisJob *)p;
    jb->err = axis_run(jb);
    return NULL;
}

/* AXIS_THREADS_MIN (in _ckernel.c): below it a chunk is coded on the calling thread only. */

/* The three axis jobs, on three threads (a thread that cannot be started
 * runs its job here); the first error in axis order. Bytes do not depend on threads. */
static int run_axes(AxisJob jobs[3], int threads) {
    pthread_t th[3];
    int started[3] = {0, 0, 0};
    if (threads >= 2)
        for (int a = 1; a < 3; a++) started[a] = pthread_create(&th[a], NULL, axis_thread, &jobs[a]) == 0;
    for (int a = 0; a < 3; a++)
        if (!started[a]) jobs[a].err = axis_run(&jobs[a]);
    for (int a = 1; a < 3; a++)
        if (started[a]) pthread_join(th[a], NULL);
    for (int a = 0; a < 3; a++)
        if (jobs[a].err) return jobs[a].err;
    return ERR_NONE;
}

/* grid_cost (in _ckernel.c) on up to three threads, each a contiguous range of the frames; the
 * integer sums do not depend on the split. */
typedef struct {
    const Tables *t;
    Py_ssize_t n;
    const i64 *y;
    Py_ssize_t stride;
    i64 cost[4];
} CostJob;

static void *cost_thread(void *p) {
    CostJob *j = (CostJob *)p;
    grid_cost(j->t, j->n, j->y, j->cost, j->stride);
    return NULL;
}

static void grid_cost_threads(const Tables *t, Py_ssize_t n, const i64 *y, i64 cost[4], int threads,
                              Py_ssize_t stride) {
    int k = (threads >= 2 && n >= 2 && n * t->V >= AXIS_THREADS_MIN) ? (n < 3 ? (int)n : 3) : 1;
    CostJob jobs[3];
    pthread_t th[3];
    int started[3] = {0, 0, 0};
    for (int j = 0, a = 0; j < k; j++) {
        Py_ssize_t b = n * (j + 1) / k;
        jobs[j] = (CostJob){t, b - a, y + a * 3 * t->V, stride, {0, 0, 0, 0}};
        a = (int)b;
    }
    for (int j = 1; j < k; j++) started[j] = pthread_create(&th[j], NULL, cost_thread, &jobs[j]) == 0;
    for (int j = 0; j < k; j++)
        if (!started[j]) cost_thread(&jobs[j]);
    for (int j = 1; j < k; j++)
        if (started[j]) pthread_join(th[j], NULL);
    for (int w = 0; w < 4; w++) {
        cost[w] = 0;
        for (int j = 0; j < k; j++) cost[w] += jobs[j].cost[w];
    }
}

static inline void put_u32le(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v, p[1] = (uint8_t)(v >> 8), p[2] = (uint8_t)(v >> 16), p[3] = (uint8_t)(v >> 24);
}

static inline uint32_t get_u32le(const uint8_t *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

/* Encode a chunk as three substreams; *out (malloc'd) = u32 len_x, u32 len_y, x, y, z;
 * *first_len = the length that coding frame 0 alone would give (8 + the three flushed at frame 0). */
static int split_encode(const Tables *t, Py_ssize_t n, i64 fine, int w0, int w1, const void *src, i64 *yout,
                        int threads, int cores, uint8_t **out, size_t *out_len, size_t *first_len, F32Io *io) {
    Enc e[3];
    AxisJob jobs[3];
    int err = ERR_NONE;
    for (int a = 0; a < 3; a++) {
        enc_init(&e[a]);
        if (e[a].oom) err = ERR_OOM;
        jobs[a] = (AxisJob){t, n, fine, w0, w1, a, (fine && !io) ? (const double *)src : NULL,
                            fine ? NULL : (const i64 *)src, fine ? yout : NULL, &e[a], NULL, 0,
                            io ? *io : (F32Io){NULL, NULL, 0.0, 0.0, NULL}, NULL};
    }
    if (!err && threads >= 2 && n * t->V >= AXIS_THREADS_MIN) {
        err = run_axes(jobs, threads);
        for (int a = 0; io && a < 3; a++)
            if (jobs[a].io.err > io->err) io->err = jobs[a].io.err;
    } else if (!err) { /* one thread: version 3's loop, the axes of a vertex together, three coders */
        Enc *const es[3] = {&e[0], &e[1], &e[2]};
        Handoff h = {cores >= 2, 0, NULL, NULL, NULL};
        err = chunk_run(t, n, fine, w0, w1, (fine && !io) ? (const double *)src : NULL, es, NULL,
                        fine ? yout : (i64 *)src, io, &h);
        if (!err && h.fr) { /* the rest of the chunk on three threads, from where it stopped */
            atomic_fetch_add(&handoff_count, 1);
            for (int a = 0; a < 3; a++) jobs[a].h = &h;
            err = run_axes(jobs, 3);
            for (int a = 0; io && a < 3; a++)
                if (jobs[a].io.err > io->err) io->err = jobs[a].io.err;
        }
        handoff_free(&h);
    }
    size_t total = 8;
    *first_len = 8 + e[0].first_len + e[1].first_len + e[2].first_len;
    for (int a = 0; a < 3 && !err; a++) {
        enc_flush(&e[a]);
        if (e[a].oom) err = ERR_OOM;
        else if (e[a].len > UINT32_MAX) err = ERR_RANGE;
        total += e[a].len;
    }
    *out = NULL;
    if (!err && !(*out = (uint8_t *)malloc(total))) err = ERR_OOM;
    if (!err) {
        put_u32le(*out, (uint32_t)e[0].len), put_u32le(*out + 4, (uint32_t)e[1].len);
        size_t pos = 8;
        for (int a = 0; a < 3; a++) {
            if (e[a].len) memcpy(*out + pos, e[a].buf, e[a].len);
            pos += e[a].len;
        }
        *out_len = total;
    }
    for (int a = 0; a < 3; a++) free(e[a].buf);
    return err;
}

/* Decode three substreams (the lengths checked against the buffer first) into y [n][V][3]. */
static int split_decode(const Tables *t, Py_ssize_t n, i64 fine, int w0, int w1, const uint8_t *buf, size_t len,
                        i64 *y, int threads, int cores, F32Io *io) {
    if (len < 8) return ERR_OVERRUN;
    uint64_t lx = get_u32le(buf), ly = get_u32le(buf + 4);
    if (8 + lx + ly > (uint64_t)len) return ERR_OVERRUN;
    size_t start[3] = {8, 8 + (size_t)lx, 8 + (size_t)(lx + ly)};
    size_t size[3] = {(size_t)lx, (size_t)ly, len - 8 - (size_t)(lx + ly)};
    Dec d[3];
    AxisJob jobs[3];
    for (int a = 0; a < 3; a++) {
        dec_init(&d[a], buf + start[a], size[a]);
        jobs[a] = (AxisJob){t, n, fine, w0, w1, a, NULL, NULL, y, NULL, &d[a], 0,
                            io ? *io : (F32Io){NULL, NULL, 0.0, 0.0, NULL}, NULL};
    }
    int err;
    if (threads >= 2 && n * t->V >= AXIS_THREADS_MIN) {
        err = run_axes(jobs, threads);
    } else {
        Dec *const ds[3] = {&d[0], &d[1], &d[2]};
        Handoff h = {cores >= 2, 0, NULL, NULL, NULL};
        err = chunk_run(t, n, fine, w0, w1, NULL, NULL, ds, y, io, &h);
        if (!err && h.fr) { /* the rest on three threads, as in split_encode */
            atomic_fetch_add(&handoff_count, 1);
            for (int a = 0; a < 3; a++) jobs[a].h = &h;
            err = run_axes(jobs, 3);
        }
        handoff_free(&h);
    }
    for (int a = 0; a < 3 && !err; a++) {
        if (d[a].overrun) err = ERR_OVERRUN;
        else if (d[a].pos != d[a].len) err = ERR_TRAILING;
    }
    return err;
}
#endif
