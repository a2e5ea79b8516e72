/* Prototype (issue 16, docs/bench/fast-coder.md): would a multi-symbol coder make the kernel's
 * entropy coding cheaper than LZMA's adaptive binary range coder, at the same bytes?
 *
 * Reads a log written by log_stream.py (the exact (axis, bucket, previous class, previous sign,
 * residual) values the kernel coded for each chunk, in coding order) and codes it six ways,
 * each with three coders, one per axis (stream version 4's substreams, the values of a vertex
 * interleaved over them as in the kernel's one-thread loop):
 *
 *   base    today's binarisation and coder (vcm/codec/kernels/rangecoder.h itself, included):
 *           its size must equal the kernel's chunk bytes in the log.
 *   arans   adaptive multi-symbol: one 16-symbol token per value (zero, |r| = 1, or magnitude
 *           class k with the first mantissa bit folded in, escape above) from an adaptive CDF
 *           in context (axis, bucket, previous class) -- the zero-flag contexts of today --,
 *           the sign as an adaptive binary symbol in context (axis, previous sign), in 64-bit
 *           rANS (tokens and signs in two states per axis; decode: one table search, no branch
 *           on the data); the remaining mantissa bits raw in a separate bit stream per axis.
 *   srans   the same tokens and raw bits with static per-chunk tables (counted, normalised,
 *           serialised and charged): the sign still adaptive binary.
 *   hrans   today's zero flag (its model, as a binary rANS symbol, a branch on it), then one
 *           15-symbol magnitude token from the adaptive CDF and the sign, in rANS.
 *   hrc     today's range coder, zero flag and sign; the unary class bits and first mantissa
 *           bit replaced by one adaptive 16-token symbol (one pass; a division per decoded token).
 *   grp     (with PROTO_GROUPS: the traversal's group sizes) the groups coded one axis at a time,
 *           the values dealt over 4 interleaved rANS states, the models frozen over a group.
 *
 * Every design decodes and is compared with the log (exit 1 on a difference). Times are CPU
 * (CLOCK_PROCESS_CPUTIME_ID), the minimum of `repeats` runs, the designs alternating, coding
 * alone: the decoder is handed the contexts from the log (in the kernel they come from the
 * decoded neighbours, the same for every design). The log is trusted input of this benchmark but
 * its counts are still checked against the file size before anything is allocated from them.
 *
 * Build: benchmarks/proto_coder/build.sh (gcc -O2 and setup.py's other flags, no -march).
 * Usage: [PROTO_GROUPS=FILE] proto_coder LOG [repeats [rate_min rate_max [sign_state]]]
 *        -> per chunk, one line per design: bytes, CPU ns/value to encode, to decode.
 * docs/bench/fast-coder.md has the figures and what they say. */
#define _POSIX_C_SOURCE 200809L
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#if defined(__SSE2__)
#include <emmintrin.h>
#endif

#include "../../vcm/codec/kernels/rangecoder.h" /* the kernel's own coder: the baseline */

#define ALWAYS_INLINE static inline __attribute__((always_inline))

/* ------------------------------------------------------------------ the log */
typedef struct {
    uint32_t split, real_bytes;
    uint64_t n;
    uint8_t *axis, *bucket, *pc, *sc;
    int64_t *r;
} Chunk;

static int read_log(const char *path, Chunk **out, uint32_t *count) {
    FILE *f = fopen(path, "rb");
    if (!f) return -1;
    fseek(f, 0, SEEK_END);
    long size = ftell(f);
    fseek(f, 0, SEEK_SET);
    char magic[8];
    uint32_t nc;
    if (size < 12 || fread(magic, 1, 8, f) != 8 || memcmp(magic, "VCMLOG1\0", 8) || fread(&nc, 4, 1, f) != 1 ||
        nc > (uint64_t)size / 16) {
        fclose(f);
        return -1;
    }
    Chunk *c = calloc(nc ? nc : 1, sizeof(Chunk));
    long left = size - 12;
    for (uint32_t i = 0; i < nc; i++) {
        if (left < 16 || fread(&c[i].split, 4, 1, f) != 1 || fread(&c[i].real_bytes, 4, 1, f) != 1 ||
            fread(&c[i].n, 8, 1, f) != 1) {
            fclose(f);
            return -1;
        }
        left -= 16;
        uint64_t n = c[i].n;
        if (n > (uint64_t)left / 12) { /* 4 context bytes + 8 residual bytes per value */
            fclose(f);
            return -1;
        }
        c[i].axis = malloc(n + 1), c[i].bucket = malloc(n + 1), c[i].pc = malloc(n + 1), c[i].sc = malloc(n + 1);
        c[i].r = malloc(8 * n + 8);
        if (fread(c[i].axis, 1, n, f) != n || fread(c[i].bucket, 1, n, f) != n || fread(c[i].pc, 1, n, f) != n ||
            fread(c[i].sc, 1, n, f) != n || fread(c[i].r, 8, n, f) != n) {
            fclose(f);
            return -1;
        }
        left -= (long)(12 * n);
        for (uint64_t j = 0; j < n; j++) {
            int64_t r = c[i].r[j];
            if (c[i].axis[j] > 2 || c[i].bucket[j] >= N_BUCKETS || c[i].pc[j] >= N_PREV || c[i].sc[j] > 2 ||
                r >= ((int64_t)1 << 49) || r <= -((int64_t)1 << 49)) {
                fclose(f);
                return -1;
            }
        }
    }
    fclose(f);
    *out = c;
    *count = nc;
    return 0;
}

static double cpu_now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

/* ------------------------------------------------------------------ base: today's coder */
typedef struct {
    Enc e[3];
    size_t bytes;
} BaseOut;

/* The log holds the values vertex by vertex, axes 0, 1, 2 in turn (checked in main): the loops
 * take three at a time with each axis' coder state in locals, as the kernel's one-thread loop
 * does for version 4's three coders (docs/kernels.md, cut 1). */
static size_t base_encode(const Chunk *c, Enc e[3]) {
    static Models m;
    models_init(&m);
    Enc e0, e1, e2;
    enc_init(&e0), enc_init(&e1), enc_init(&e2);
    for (uint64_t j = 0; j < c->n; j += 3) {
        enc_value(&e0, &m, 0, c->bucket[j], c->pc[j], c->sc[j], c->r[j]);
        enc_value(&e1, &m, 1, c->bucket[j + 1], c->pc[j + 1], c->sc[j + 1], c->r[j + 1]);
        enc_value(&e2, &m, 2, c->bucket[j + 2], c->pc[j + 2], c->sc[j + 2], c->r[j + 2]);
    }
    e[0] = e0, e[1] = e1, e[2] = e2;
    size_t total = 8; /* version 4: u32 len_x, u32 len_y */
    for (int a = 0; a < 3; a++) enc_flush(&e[a]), total += e[a].len;
    return total;
}

static int base_decode(const Chunk *c, Enc e[3], int64_t *out) {
    static Models m;
    models_init(&m);
    Dec d0, d1, d2;
    dec_init(&d0, e[0].buf, e[0].len), dec_init(&d1, e[1].buf, e[1].len), dec_init(&d2, e[2].buf, e[2].len);
    for (uint64_t j = 0; j < c->n; j += 3) {
        out[j] = dec_value(&d0, &m, 0, c->bucket[j], c->pc[j], c->sc[j]);
        out[j + 1] = dec_value(&d1, &m, 1, c->bucket[j + 1], c->pc[j + 1], c->sc[j + 1]);
        out[j + 2] = dec_value(&d2, &m, 2, c->bucket[j + 2], c->pc[j + 2], c->sc[j + 2]);
    }
    const Dec *d[3] = {&d0, &d1, &d2};
    for (int a = 0; a < 3; a++)
        if (d[a]->overrun || d[a]->pos != d[a]->len) return -1;
    return 0;
}

/* ------------------------------------------------------------------ tokens */
#define NT 16          /* token alphabet: 0 zero, 1 |r| = 1, 2k + m1 (k >= 1), 15 escape */
#define ESC (NT - 1)
#define CDF_BITS 15
#define CDF_TOTAL (1u << CDF_BITS)
#define CDF_FREE (CDF_TOTAL - NT) /* the adaptive part; every symbol has 1 on top: never 0 */
#define N_TOKCTX (3 * N_BUCKETS * N_PREV)

static inline int token_of(uint64_t mag, int *k_out) {
    if (mag == 0) return *k_out = -1, 0;
    int k = 63 - __builtin_clzll(mag);
    *k_out = k;
    if (k == 0) return 1;
    int t = 2 * k + (int)((mag >> (k - 1)) & 1);
    return t < ESC ? t : ESC;
}

/* ------------------------------------------------------------------ raw bit stream */
typedef struct {
    uint8_t *buf;
    size_t len, cap;
    uint64_t acc;
    int n;
} BitW;

static void bw_init(BitW *w, size_t cap) {
    w->buf = malloc(cap + 16), w->cap = cap, w->len = 0, w->acc = 0, w->n = 0;
}
static inline void bw_put(BitW *w, uint64_t v, int c) { /* c <= 32 */
    w->acc |= v << w->n;
    w->n += c;
    while (w->n >= 8) {
        if (w->len == w->cap) w->buf = realloc(w->buf, (w->cap *= 2) + 16);
        w->buf[w->len++] = (uint8_t)w->acc;
        w->acc >>= 8, w->n -= 8;
    }
}
static void bw_flush(BitW *w) {
    if (w->n > 0) bw_put(w, 0, 8 - w->n);
    memset(w->buf + w->len, 0, 16); /* the reader's padding */
}

/* Branch-free reader (Giesen's "variant 4"): the buffer has 16 zero bytes after its end. */
typedef struct {
    const uint8_t *buf;
    size_t len, pos;
    uint64_t acc;
    int n;
} BitR;

static void br_init(BitR *r, const uint8_t *buf, size_t len) {
    r->buf = buf, r->len = len, r->pos = 0, r->acc = 0, r->n = 0;
}
static inline uint64_t br_get(BitR *r, int c) { /* 0 <= c <= 56 */
    uint64_t w;
    memcpy(&w, r->buf + r->pos, 8); /* a real decoder bounds pos by len (one compare per value) */
    r->acc |= w << r->n;
    r->pos += (size_t)((63 - r->n) >> 3);
    r->n |= 56;
    uint64_t v = r->acc & ((1ull << c) - 1);
    r->acc >>= c, r->n -= c;
    return v;
}

/* ------------------------------------------------------------------ 64-bit rANS, 32-bit words */
#define RANS_L (1ull << 31)

typedef struct {
    uint32_t *ops; /* per coded symbol: start << 16 | freq (start < 2^15, freq <= 2^15) */
    uint8_t *scale;
    size_t n, cap;
} OpList;

static void ops_init(OpList *o, size_t cap) {
    o->ops = malloc(4 * cap + 4), o->scale = malloc(cap + 1), o->n = 0, o->cap = cap;
}
static inline void ops_put(OpList *o, uint32_t start, uint32_t freq, int scale) {
    if (o->n == o->cap) {
        o->cap *= 2;
        o->ops = realloc(o->ops, 4 * o->cap + 4);
        o->scale = realloc(o->scale, o->cap + 1);
    }
    o->ops[o->n] = start << 16 | freq; /* start < 2^15, freq <= 2^15 */
    o->scale[o->n++] = (uint8_t)scale;
}

/* Encode each op list in reverse, the lists round-robin so that their division chains overlap;
 * out[i] gets the state flushed first, then the words in the order the decoder reads them. */
static void rans_encode_lists(const OpList *o, int count, uint8_t **out, size_t *len_out) {
    uint32_t *buf[6], *p[6];
    size_t cap[6], left[6];
    uint64_t x[6];
    int busy = 0;
    for (int i = 0; i < count; i++) {
        cap[i] = o[i].n + 4;
        buf[i] = malloc(4 * cap[i]);
        p[i] = buf[i] + cap[i];
        x[i] = RANS_L;
        left[i] = o[i].n;
        busy += left[i] > 0;
    }
    while (busy) {
        busy = 0;
        for (int i = 0; i < count; i++) {
            if (!left[i]) continue;
            size_t k = --left[i];
            busy += left[i] > 0;
            uint32_t start = o[i].ops[k] >> 16, freq = o[i].ops[k] & 0xFFFF;
            int scale = o[i].scale[k];
            uint64_t x_max = ((RANS_L >> scale) << 32) * freq;
            if (x[i] >= x_max) {
                *--p[i] = (uint32_t)x[i];
                x[i] >>= 32;
            }
            x[i] = ((x[i] / freq) << scale) + (x[i] % freq) + start;
        }
    }
    for (int i = 0; i < count; i++) {
        *--p[i] = (uint32_t)(x[i] >> 32);
        *--p[i] = (uint32_t)x[i];
        size_t words = (size_t)(buf[i] + cap[i] - p[i]);
        out[i] = calloc(1, 4 * words + 8); /* the decoder's padding */
        memcpy(out[i], p[i], 4 * words);
        len_out[i] = 4 * words;
        free(buf[i]);
    }
}

typedef struct {
    uint64_t x;
    const uint32_t *p, *end;
} RansD;

static void ransd_init(RansD *d, const uint8_t *buf, size_t len) {
    d->p = (const uint32_t *)buf, d->end = (const uint32_t *)(buf + len);
    d->x = (uint64_t)d->p[0] | (uint64_t)d->p[1] << 32;
    d->p += 2;
}
static inline void ransd_advance(RansD *d, uint32_t start, uint32_t freq, int scale) {
    uint64_t mask = (1ull << scale) - 1;
    uint64_t x = freq * (d->x >> scale) + (d->x & mask) - start;
    /* at most one word per symbol (scale <= 31), taken without a branch: the buffer is padded;
     * a real decoder checks p <= end once per value */
    uint64_t w = *d->p;
    int more = x < RANS_L;
    uint64_t refilled = x << 32 | w;
    d->x = more ? refilled : x;
    d->p += more;
}

/* ------------------------------------------------------------------ adaptive CDF models */
typedef struct {
    /* cdf[ctx][i], i = 0..NT-1: the adaptive part of the start of symbol i (cdf[ctx][0] = 0);
     * symbol i codes as start cdf[i] + i, freq cdf[i+1] - cdf[i] + 1, cdf[NT] = CDF_FREE. */
    int16_t cdf[N_TOKCTX][NT];
    uint16_t count[N_TOKCTX];
    prob sign[3][3];
    prob zero[3][N_BUCKETS][N_PREV]; /* hrans: today's zero-flag models */
} TokModels;

static int g_rate_min = 2, g_rate_max = 7;
static int g_sign_state = 1; /* the signs in a second rANS state per axis (its own dependency chain) */ /* adaptation: rate_min while young, up to rate_max */

static void tok_init(TokModels *m) {
    for (int c = 0; c < N_TOKCTX; c++) {
        for (int i = 0; i < NT; i++) m->cdf[c][i] = (int16_t)((CDF_FREE * (uint32_t)i) / NT);
        m->count[c] = 0;
    }
    for (int a = 0; a < 3; a++)
        for (int s = 0; s < 3; s++) m->sign[a][s] = PROB_INIT;
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < N_BUCKETS; b++)
            for (int p = 0; p < N_PREV; p++) m->zero[a][b][p] = PROB_INIT;
}

ALWAYS_INLINE prob prob_moved(prob p, int bit) {
    return bit ? (prob)(p - (p >> ADAPT_SHIFT)) : (prob)(p + (((1u << PROB_BITS) - p) >> ADAPT_SHIFT));
}

static inline int rate_of(uint16_t count) {
    int r = g_rate_min + (count >> 4); /* one more every 16 symbols */
    return r < g_rate_max ? r : g_rate_max;
}

/* Move the CDF towards the symbol: entries above s towards CDF_FREE, the rest towards 0. */
static inline void cdf_update(int16_t *cdf, uint16_t *count, int s) {
    int rate = rate_of(*count);
    *count += *count < 255;
#if defined(__SSE2__)
    __m128i sv = _mm_set1_epi16((short)s);
    __m128i idx0 = _mm_setr_epi16(0, 1, 2, 3, 4, 5, 6, 7), idx1 = _mm_setr_epi16(8, 9, 10, 11, 12, 13, 14, 15);
    __m128i top = _mm_set1_epi16((short)CDF_FREE);
    __m128i sh = _mm_cvtsi32_si128(rate);
    for (int h = 0; h < 2; h++) {
        __m128i *pp = (__m128i *)(cdf + 8 * h);
        __m128i c = _mm_loadu_si128(pp);
        __m128i above = _mm_cmpgt_epi16(h ? idx1 : idx0, sv);
        __m128i target = _mm_and_si128(above, top);
        c = _mm_add_epi16(c, _mm_sra_epi16(_mm_sub_epi16(target, c), sh));
        _mm_storeu_si128(pp, c);
    }
    /* cdf[0] stays 0 (its target is 0); storing it would make the next 16-byte load wait on
     * two stores (no store-to-load forwarding) */
#else
    for (int i = 1; i < NT; i++) {
        int target = i > s ? (int)CDF_FREE : 0;
        cdf[i] = (int16_t)(cdf[i] + ((target - cdf[i]) >> rate));
    }
#endif
}

/* The symbol whose [start, start + freq) holds slot: the count of starts <= slot, less one. */
static inline int cdf_find(const int16_t *cdf, uint32_t slot) {
#if defined(__SSE2__)
    __m128i idx0 = _mm_setr_epi16(0, 1, 2, 3, 4, 5, 6, 7), idx1 = _mm_setr_epi16(8, 9, 10, 11, 12, 13, 14, 15);
    __m128i c0 = _mm_add_epi16(_mm_loadu_si128((const __m128i *)cdf), idx0);
    __m128i c1 = _mm_add_epi16(_mm_loadu_si128((const __m128i *)(cdf + 8)), idx1);
    __m128i sv = _mm_set1_epi16((short)slot);
    /* start > slot: those symbols lie above; all starts < 2^15, so the signed compare is exact */
    __m128i g0 = _mm_cmpgt_epi16(c0, sv), g1 = _mm_cmpgt_epi16(c1, sv);
    int mask = _mm_movemask_epi8(_mm_packs_epi16(g0, g1));
    return __builtin_ctz((unsigned)mask | 0x10000u) - 1; /* the first start above slot (bsf) */
#else
    int s = 0;
    for (int i = 1; i < NT; i++) s += (uint32_t)(cdf[i] + i) <= slot;
    return s;
#endif
}

/* Static tables: starts are unsigned 16-bit (an unused top symbol starts at 2^15). */
static inline int static_find(const uint16_t *st, uint32_t slot) {
#if defined(__SSE2__)
    __m128i bias = _mm_set1_epi16((short)0x8000);
    __m128i c0 = _mm_xor_si128(_mm_loadu_si128((const __m128i *)st), bias);
    __m128i c1 = _mm_xor_si128(_mm_loadu_si128((const __m128i *)(st + 8)), bias);
    __m128i sv = _mm_xor_si128(_mm_set1_epi16((short)slot), bias);
    __m128i g0 = _mm_cmpgt_epi16(c0, sv), g1 = _mm_cmpgt_epi16(c1, sv);
    int mask = _mm_movemask_epi8(_mm_packs_epi16(g0, g1));
    /* starts rise: the first start above slot ends the run (bsf; popcnt is not in baseline x86-64);
     * the last start <= slot has freq > 0 */
    return __builtin_ctz((unsigned)mask | 0x10000u) - 1;
#else
    int t = 0;
    for (int i = 1; i < NT; i++) t += st[i] <= slot;
    return t;
#endif
}

static inline void cdf_range(const int16_t *cdf, int s, uint32_t *start, uint32_t *freq) {
    uint32_t lo = (uint32_t)cdf[s] + (uint32_t)s;
    uint32_t hi = s + 1 < NT ? (uint32_t)cdf[s + 1] + (uint32_t)(s + 1) : CDF_TOTAL;
    *start = lo, *freq = hi - lo;
}

/* ------------------------------------------------------------------ static tables */
typedef struct {
    uint16_t start[N_TOKCTX][NT + 1]; /* cumulative, start[ctx][NT] = CDF_TOTAL (or 0: unused) */
} StaticTables;

static StaticTables g_static;
static uint32_t g_cnt[N_TOKCTX][NT];

/* Normalise counts to CDF_TOTAL, every present symbol at least 1 (the most frequent absorbs the
 * rounding); start[NT] = CDF_TOTAL; an unused context gets all zeros. */
static void normalise(const uint32_t *cnt, uint16_t *start) {
    uint64_t tot = 0;
    for (int i = 0; i < NT; i++) tot += cnt[i];
    memset(start, 0, (NT + 1) * sizeof *start);
    if (!tot) return;
    uint32_t f[NT];
    int64_t sum = 0;
    int big = 0;
    for (int i = 0; i < NT; i++) {
        f[i] = (uint32_t)((cnt[i] * (uint64_t)CDF_TOTAL) / tot);
        if (cnt[i] && !f[i]) f[i] = 1;
        sum += f[i];
        if (cnt[i] > cnt[big]) big = i;
    }
    f[big] = (uint32_t)((int64_t)f[big] + (int64_t)CDF_TOTAL - sum);
    for (int i = 0; i < NT; i++) start[i + 1] = (uint16_t)(start[i] + f[i]);
}

/* Serialised size of the tables in bits: a used-context bitmap, then per used context the
 * largest symbol present (4 bits) and each frequency below it as an Elias-gamma code of f + 1
 * (the largest symbol's frequency is the rest). */
static size_t tables_bits(void) {
    size_t bits = N_TOKCTX;
    for (int c = 0; c < N_TOKCTX; c++) {
        int last = -1;
        for (int i = 0; i < NT; i++)
            if (g_cnt[c][i]) last = i;
        if (last < 0) continue;
        bits += 4;
        for (int i = 0; i < last; i++) {
            uint32_t f = (uint32_t)g_static.start[c][i + 1] - g_static.start[c][i];
            bits += 2 * (32 - __builtin_clz(f + 1)) - 1;
        }
    }
    return bits;
}

/* ------------------------------------------------------------------ token designs */
typedef struct {
    uint8_t *rans[6]; /* per axis a: [2a] tokens (and signs unless g_sign_state), [2a+1] signs */
    size_t rans_len[6];
    BitW raw[3];
    size_t side_bytes; /* headers, tables */
    size_t bytes;
} TokOut;

static void tok_free(TokOut *o) {
    for (int a = 0; a < 3; a++) free(o->rans[2 * a]), free(o->rans[2 * a + 1]), free(o->raw[a].buf);
}


static inline int tok_ctx(int a, int b, int pc) { return (a * N_BUCKETS + b) * N_PREV + pc; }

/* Encode: forward pass (models adapt, ops and raw bits recorded), then rANS in reverse. */
static void tok_encode(const Chunk *c, int adaptive, TokOut *o) {
    static TokModels m;
    tok_init(&m);
    OpList ops[6];
    for (int a = 0; a < 3; a++)
        ops_init(&ops[2 * a], c->n / 2 + 16), ops_init(&ops[2 * a + 1], c->n / 4 + 16), bw_init(&o->raw[a], c->n / 8 + 16);
    /* u32 lengths: the rANS streams and raw streams but the last */
    o->side_bytes = 4 * ((g_sign_state ? 6 : 3) + 3 - 1);
    if (!adaptive) {
        memset(g_cnt, 0, sizeof g_cnt);
        for (uint64_t j = 0; j < c->n; j++) {
            int k;
            uint64_t mag = (uint64_t)(c->r[j] < 0 ? -c->r[j] : c->r[j]);
            g_cnt[tok_ctx(c->axis[j], c->bucket[j], c->pc[j])][token_of(mag, &k)]++;
        }
        for (int ctx = 0; ctx < N_TOKCTX; ctx++) normalise(g_cnt[ctx], g_static.start[ctx]);
        o->side_bytes += (tables_bits() + 7) / 8;
    }
    for (uint64_t j = 0; j < c->n; j++) {
        int a = c->axis[j], ctx = tok_ctx(a, c->bucket[j], c->pc[j]);
        int64_t r = c->r[j];
        uint64_t mag = (uint64_t)(r < 0 ? -r : r);
        int k;
        int t = token_of(mag, &k);
        uint32_t start, freq;
        if (adaptive == 2) { /* hrans: today's zero flag as a binary symbol, then |r|'s token */
            prob *pz = &m.zero[a][c->bucket[j]][c->pc[j]];
            int nz = t != 0;
            ops_put(&ops[2 * a], nz ? *pz : 0, nz ? (1u << PROB_BITS) - *pz : *pz, PROB_BITS);
            *pz = prob_moved(*pz, nz);
            if (!nz) continue;
            cdf_range(m.cdf[ctx], t - 1, &start, &freq);
            cdf_update(m.cdf[ctx], &m.count[ctx], t - 1);
        } else if (adaptive) {
            cdf_range(m.cdf[ctx], t, &start, &freq);
            cdf_update(m.cdf[ctx], &m.count[ctx], t);
        } else {
            start = g_static.start[ctx][t];
            freq = g_static.start[ctx][t + 1] - start;
        }
        ops_put(&ops[2 * a], start, freq, CDF_BITS);
        if (t == 0) continue;
        prob *ps = &m.sign[a][c->sc[j]];
        int neg = r < 0;
        ops_put(&ops[2 * a + g_sign_state], neg ? *ps : 0, neg ? (1u << PROB_BITS) - *ps : *ps, PROB_BITS);
        *ps = neg ? (prob)(*ps - (*ps >> ADAPT_SHIFT)) : (prob)(*ps + (((1u << PROB_BITS) - *ps) >> ADAPT_SHIFT));
        if (t == ESC) {
            bw_put(&o->raw[a], (uint64_t)k, 6);
            for (int left = k; left > 0;) {
                int cc = left < 24 ? left : 24;
                left -= cc;
                bw_put(&o->raw[a], (mag >> left) & ((1ull << cc) - 1), cc);
            }
        } else if (k >= 2) {
            bw_put(&o->raw[a], mag & ((1ull << (k - 1)) - 1), k - 1);
        }
    }
    o->bytes = o->side_bytes;
    rans_encode_lists(ops, 6, o->rans, o->rans_len);
    for (int i = 0; i < 6; i++) {
        if (g_sign_state || !(i & 1)) o->bytes += o->rans_len[i]; /* an unused sign stream is not stored */
        free(ops[i].ops), free(ops[i].scale);
    }
    for (int a = 0; a < 3; a++) bw_flush(&o->raw[a]), o->bytes += o->raw[a].len;
}

/* One value of axis a. Without a branch on the data (escape aside): for a zero token the sign
 * step is coded as a certain symbol (start 0, freq 2^12: the state is unchanged) and no model
 * moves. */
ALWAYS_INLINE int tok_decode_one(TokModels *m, int adaptive, int a, int b, int pc, int sc, RansD *dd, RansD *ds,
                                 BitR *br, int64_t *out) {
    int ctx = tok_ctx(a, b, pc);
    uint32_t slot = (uint32_t)(dd->x & (CDF_TOTAL - 1));
    int t;
    uint32_t start, freq;
    if (adaptive == 2) { /* hrans: a branch on the zero flag, as today's decoder */
        prob *pz = &m->zero[a][b][pc];
        uint32_t p0 = *pz, zslot = (uint32_t)(dd->x & ((1u << PROB_BITS) - 1));
        int nz = zslot >= p0;
        ransd_advance(dd, nz ? p0 : 0, nz ? (1u << PROB_BITS) - p0 : p0, PROB_BITS);
        *pz = prob_moved((prob)p0, nz);
        if (!nz) {
            *out = 0;
            return 0;
        }
        slot = (uint32_t)(dd->x & (CDF_TOTAL - 1));
        t = cdf_find(m->cdf[ctx], slot);
        cdf_range(m->cdf[ctx], t, &start, &freq);
        cdf_update(m->cdf[ctx], &m->count[ctx], t);
        t += 1;
    } else if (adaptive) {
        t = cdf_find(m->cdf[ctx], slot);
        cdf_range(m->cdf[ctx], t, &start, &freq);
        cdf_update(m->cdf[ctx], &m->count[ctx], t);
    } else {
        const uint16_t *st = g_static.start[ctx];
        t = static_find(st, slot);
        start = st[t];
        freq = st[t + 1] - start;
    }
    ransd_advance(dd, start, freq, CDF_BITS);
    int nz = t != 0;
    prob *ps = &m->sign[a][sc];
    uint32_t p0 = *ps, sslot = (uint32_t)(ds->x & ((1u << PROB_BITS) - 1));
    int neg = nz & (sslot >= p0);
    uint32_t sfreq = neg ? (1u << PROB_BITS) - p0 : p0;
    ransd_advance(ds, neg ? p0 : 0, nz ? sfreq : 1u << PROB_BITS, PROB_BITS);
    prob moved = neg ? (prob)(p0 - (p0 >> ADAPT_SHIFT)) : (prob)(p0 + (((1u << PROB_BITS) - p0) >> ADAPT_SHIFT));
    *ps = nz ? moved : (prob)p0;
    uint64_t mag;
    if (__builtin_expect(t == ESC, 0)) {
        int k = (int)br_get(br, 6);
        if (k > 48) return -1;
        mag = 1;
        for (int left = k; left > 0;) {
            int cc = left < 24 ? left : 24;
            left -= cc;
            mag = (mag << cc) | br_get(br, cc);
        }
    } else {
        int k1 = (t >> 1) - 1; /* raw bits below the first mantissa bit */
        k1 = k1 > 0 ? k1 : 0;
        uint64_t low = br_get(br, k1);
        uint64_t lead = (uint64_t)(2 | (t & 1)) << k1;
        mag = t < 2 ? (uint64_t)t : lead | low;
    }
    *out = neg ? -(int64_t)mag : (int64_t)mag;
    return 0;
}

ALWAYS_INLINE int tok_decode_k(const Chunk *c, int adaptive, int sign_state, const TokOut *o, int64_t *out) {
    static TokModels m;
    tok_init(&m);
    RansD t0, t1, t2, s0, s1, s2;
    BitR b0, b1, b2;
    ransd_init(&t0, o->rans[0], o->rans_len[0]), ransd_init(&t1, o->rans[2], o->rans_len[2]);
    ransd_init(&t2, o->rans[4], o->rans_len[4]);
    ransd_init(&s0, o->rans[1], o->rans_len[1]), ransd_init(&s1, o->rans[3], o->rans_len[3]);
    ransd_init(&s2, o->rans[5], o->rans_len[5]);
    br_init(&b0, o->raw[0].buf, o->raw[0].len), br_init(&b1, o->raw[1].buf, o->raw[1].len);
    br_init(&b2, o->raw[2].buf, o->raw[2].len);
    int bad = 0;
    for (uint64_t j = 0; j < c->n; j += 3) {
        bad |= tok_decode_one(&m, adaptive, 0, c->bucket[j], c->pc[j], c->sc[j], &t0, sign_state ? &s0 : &t0, &b0, out + j);
        bad |= tok_decode_one(&m, adaptive, 1, c->bucket[j + 1], c->pc[j + 1], c->sc[j + 1], &t1, sign_state ? &s1 : &t1,
                              &b1, out + j + 1);
        bad |= tok_decode_one(&m, adaptive, 2, c->bucket[j + 2], c->pc[j + 2], c->sc[j + 2], &t2, sign_state ? &s2 : &t2,
                              &b2, out + j + 2);
    }
    const RansD *d[6] = {&t0, &s0, &t1, &s1, &t2, &s2};
    for (int i = 0; i < 6; i++)
        if (d[i]->x != RANS_L || (const uint8_t *)d[i]->p != o->rans[i] + o->rans_len[i]) return -1;
    return bad;
}

static int tok_decode(const Chunk *c, int adaptive, const TokOut *o, int64_t *out) {
    if (adaptive == 2) return g_sign_state ? tok_decode_k(c, 2, 1, o, out) : tok_decode_k(c, 2, 0, o, out);
    if (adaptive) return g_sign_state ? tok_decode_k(c, 1, 1, o, out) : tok_decode_k(c, 1, 0, o, out);
    return g_sign_state ? tok_decode_k(c, 0, 1, o, out) : tok_decode_k(c, 0, 0, o, out);
}

/* ------------------------------------------------------------------ hrc: today's coder, one token */
/* LZMA's range coder as today, today's zero flag and sign decisions, and in place of the unary
 * class bits and the first mantissa bit one symbol of the 16-token adaptive CDF (|r|'s token
 * less one, context (axis, bucket, previous class)); the low bits direct as today. One pass:
 * the range coder needs no reversal (its decoder divides once per token). */
ALWAYS_INLINE void enc_symbol(Enc *e, uint32_t start, uint32_t freq) {
    uint32_t r = e->range >> CDF_BITS;
    e->low += (uint64_t)r * start;
    e->range = r * freq;
    while (e->range < TOP) {
        e->range <<= 8;
        enc_shift_low(e);
    }
}

ALWAYS_INLINE void hrc_enc_one(Enc *e, Models *mb, TokModels *m, int a, int b, int pc, int sc, int64_t r) {
    enc_bit(e, &mb->zero[a][b][pc], r != 0);
    if (r == 0) return;
    enc_bit(e, &mb->sign[a][sc], r < 0);
    uint64_t mag = (uint64_t)(r < 0 ? -r : r);
    int k;
    int t = token_of(mag, &k), ctx = tok_ctx(a, b, pc);
    uint32_t start, freq;
    cdf_range(m->cdf[ctx], t - 1, &start, &freq);
    cdf_update(m->cdf[ctx], &m->count[ctx], t - 1);
    enc_symbol(e, start, freq);
    int left = t == ESC ? k : k - 1; /* an escape: k in 6 direct bits, then all k bits below the top */
    if (t == ESC) enc_direct(e, (uint32_t)k, 6);
    while (left > 0) {
        int c = left < 8 ? left : 8;
        left -= c;
        enc_direct(e, (uint32_t)((mag >> left) & ((1u << c) - 1)), c);
    }
}

static size_t hrc_encode(const Chunk *c, Enc e[3]) {
    static Models mb;
    static TokModels m;
    models_init(&mb), tok_init(&m);
    Enc e0, e1, e2;
    enc_init(&e0), enc_init(&e1), enc_init(&e2);
    for (uint64_t j = 0; j < c->n; j += 3) {
        hrc_enc_one(&e0, &mb, &m, 0, c->bucket[j], c->pc[j], c->sc[j], c->r[j]);
        hrc_enc_one(&e1, &mb, &m, 1, c->bucket[j + 1], c->pc[j + 1], c->sc[j + 1], c->r[j + 1]);
        hrc_enc_one(&e2, &mb, &m, 2, c->bucket[j + 2], c->pc[j + 2], c->sc[j + 2], c->r[j + 2]);
    }
    e[0] = e0, e[1] = e1, e[2] = e2;
    size_t total = 8;
    for (int a = 0; a < 3; a++) enc_flush(&e[a]), total += e[a].len;
    return total;
}

ALWAYS_INLINE int64_t hrc_dec_one(Dec *d, Models *mb, TokModels *m, int a, int b, int pc, int sc) {
    if (!dec_bit(d, &mb->zero[a][b][pc])) return 0;
    int neg = dec_bit(d, &mb->sign[a][sc]);
    int ctx = tok_ctx(a, b, pc);
    uint32_t r = d->range >> CDF_BITS;
    uint32_t v = d->code / r;
    v = v < CDF_TOTAL ? v : CDF_TOTAL - 1; /* corrupt data only */
    int t = cdf_find(m->cdf[ctx], v);
    uint32_t start, freq;
    cdf_range(m->cdf[ctx], t, &start, &freq);
    cdf_update(m->cdf[ctx], &m->count[ctx], t);
    d->code -= r * start;
    d->range = r * freq;
    while (d->range < TOP) {
        d->range <<= 8;
        d->code = (d->code << 8) | dec_byte(d);
    }
    t += 1;
    uint64_t mag;
    int left;
    if (t == 1) return neg ? -1 : 1;
    if (__builtin_expect(t == ESC, 0)) {
        int k = (int)dec_direct(d, 6);
        if (k > 48) k = 48; /* corrupt */
        mag = 1, left = k;
    } else {
        int k = t >> 1;
        mag = (uint64_t)(2 | (t & 1)), left = k - 1;
    }
    while (left > 0) {
        int c = left < 8 ? left : 8;
        left -= c;
        mag = (mag << c) | dec_direct(d, c);
    }
    return neg ? -(int64_t)mag : (int64_t)mag;
}

static int hrc_decode(const Chunk *c, Enc e[3], int64_t *out) {
    static Models mb;
    static TokModels m;
    models_init(&mb), tok_init(&m);
    Dec d0, d1, d2;
    dec_init(&d0, e[0].buf, e[0].len), dec_init(&d1, e[1].buf, e[1].len), dec_init(&d2, e[2].buf, e[2].len);
    for (uint64_t j = 0; j < c->n; j += 3) {
        out[j] = hrc_dec_one(&d0, &mb, &m, 0, c->bucket[j], c->pc[j], c->sc[j]);
        out[j + 1] = hrc_dec_one(&d1, &mb, &m, 1, c->bucket[j + 1], c->pc[j + 1], c->sc[j + 1]);
        out[j + 2] = hrc_dec_one(&d2, &mb, &m, 2, c->bucket[j + 2], c->pc[j + 2], c->sc[j + 2]);
    }
    const Dec *d[3] = {&d0, &d1, &d2};
    for (int a = 0; a < 3; a++)
        if (d[a]->overrun || d[a]->pos != d[a]->len) return -1;
    return 0;
}

/* ------------------------------------------------------------------ grp: group-batched, 4 lanes */
/* The traversal's groups (vertices of one level and colour: none is another's neighbour, so
 * every context of a group is known before any of its values is decoded) coded one axis at a
 * time, the group's values dealt round-robin over 4 interleaved rANS states of that axis (one
 * shared word stream), with the models frozen over the group and updated after it: the
 * lanes' chains do not wait on each other or on the model updates. Tokens, contexts and sign
 * models as arans; the raw bits in one bit stream per axis, in value order. */
#define LANES 4

static uint32_t *g_groups; /* vertices per group, in traversal order */
static size_t g_ngroups, g_group_vertices;

typedef struct {
    uint32_t *op; /* start << 16 | freq */
    uint8_t *scale, *lane;
    size_t n, cap;
} LaneOps;

static void lops_put(LaneOps *o, uint32_t start, uint32_t freq, int scale, int lane) {
    if (o->n == o->cap) {
        o->cap = o->cap ? 2 * o->cap : 1024;
        o->op = realloc(o->op, 4 * o->cap), o->scale = realloc(o->scale, o->cap), o->lane = realloc(o->lane, o->cap);
    }
    o->op[o->n] = start << 16 | freq, o->scale[o->n] = (uint8_t)scale, o->lane[o->n++] = (uint8_t)lane;
}

static uint8_t *lanes_encode(const LaneOps *o, size_t *len_out) {
    size_t cap = o->n + 2 * LANES + 2;
    uint32_t *buf = malloc(4 * cap), *p = buf + cap;
    uint64_t x[LANES];
    for (int l = 0; l < LANES; l++) x[l] = RANS_L;
    for (size_t k = o->n; k-- > 0;) {
        int l = o->lane[k], scale = o->scale[k];
        uint32_t start = o->op[k] >> 16, freq = o->op[k] & 0xFFFF;
        uint64_t x_max = ((RANS_L >> scale) << 32) * freq;
        if (x[l] >= x_max) *--p = (uint32_t)x[l], x[l] >>= 32;
        x[l] = ((x[l] / freq) << scale) + (x[l] % freq) + start;
    }
    for (int l = LANES; l-- > 0;) *--p = (uint32_t)(x[l] >> 32), *--p = (uint32_t)x[l];
    size_t words = (size_t)(buf + cap - p);
    uint8_t *out = calloc(1, 4 * words + 8);
    memcpy(out, p, 4 * words);
    free(buf);
    *len_out = 4 * words;
    return out;
}

typedef struct {
    uint8_t *rans[3];
    size_t rans_len[3];
    BitW raw[3];
    size_t bytes;
} GrpOut;

/* Code the group's values of axis a (j0: the group's first value of that axis, stride 3). */
static void grp_encode_axis(const Chunk *c, TokModels *m, uint64_t j0, uint32_t G, int a, LaneOps *o, BitW *raw,
                            uint8_t *tok) {
    for (uint32_t i = 0; i < G; i++) {
        uint64_t j = j0 + 3 * (uint64_t)i;
        int ctx = tok_ctx(a, c->bucket[j], c->pc[j]), lane = (int)(i % LANES);
        int64_t r = c->r[j];
        uint64_t mag = (uint64_t)(r < 0 ? -r : r);
        int k, t = token_of(mag, &k);
        uint32_t start, freq;
        cdf_range(m->cdf[ctx], t, &start, &freq);
        lops_put(o, start, freq, CDF_BITS, lane);
        tok[i] = (uint8_t)t;
        if (t == 0) continue;
        uint32_t p0 = m->sign[a][c->sc[j]];
        int neg = r < 0;
        lops_put(o, neg ? p0 : 0, neg ? (1u << PROB_BITS) - p0 : p0, PROB_BITS, lane);
        if (t == ESC) {
            bw_put(raw, (uint64_t)k, 6);
            for (int left = k; left > 0;) {
                int cc = left < 24 ? left : 24;
                left -= cc;
                bw_put(raw, (mag >> left) & ((1ull << cc) - 1), cc);
            }
        } else if (k >= 2) {
            bw_put(raw, mag & ((1ull << (k - 1)) - 1), k - 1);
        }
    }
}

/* The models move after the group, in value order: the same on both sides. */
ALWAYS_INLINE void grp_update(const Chunk *c, TokModels *m, uint64_t j0, uint32_t G, int a, const uint8_t *tok) {
    for (uint32_t i = 0; i < G; i++) {
        uint64_t j = j0 + 3 * (uint64_t)i;
        int ctx = tok_ctx(a, c->bucket[j], c->pc[j]), t = tok[i];
        cdf_update(m->cdf[ctx], &m->count[ctx], t);
        if (t) {
            prob *ps = &m->sign[a][c->sc[j]];
            *ps = prob_moved(*ps, c->r[j] < 0);
        }
    }
}

static int grp_frames(const Chunk *c) {
    uint64_t per = 3 * (uint64_t)g_group_vertices;
    return per && c->n % per == 0 ? (int)(c->n / per) : -1;
}

static void grp_encode(const Chunk *c, GrpOut *o) {
    static TokModels m;
    static uint8_t tok[1 << 20];
    tok_init(&m);
    LaneOps ops[3] = {{0}};
    for (int a = 0; a < 3; a++) bw_init(&o->raw[a], c->n / 8 + 16);
    int frames = grp_frames(c);
    uint64_t j = 0;
    for (int f = 0; f < frames; f++)
        for (size_t g = 0; g < g_ngroups; g++) {
            uint32_t G = g_groups[g];
            for (int a = 0; a < 3; a++) {
                grp_encode_axis(c, &m, j + (uint64_t)a, G, a, &ops[a], &o->raw[a], tok);
                grp_update(c, &m, j + (uint64_t)a, G, a, tok);
            }
            j += 3 * (uint64_t)G;
        }
    o->bytes = 4 * 5; /* u32 lengths: rans x, y, z, raw x, y */
    for (int a = 0; a < 3; a++) {
        o->rans[a] = lanes_encode(&ops[a], &o->rans_len[a]);
        bw_flush(&o->raw[a]);
        o->bytes += o->rans_len[a] + o->raw[a].len;
        free(ops[a].op), free(ops[a].scale), free(ops[a].lane);
    }
}

ALWAYS_INLINE int64_t grp_dec_value(TokModels *m, int a, int ctx, int sc, uint64_t *x, const uint32_t **pp, BitR *br,
                                    uint8_t *tok) {
    const int16_t *cdf = m->cdf[ctx];
    uint32_t slot = (uint32_t)(*x & (CDF_TOTAL - 1));
    int t = cdf_find(cdf, slot);
    uint32_t start, freq;
    cdf_range(cdf, t, &start, &freq);
    RansD d = {*x, *pp, 0};
    ransd_advance(&d, start, freq, CDF_BITS);
    int nz = t != 0;
    uint32_t p0 = m->sign[a][sc], sslot = (uint32_t)(d.x & ((1u << PROB_BITS) - 1));
    int neg = nz & (sslot >= p0);
    uint32_t sfreq = neg ? (1u << PROB_BITS) - p0 : p0;
    ransd_advance(&d, neg ? p0 : 0, nz ? sfreq : 1u << PROB_BITS, PROB_BITS);
    *x = d.x, *pp = d.p;
    *tok = (uint8_t)t;
    uint64_t mag;
    if (__builtin_expect(t == ESC, 0)) {
        int k = (int)br_get(br, 6);
        k = k > 48 ? 48 : k; /* corrupt */
        mag = 1;
        for (int left = k; left > 0;) {
            int cc = left < 24 ? left : 24;
            left -= cc;
            mag = (mag << cc) | br_get(br, cc);
        }
    } else {
        int k1 = (t >> 1) - 1;
        k1 = k1 > 0 ? k1 : 0;
        uint64_t low = br_get(br, k1);
        mag = t < 2 ? (uint64_t)t : ((uint64_t)(2 | (t & 1)) << k1) | low;
    }
    return neg ? -(int64_t)mag : (int64_t)mag;
}

static int grp_decode(const Chunk *c, const GrpOut *o, int64_t *out) {
    static TokModels m;
    static uint8_t tok[1 << 20];
    tok_init(&m);
    uint64_t X[3][LANES];
    const uint32_t *P[3];
    BitR br[3];
    for (int a = 0; a < 3; a++) {
        P[a] = (const uint32_t *)o->rans[a];
        for (int l = 0; l < LANES; l++) X[a][l] = (uint64_t)P[a][0] | (uint64_t)P[a][1] << 32, P[a] += 2;
        br_init(&br[a], o->raw[a].buf, o->raw[a].len);
    }
    int frames = grp_frames(c);
    uint64_t j = 0;
    for (int f = 0; f < frames; f++)
        for (size_t g = 0; g < g_ngroups; g++) {
            uint32_t G = g_groups[g];
            for (int a = 0; a < 3; a++) {
                uint64_t x0 = X[a][0], x1 = X[a][1], x2 = X[a][2], x3 = X[a][3];
                const uint32_t *p = P[a];
                BitR b = br[a];
                uint64_t j0 = j + (uint64_t)a;
                uint32_t i = 0;
#define GRP_ONE(xl)                                                                                                  \
    do {                                                                                                             \
        uint64_t jj = j0 + 3 * (uint64_t)i;                                                                          \
        out[jj] = grp_dec_value(&m, a, tok_ctx(a, c->bucket[jj], c->pc[jj]), c->sc[jj], &xl, &p, &b, tok + i);      \
        i++;                                                                                                         \
    } while (0)
                for (; i + LANES <= G;) {
                    GRP_ONE(x0);
                    GRP_ONE(x1);
                    GRP_ONE(x2);
                    GRP_ONE(x3);
                }
                if (i < G) GRP_ONE(x0);
                if (i < G) GRP_ONE(x1);
                if (i < G) GRP_ONE(x2);
#undef GRP_ONE
                X[a][0] = x0, X[a][1] = x1, X[a][2] = x2, X[a][3] = x3, P[a] = p, br[a] = b;
                grp_update(c, &m, j0, G, a, tok);
            }
            j += 3 * (uint64_t)G;
        }
    for (int a = 0; a < 3; a++) {
        for (int l = 0; l < LANES; l++)
            if (X[a][l] != RANS_L) return -1;
        if ((const uint8_t *)P[a] != o->rans[a] + o->rans_len[a]) return -1;
    }
    return 0;
}

static int read_groups(const char *path) {
    FILE *f = fopen(path, "r");
    if (!f) return -1;
    size_t cap = 1024;
    g_groups = malloc(4 * cap), g_ngroups = 0, g_group_vertices = 0;
    unsigned long v;
    while (fscanf(f, "%lu", &v) == 1) {
        if (v == 0 || v > (1u << 20)) {
            fclose(f);
            return -1;
        }
        if (g_ngroups == cap) g_groups = realloc(g_groups, 4 * (cap *= 2));
        g_groups[g_ngroups++] = (uint32_t)v, g_group_vertices += v;
    }
    fclose(f);
    return g_ngroups ? 0 : -1;
}

/* ------------------------------------------------------------------ main */
int main(int argc, char **argv) {
    if (argc < 2) {
        fprintf(stderr, "usage: proto_coder LOG [repeats] [rate_min rate_max [sign_state]]\n");
        return 2;
    }
    int repeats = argc > 2 ? atoi(argv[2]) : 5;
    if (argc > 4) g_rate_min = atoi(argv[3]), g_rate_max = atoi(argv[4]);
    if (argc > 5) g_sign_state = atoi(argv[5]) != 0;
    if (repeats < 1 || repeats > 1000 || g_rate_min < 1 || g_rate_max > 14 || g_rate_min > g_rate_max) {
        fprintf(stderr, "proto_coder: bad arguments\n");
        return 2;
    }
    const char *groups = getenv("PROTO_GROUPS"); /* vertices per traversal group: enables grp */
    if (groups && read_groups(groups)) {
        fprintf(stderr, "proto_coder: %s: not a list of group sizes\n", groups);
        return 2;
    }
    Chunk *chunks;
    uint32_t nc;
    if (read_log(argv[1], &chunks, &nc)) {
        fprintf(stderr, "proto_coder: %s: not a readable log\n", argv[1]);
        return 2;
    }
    int status = 0;
    for (uint32_t ci = 0; ci < nc; ci++) {
        const Chunk *c = &chunks[ci];
        int ordered = c->n % 3 == 0;
        for (uint64_t j = 0; ordered && j < c->n; j++) ordered = c->axis[j] == j % 3;
        if (!ordered) {
            fprintf(stderr, "proto_coder: chunk %u: values not in axis order 0, 1, 2\n", ci);
            return 2;
        }
        int64_t *dec = malloc(8 * c->n + 8);
        enum { N_DESIGNS = 6 };
        static const char *names[N_DESIGNS] = {"base", "arans", "srans", "hrans", "hrc", "grp"};
        static const int mode_of[N_DESIGNS] = {-1, 1, 0, 2, -1, -1}; /* tok_encode's `adaptive` */
        int with_groups = groups && grp_frames(c) > 0;
        if (groups && !with_groups) fprintf(stderr, "proto_coder: chunk %u: not whole frames of the groups\n", ci);
        double best[N_DESIGNS][2];
        size_t bytes[N_DESIGNS] = {0};
        for (int k = 0; k < N_DESIGNS; k++) best[k][0] = best[k][1] = 1e30;
        for (int rep = 0; rep < repeats; rep++) {
            for (int design = 0; design < N_DESIGNS - !with_groups; design++) {
                double t0 = cpu_now(), t1, t2;
                if (design == 5) {
                    GrpOut o;
                    grp_encode(c, &o);
                    bytes[5] = o.bytes;
                    t1 = cpu_now();
                    int bad = grp_decode(c, &o, dec);
                    t2 = cpu_now();
                    if (bad || memcmp(dec, c->r, 8 * c->n)) status = 1, fprintf(stderr, "grp: round trip differs\n");
                    for (int a = 0; a < 3; a++) free(o.rans[a]), free(o.raw[a].buf);
                } else if (design == 0 || design == 4) {
                    Enc e[3];
                    bytes[design] = design ? hrc_encode(c, e) : base_encode(c, e);
                    t1 = cpu_now();
                    int bad = design ? hrc_decode(c, e, dec) : base_decode(c, e, dec);
                    t2 = cpu_now();
                    if (bad || memcmp(dec, c->r, 8 * c->n))
                        status = 1, fprintf(stderr, "%s: round trip differs\n", names[design]);
                    for (int a = 0; a < 3; a++) free(e[a].buf);
                } else {
                    TokOut o;
                    int adaptive = mode_of[design];
                    tok_encode(c, adaptive, &o);
                    bytes[design] = o.bytes;
                    t1 = cpu_now();
                    int bad = tok_decode(c, adaptive, &o, dec);
                    t2 = cpu_now();
                    if (bad || memcmp(dec, c->r, 8 * c->n))
                        status = 1, fprintf(stderr, "%s: round trip differs\n", names[design]);
                    tok_free(&o);
                }
                if (t1 - t0 < best[design][0]) best[design][0] = t1 - t0;
                if (t2 - t1 < best[design][1]) best[design][1] = t2 - t1;
            }
        }
        printf("chunk %u: %llu values, kernel wrote %u B (split %u); base %s the kernel's bytes\n", ci,
               (unsigned long long)c->n, c->real_bytes, c->split, bytes[0] == c->real_bytes ? "==" : "!=");
        for (int k = 0; k < N_DESIGNS - !with_groups; k++)
            printf("  %-5s %9zu B (%+6.2f %% vs base)  encode %6.2f ns/value  decode %6.2f ns/value\n", names[k], bytes[k],
                   100.0 * ((double)bytes[k] / (double)bytes[0] - 1), 1e9 * best[k][0] / c->n, 1e9 * best[k][1] / c->n);
        if (bytes[0] != c->real_bytes) status = 1;
        free(dec);
    }
    return status;
}
