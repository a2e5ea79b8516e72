/* The binary range coder of topology method 3 (vcm/codec/kernels/_cconnect.c), with its
 * integer coding and integer-only cost estimates: LZMA's coder, 12-bit probabilities
 * (docs/format-topology.md section 4.1). Part of the _cconnect extension only. */
#ifndef VCM_CCONNECT_CODER_H
#define VCM_CCONNECT_CODER_H

#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>

#define PROB_BITS 12
#define PROB_INIT (1 << (PROB_BITS - 1))
#define MOVE 4
#define TOP (1u << 24)
#define INT_LEN 33
#define INT_SIZE (INT_LEN + 4 * INT_LEN)

/* the per-bit coder calls sit in the hot loop: inlined where the compiler allows it */
#if defined(__GNUC__) || defined(__clang__)
#define CODER_INLINE static inline __attribute__((always_inline))
#else
#define CODER_INLINE static inline
#endif

/* ------------------------------------------------------------------ range coder */
typedef struct {
    uint64_t low;
    uint32_t range;
    uint8_t cache;
    uint64_t cache_size;
    uint8_t *out;
    size_t n, cap;
    int oom;
} Enc;

static void enc_byte(Enc *e, uint8_t b) {
    if (e->n == e->cap) {
        size_t cap = e->cap ? 2 * e->cap : 4096;
        uint8_t *p = (uint8_t *)realloc(e->out, cap);
        if (!p) {
            e->oom = 1;
            return;
        }
        e->out = p;
        e->cap = cap;
    }
    e->out[e->n++] = b;
}

static void shift_low(Enc *e) {
    if ((uint32_t)e->low < 0xFF000000u || (e->low >> 32) != 0) {
        uint8_t carry = (uint8_t)(e->low >> 32);
        uint8_t temp = e->cache;
        do {
            enc_byte(e, (uint8_t)(temp + carry));
            temp = 0xFF;
        } while (--e->cache_size != 0);
        e->cache = (uint8_t)((uint32_t)e->low >> 24);
    }
    e->cache_size++;
    e->low = (uint64_t)(((uint32_t)e->low & 0x00FFFFFFu) << 8);
}

CODER_INLINE void enc_bit(Enc *e, uint16_t *p, int bit) {
    uint32_t bound = (e->range >> PROB_BITS) * (uint32_t)*p;
    if (bit) {
        e->low += bound;
        e->range -= bound;
        *p = (uint16_t)(*p - (*p >> MOVE));
    } else {
        e->range = bound;
        *p = (uint16_t)(*p + (((1u << PROB_BITS) - *p) >> MOVE));
    }
    while (e->range < TOP) {
        e->range <<= 8;
        shift_low(e);
    }
}

static void enc_direct(Enc *e, uint64_t value, int n) {
    for (int k = n - 1; k >= 0; k--) {
        e->range >>= 1;
        if ((value >> k) & 1) e->low += e->range;
        while (e->range < TOP) {
            e->range <<= 8;
            shift_low(e);
        }
    }
}

typedef struct {
    const uint8_t *data;
    size_t len, pos;
    uint32_t range, code;
} Dec;

CODER_INLINE uint8_t dec_byte(Dec *d) {
    size_t p = d->pos;
    if (d->pos <= d->len) d->pos++; /* past the end: zeros; the decoder stops at the corner that read it (pos > len) */
    return p < d->len ? d->data[p] : 0;
}

static void dec_init(Dec *d, const uint8_t *data, size_t len) {
    d->data = data;
    d->len = len;
    d->pos = 0;
    d->range = 0xFFFFFFFFu;
    d->code = 0;
    for (int i = 0; i < 5; i++) d->code = (d->code << 8) | dec_byte(d);
}

CODER_INLINE int dec_bit(Dec *d, uint16_t *p) {
    uint32_t bound = (d->range >> PROB_BITS) * (uint32_t)*p;
    int b;
    if (d->code < bound) {
        d->range = bound;
        *p = (uint16_t)(*p + (((1u << PROB_BITS) - *p) >> MOVE));
        b = 0;
    } else {
        d->code -= bound;
        d->range -= bound;
        *p = (uint16_t)(*p - (*p >> MOVE));
        b = 1;
    }
    while (d->range < TOP) {
        d->range <<= 8;
        d->code = (d->code << 8) | dec_byte(d);
    }
    return b;
}

static uint64_t dec_direct(Dec *d, int n) {
    uint64_t v = 0;
    for (int i = 0; i < n; i++) {
        d->range >>= 1;
        int b = d->code >= d->range;
        if (b) d->code -= d->range;
        v = (v << 1) | (uint64_t)b;
        while (d->range < TOP) {
            d->range <<= 8;
            d->code = (d->code << 8) | dec_byte(d);
        }
    }
    return v;
}

static int bitlen(uint64_t x) {
#if defined(__GNUC__) || defined(__clang__)
    return x ? 64 - __builtin_clzll(x) : 0;
#else
    int n = 0;
    while (x) {
        n++;
        x >>= 1;
    }
    return n;
#endif
}

static void put_uint(Enc *e, uint16_t *base, uint64_t x) {
    uint64_t y = x + 1;
    int nb = bitlen(y) - 1;
    for (int i = 0; i < nb; i++) enc_bit(e, base + i, 1);
    if (nb < INT_LEN - 1) enc_bit(e, base + nb, 0);
    uint16_t *tree = base + INT_LEN + 4 * nb;
    int node = 1;
    int lo = nb - 2 > 0 ? nb - 2 : 0;
    for (int k = nb - 1; k >= lo; k--) {
        int b = (int)((y >> k) & 1);
        enc_bit(e, tree + node, b);
        node = 2 * node + b;
    }
    if (nb > 2) enc_direct(e, y & ((1ull << (nb - 2)) - 1), nb - 2);
}

static uint64_t get_uint(Dec *d, uint16_t *base) {
    int nb = 0;
    while (nb < INT_LEN - 1 && dec_bit(d, base + nb)) nb++;
    uint16_t *tree = base + INT_LEN + 4 * nb;
    int node = 1;
    uint64_t y = 1;
    for (int i = 0; i < (nb < 2 ? nb : 2); i++) {
        int b = dec_bit(d, tree + node);
        node = 2 * node + b;
        y = 2 * y + (uint64_t)b;
    }
    if (nb > 2) y = (y << (nb - 2)) | dec_direct(d, nb - 2);
    return y - 1;
}

/* ------------------------------------------------------------------ cost estimates */
static int ilog16(uint32_t x) {
    int e = bitlen(x) - 1;
    return 16 * e + (int)((((uint64_t)x - (1ull << e)) << 4) >> e);
}

/* cost of a zero / one bit at each probability, filled once at import (integer-only) */
static int16_t COST[2][1 << PROB_BITS];

static void fill_costs(void) {
    for (uint32_t p = 1; p < (1u << PROB_BITS); p++) {
        COST[0][p] = (int16_t)(ilog16(1u << PROB_BITS) - ilog16(p));
        COST[1][p] = (int16_t)(ilog16(1u << PROB_BITS) - ilog16((1u << PROB_BITS) - p));
    }
}

static inline int bit_cost(uint16_t p, int b) { return COST[b][p]; }

static int64_t uint_cost(const uint16_t *base, uint64_t x) {
    uint64_t y = x + 1;
    int nb = bitlen(y) - 1;
    int64_t c = 0;
    for (int i = 0; i < nb; i++) c += bit_cost(base[i], 1);
    if (nb < INT_LEN - 1) c += bit_cost(base[nb], 0);
    const uint16_t *tree = base + INT_LEN + 4 * nb;
    int node = 1;
    int lo = nb - 2 > 0 ? nb - 2 : 0;
    for (int k = nb - 1; k >= lo; k--) {
        int b = (int)((y >> k) & 1);
        c += bit_cost(tree[node], b);
        node = 2 * node + b;
    }
    return c + 16 * (nb > 2 ? nb - 2 : 0);
}

static uint64_t zigzag(int64_t x) { return x >= 0 ? (uint64_t)(2 * x) : (uint64_t)(-2 * x - 1); }

static int64_t unzigzag(uint64_t z) { return (z & 1) ? -(int64_t)((z + 1) >> 1) : (int64_t)(z >> 1); }

#endif
