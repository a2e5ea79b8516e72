/* A "free coder" for the kernel (docs/bench/fast-coder.md §5c): build_hrc_kernel.sh puts it in
 * place of vcm/codec/kernels/rangecoder.h in a copy of 1dee2cc's kernel. enc_value stores the
 * residual in a process-wide array and codes nothing; dec_value hands the stored residuals back
 * in call order. So a decode gives the right values only right after an encode of the same chunk
 * in the same module, on the one-thread loop (one core: the axis threads would reorder the calls);
 * what the loop costs without any entropy coding is what is timed. Not a codec. Otherwise a copy
 * of vcm/codec/kernels/rangecoder.h. */
#ifndef PROTO_ORACLE_CODER_H
#define PROTO_ORACLE_CODER_H
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define PROB_BITS 12
#define PROB_INIT (1u << (PROB_BITS - 1))
#define ADAPT_SHIFT 5
#define TOP (1u << 24)
#define N_BUCKETS 48 /* 0..46 from the neighbours' mean |r|, 47: no decoded neighbour */
#define N_PREV 4     /* previous frame's |r| of the same vertex/axis: 0, 1, >=2, none */
#define N_CLASS 49   /* magnitude classes k (|r| in [2^k, 2^(k+1))) */
#define ABS_SAT (1 << 20)
#define VALUE_CAP ((int64_t)1 << 50) /* |decoded value| above this: corrupt */

typedef int64_t i64;
typedef __int128 i128;
typedef uint16_t prob;

#ifdef VCM_PROFILE /* a profiling build only (docs/kernels.md): decisions counted by kind */
static uint64_t prof_count[8]; /* values, zero flags, signs, class bits, mantissa bits, direct calls, direct bits, renorm */
#define PROF(i, k) (prof_count[i] += (uint64_t)(k))
#else
#define PROF(i, k) ((void)0)
#endif

typedef struct {
    prob zero[3][N_BUCKETS][N_PREV];
    prob sign[3][3];
    prob cls[3][N_BUCKETS][N_CLASS - 1];
    prob mant[3][N_CLASS];
} Models;

static void models_init(Models *m) {
    prob *p = (prob *)m;
    size_t n = sizeof(Models) / sizeof(prob);
    for (size_t i = 0; i < n; i++) p[i] = PROB_INIT;
}

static i64 *oracle_buf; /* the residuals of the last encode call, in call order */
static size_t oracle_n, oracle_cap, oracle_pos;

/* ------------------------------------------------------------------ range encoder */
typedef struct {
    uint64_t low;
    uint32_t range;
    uint8_t cache;
    uint64_t cache_size;
    uint8_t *buf;
    size_t len, cap;
    int first; /* the first byte the LZMA scheme emits is always 0: it is not stored */
    int oom;
    size_t first_len; /* enc_flushed_len after the chunk's frame 0 (the encoder's trial, residual.py) */
} Enc;

static void enc_init(Enc *e) {
    oracle_n = 0; /* every coder of a call is set up before its first value */
    e->low = 0;
    e->range = 0xFFFFFFFFu;
    e->cache = 0;
    e->cache_size = 1;
    e->cap = 1 << 16;
    e->buf = (uint8_t *)malloc(e->cap);
    e->len = 0;
    e->first = 1;
    e->oom = e->buf == NULL;
    e->first_len = 0;
}

static void enc_byte(Enc *e, uint8_t b) {
    if (e->first) {
        e->first = 0;
        return;
    }
    if (e->oom) return;
    if (e->len == e->cap) {
        size_t nc = e->cap * 2;
        uint8_t *nb = (uint8_t *)realloc(e->buf, nc);
        if (!nb) {
            e->oom = 1;
            return;
        }
        e->buf = nb;
        e->cap = nc;
    }
    e->buf[e->len++] = b;
}

static void enc_shift_low(Enc *e) {
    if ((uint32_t)e->low < 0xFF000000u || (e->low >> 32) != 0) {
        uint8_t carry = (uint8_t)(e->low >> 32);
        uint8_t temp = e->cache;
        do {
            enc_byte(e, (uint8_t)(temp + carry));
            temp = 0xFF;
        } while (--e->cache_size != 0);
        e->cache = (uint8_t)(e->low >> 24);
    }
    e->cache_size++;
    e->low = (e->low & 0x00FFFFFFu) << 8;
}

static inline void enc_bit(Enc *e, prob *p, int bit) {
    uint32_t bound = (e->range >> PROB_BITS) * (uint32_t)*p;
    if (!bit) {
        e->range = bound;
        *p = (prob)(*p + (((1u << PROB_BITS) - *p) >> ADAPT_SHIFT));
    } else {
        e->low += bound;
        e->range -= bound;
        *p = (prob)(*p - (*p >> ADAPT_SHIFT));
    }
    while (e->range < TOP) {
        e->range <<= 8;
        PROF(7, 1);
        enc_shift_low(e);
    }
}

/* c (1..8) equiprobable bits at once: value in [0, 2^c) */
static inline void enc_direct(Enc *e, uint32_t value, int c) {
    e->range >>= c;
    e->low += (uint64_t)e->range * value;
    while (e->range < TOP) {
        e->range <<= 8;
        enc_shift_low(e);
    }
}

static void enc_flush(Enc *e) {
    for (int i = 0; i < 5; i++) enc_shift_low(e);
}

/* The length enc_flush would leave, the coder untouched: enc_shift_low's byte count, five times
 * (the do-while emits cache_size bytes, the first byte of the stream not stored). So a chunk's
 * coding of frame 0 alone is as long as the state after frame 0 of a longer chunk flushed. */
static size_t enc_flushed_len(const Enc *e) {
    uint64_t low = e->low, cs = e->cache_size;
    size_t len = e->len;
    int first = e->first;
    for (int i = 0; i < 5; i++) {
        if ((uint32_t)low < 0xFF000000u || (low >> 32) != 0) {
            len += (size_t)cs - (size_t)(first && cs);
            first = 0, cs = 0;
        }
        cs++;
        low = (low & 0x00FFFFFFu) << 8;
    }
    return len;
}

/* ------------------------------------------------------------------ range decoder */
typedef struct {
    uint32_t range, code;
    const uint8_t *buf;
    size_t len, pos;
    int overrun;
} Dec;

static inline uint8_t dec_byte(Dec *d) {
    if (d->pos < d->len) return d->buf[d->pos++];
    d->overrun = 1;
    return 0;
}

/* Every coder of a call is set up before its first value: the read position starts again; the
 * stream counts as consumed (the kernel's end checks pass). */
static void dec_init(Dec *d, const uint8_t *buf, size_t len) {
    d->buf = buf;
    d->len = len;
    d->pos = len;
    d->overrun = 0;
    d->range = 0xFFFFFFFFu;
    d->code = 0;
    oracle_pos = 0;
}

static inline int dec_bit(Dec *d, prob *p) {
    uint32_t bound = (d->range >> PROB_BITS) * (uint32_t)*p;
    int bit;
    if (d->code < bound) {
        d->range = bound;
        *p = (prob)(*p + (((1u << PROB_BITS) - *p) >> ADAPT_SHIFT));
        bit = 0;
    } else {
        d->code -= bound;
        d->range -= bound;
        *p = (prob)(*p - (*p >> ADAPT_SHIFT));
        bit = 1;
    }
    while (d->range < TOP) {
        d->range <<= 8;
        d->code = (d->code << 8) | dec_byte(d);
    }
    return bit;
}

static inline uint32_t dec_direct(Dec *d, int c) {
    d->range >>= c;
    uint32_t value = d->code / d->range;
    if (value >> c) { /* no encoder writes it: corrupt data */
        d->overrun = 1;
        value = 0;
    }
    d->code -= value * d->range;
    while (d->range < TOP) {
        d->range <<= 8;
        d->code = (d->code << 8) | dec_byte(d);
    }
    return value;
}

/* ------------------------------------------------------------------ binarisation */
static inline int bitlen64(uint64_t x) { return x ? 64 - __builtin_clzll(x) : 0; }

static inline int prev_class(i64 r) { return r == 0 ? 0 : (r == 1 || r == -1) ? 1 : 2; }
static inline int sign_class(i64 r) { return r == 0 ? 0 : r > 0 ? 1 : 2; }

static inline void enc_value(Enc *e, Models *m, int a, int b, int pc, int sc, i64 r) {
    (void)e, (void)m, (void)a, (void)b, (void)pc, (void)sc;
    if (oracle_n == oracle_cap) {
        size_t nc = oracle_cap ? 2 * oracle_cap : (size_t)1 << 20;
        i64 *nb = (i64 *)realloc(oracle_buf, nc * sizeof *nb);
        if (!nb) return; /* a benchmark's build: out of memory leaves the values short */
        oracle_buf = nb, oracle_cap = nc;
    }
    oracle_buf[oracle_n++] = r;
}

static inline i64 dec_value(Dec *d, Models *m, int a, int b, int pc, int sc) {
    (void)d, (void)m, (void)a, (void)b, (void)pc, (void)sc;
    return oracle_pos < oracle_n ? oracle_buf[oracle_pos++] : 0;
}
#endif
