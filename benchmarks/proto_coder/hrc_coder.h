/* The prototype's "hrc" design as a drop-in rangecoder.h for the kernel (docs/bench/fast-coder.md):
 * build_hrc_kernel.sh puts it in place of vcm/codec/kernels/rangecoder.h in a copy of 1dee2cc's
 * kernel, so the compiled loop itself can be timed with it. NOT stream-compatible with vcm: the
 * unary class bits and the first mantissa bit are one adaptive 16-token symbol (proto_coder.c's
 * hrc, the same arithmetic); the range coder, zero flag, sign and direct bits are today's
 * (vcm/codec/kernels/rangecoder.h). Everything is static. */
#ifndef PROTO_HRC_CODER_H
#define PROTO_HRC_CODER_H
#include <emmintrin.h> /* SSE2: baseline x86-64 */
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

#define CDF_BITS 15
#define CDF_TOTAL (1u << CDF_BITS)
#define NT 16
#define ESC (NT - 1)
#define CDF_FREE (CDF_TOTAL - NT)

typedef struct {
    prob zero[3][N_BUCKETS][N_PREV];
    prob sign[3][3];
    int16_t cdf[3][N_BUCKETS][N_PREV][NT]; /* |r|'s token less one, as proto_coder.c's hrc */
    uint16_t count[3][N_BUCKETS][N_PREV];
} Models;

static void models_init(Models *m) {
    for (int a = 0; a < 3; a++) {
        for (int b = 0; b < N_BUCKETS; b++)
            for (int p = 0; p < N_PREV; p++) {
                m->zero[a][b][p] = PROB_INIT;
                m->count[a][b][p] = 0;
                for (int i = 0; i < NT; i++) m->cdf[a][b][p][i] = (int16_t)((CDF_FREE * (uint32_t)i) / NT);
            }
        for (int s = 0; s < 3; s++) m->sign[a][s] = PROB_INIT;
    }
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

/* ------------------------------------------------------------------ binarisation (hrc) */
static inline int bitlen64(uint64_t x) { return x ? 64 - __builtin_clzll(x) : 0; }

static inline int prev_class(i64 r) { return r == 0 ? 0 : (r == 1 || r == -1) ? 1 : 2; }
static inline int sign_class(i64 r) { return r == 0 ? 0 : r > 0 ? 1 : 2; }

static inline void cdf_update(int16_t *cdf, uint16_t *count, int s) {
    int r = 2 + (*count >> 4);
    int rate = r < 7 ? r : 7;
    *count += *count < 255;
    __m128i sv = _mm_set1_epi16((short)s), top = _mm_set1_epi16((short)CDF_FREE), sh = _mm_cvtsi32_si128(rate);
    __m128i idx0 = _mm_setr_epi16(0, 1, 2, 3, 4, 5, 6, 7), idx1 = _mm_setr_epi16(8, 9, 10, 11, 12, 13, 14, 15);
    for (int h = 0; h < 2; h++) {
        __m128i *pp = (__m128i *)(cdf + 8 * h);
        __m128i c = _mm_loadu_si128(pp);
        __m128i target = _mm_and_si128(_mm_cmpgt_epi16(h ? idx1 : idx0, sv), top);
        _mm_storeu_si128(pp, _mm_add_epi16(c, _mm_sra_epi16(_mm_sub_epi16(target, c), sh)));
    }
}

static inline int cdf_find(const int16_t *cdf, uint32_t slot) {
    __m128i idx0 = _mm_setr_epi16(0, 1, 2, 3, 4, 5, 6, 7), idx1 = _mm_setr_epi16(8, 9, 10, 11, 12, 13, 14, 15);
    __m128i c0 = _mm_add_epi16(_mm_loadu_si128((const __m128i *)cdf), idx0);
    __m128i c1 = _mm_add_epi16(_mm_loadu_si128((const __m128i *)(cdf + 8)), idx1);
    __m128i sv = _mm_set1_epi16((short)slot);
    int mask = _mm_movemask_epi8(_mm_packs_epi16(_mm_cmpgt_epi16(c0, sv), _mm_cmpgt_epi16(c1, sv)));
    return __builtin_ctz((unsigned)mask | 0x10000u) - 1;
}

static inline void cdf_range(const int16_t *cdf, int s, uint32_t *start, uint32_t *freq) {
    uint32_t lo = (uint32_t)cdf[s] + (uint32_t)s;
    uint32_t hi = s + 1 < NT ? (uint32_t)cdf[s + 1] + (uint32_t)(s + 1) : CDF_TOTAL;
    *start = lo, *freq = hi - lo;
}

static inline void enc_value(Enc *e, Models *m, int a, int b, int pc, int sc, i64 r) {
    enc_bit(e, &m->zero[a][b][pc], r != 0);
    if (r == 0) return;
    enc_bit(e, &m->sign[a][sc], r < 0);
    uint64_t mag = (uint64_t)(r < 0 ? -r : r);
    int k = bitlen64(mag) - 1;
    int t = k == 0 ? 1 : 2 * k + (int)((mag >> (k - 1)) & 1);
    t = t < ESC ? t : ESC;
    uint32_t start, freq;
    cdf_range(m->cdf[a][b][pc], t - 1, &start, &freq);
    cdf_update(m->cdf[a][b][pc], &m->count[a][b][pc], t - 1);
    uint32_t rr = e->range >> CDF_BITS;
    e->low += (uint64_t)rr * start;
    e->range = rr * freq;
    while (e->range < TOP) {
        e->range <<= 8;
        enc_shift_low(e);
    }
    int left = t == ESC ? k : k - 1;
    if (t == ESC) enc_direct(e, (uint32_t)k, 6);
    while (left > 0) {
        int c = left < 8 ? left : 8;
        left -= c;
        enc_direct(e, (uint32_t)((mag >> left) & ((1u << c) - 1)), c);
    }
}

static inline i64 dec_value(Dec *d, Models *m, int a, int b, int pc, int sc) {
    if (!dec_bit(d, &m->zero[a][b][pc])) return 0;
    int neg = dec_bit(d, &m->sign[a][sc]);
    uint32_t rr = d->range >> CDF_BITS;
    uint32_t v = d->code / rr;
    if (v >= CDF_TOTAL) { /* no encoder writes it: corrupt data */
        d->overrun = 1;
        v = CDF_TOTAL - 1;
    }
    int t = cdf_find(m->cdf[a][b][pc], v);
    uint32_t start, freq;
    cdf_range(m->cdf[a][b][pc], t, &start, &freq);
    cdf_update(m->cdf[a][b][pc], &m->count[a][b][pc], t);
    d->code -= rr * start;
    d->range = rr * freq;
    while (d->range < TOP) {
        d->range <<= 8;
        d->code = (d->code << 8) | dec_byte(d);
    }
    t += 1;
    if (t == 1) return neg ? -1 : 1;
    uint64_t mag;
    int left;
    if (t == ESC) {
        int k = (int)dec_direct(d, 6);
        if (k > 48) d->overrun = 1, k = 48;
        mag = 1, left = k;
    } else {
        mag = (uint64_t)(2 | (t & 1)), left = (t >> 1) - 1;
    }
    while (left > 0) {
        int c = left < 8 ? left : 8;
        left -= c;
        mag = (mag << c) | dec_direct(d, c);
    }
    return neg ? -(i64)mag : (i64)mag;
}
#endif
