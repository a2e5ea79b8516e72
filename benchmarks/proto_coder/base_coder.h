/* COPY of vcm/codec/kernels/rangecoder.h at 1dee2cc (helper P, docs/bench/fast-coder.md): the baseline
 * coder of the prototype, kept here so that edits to the kernel this session do not move it.
 * Adaptive binary range coder and residual binarisation of the vcm kernel (docs/format.md, 3.3.4).
 * Included by _ckernel.c only; everything is static. */
#ifndef PROTO_BASE_CODER_H
#define PROTO_BASE_CODER_H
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

static void dec_init(Dec *d, const uint8_t *buf, size_t len) {
    d->buf = buf;
    d->len = len;
    d->pos = 0;
    d->overrun = 0;
    d->range = 0xFFFFFFFFu;
    d->code = 0;
    for (int i = 0; i < 4; i++) d->code = (d->code << 8) | dec_byte(d);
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

/* Code r (|r| < 2^49) in contexts (axis, bucket, pc = previous-frame class, sc = its sign). */
static inline void enc_value(Enc *e, Models *m, int a, int b, int pc, int sc, i64 r) {
#ifdef VCM_PROFILE_NOCODE /* prediction and contexts only: what the coder costs is the difference */
    (void)e, (void)m, (void)a, (void)b, (void)pc, (void)sc, (void)r;
    return;
#endif
    PROF(0, 1), PROF(1, 1);
    enc_bit(e, &m->zero[a][b][pc], r != 0);
    if (r == 0) return;
    PROF(2, 1);
    enc_bit(e, &m->sign[a][sc], r < 0);
    uint64_t mag = (uint64_t)(r < 0 ? -r : r);
    int k = bitlen64(mag) - 1;
    PROF(3, k + (k < N_CLASS - 1)), PROF(4, k >= 1), PROF(5, k >= 2 ? (k - 1 + 7) / 8 : 0), PROF(6, k >= 2 ? k - 1 : 0);
    for (int j = 0; j < k; j++) enc_bit(e, &m->cls[a][b][j], 1);
    if (k < N_CLASS - 1) enc_bit(e, &m->cls[a][b][k], 0);
    if (k >= 1) {
        enc_bit(e, &m->mant[a][k], (int)((mag >> (k - 1)) & 1));
        for (int left = k - 1; left > 0;) { /* bits k-2 .. 0, up to 8 at a time, high first */
            int c = left < 8 ? left : 8;
            left -= c;
            enc_direct(e, (uint32_t)((mag >> left) & ((1u << c) - 1)), c);
        }
    }
}

static inline i64 dec_value(Dec *d, Models *m, int a, int b, int pc, int sc) {
    if (!dec_bit(d, &m->zero[a][b][pc])) return 0;
    int neg = dec_bit(d, &m->sign[a][sc]);
    int k = 0;
    while (k < N_CLASS - 1 && dec_bit(d, &m->cls[a][b][k])) k++;
    uint64_t mag = 1;
    if (k >= 1) {
        mag = (mag << 1) | (uint64_t)dec_bit(d, &m->mant[a][k]);
        for (int left = k - 1; left > 0;) {
            int c = left < 8 ? left : 8;
            left -= c;
            mag = (mag << c) | dec_direct(d, c);
        }
    }
    return neg ? -(i64)mag : (i64)mag;
}
#endif
