/* Adaptive connectivity coding (topology section methods 3, 4 and 5) in C.
 *
 * The same coder as vcm/codec/connectivity_adaptive.py (the readable reference: same bytes,
 * same decoded cells; docs/format-topology.md sections 4, 4.6 and 4.7): cells in file order, each corner's
 * vertex either one of a short candidate list (open edges of the mesh coded so far, the
 * previous cells' vertices) or an escape (a new vertex or a seen one as a difference or a
 * distance back), all through an LZMA-style adaptive binary range coder.
 *
 * Untrusted input: every count comes checked from the caller and is checked again here;
 * every index read from coded data (a distance back, a vertex) is range-checked before it is
 * used; loops are bounded by the corner count, and a decoder that reads past the end of its
 * data (zero bytes) stops at the corner that did so: a valid string is read exactly to its end. The GIL is released while
 * coding. Allocations: O(V) for the per-vertex rings, O(N) for the output.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "_cconnect_coder.h"

#define RING 8
#define MAX_CAND 12
#define MAX_ANCHORS 4
#define EXCL_TAIL 7
#define CELL_SCAN 8
#define MAX_VERTICES ((1 << 24) + (1 << 16)) /* the reader allows V up to N + 2^16 */
#define MAX_CORNERS (1 << 24)

enum { CLS_CLOSE, CLS_OPEN_AFTER, CLS_OPEN_BEFORE, CLS_NEAR_PREV, CLS_NEAR_FIRST, CLS_CELL1, CLS_CELL2, CLS_CELL_OPEN, N_CLASSES };
enum { F_OUT = 1, F_IN = 2 };
enum { N_ROLES = 3 };
enum { NEW_NEXT, NEW_MAX, NEW_ANCHOR, SEEN_REF, SEEN_ANCHOR, N_ESCAPES };

#define P_CAND 0
#define N_CAND (N_CLASSES * 4 * N_ROLES * 3)
#define P_ESC (P_CAND + N_CAND)
#define N_ESC (2 * N_ROLES * 4)
#define P_ANC (P_ESC + N_ESC)
#define N_ANC (2 * N_ROLES * 4)
#define P_INT (P_ANC + N_ANC)
#define N_PROBS (P_INT + N_ESCAPES * N_ROLES * INT_SIZE)
#define INT_CTX(probs, ctx) ((probs) + P_INT + (ctx) * INT_SIZE) /* an integer context's probabilities */
/* method 5: the candidate bits' probabilities in 2 * N_AGE copies (candidate live or not, cells
 * since its latest corner capped at N_AGE - 1), after method 4's table */
#define N_AGE 5
#define P_CAND5 N_PROBS
#define N_PROBS5 (P_CAND5 + 2 * N_AGE * N_CAND)

/* ------------------------------------------------------------------ model state */
/* A vertex's ring, most recent neighbour first: inserting a new neighbour shifts the others
 * back and drops the oldest, which is the spec's cyclic slots (slot n mod RING) read from the
 * latest, without a slot computation on every read. The flags of entry j are bits 8j, 8j + 1
 * of one word, so a shift inserts and the entries with one given flag pattern (an open edge)
 * are found with a few word operations instead of a loop. 44 bytes. */
typedef struct {
    uint64_t fl;
    int32_t nb[RING];
    uint32_t cnt; /* entries held, at most RING */
} Ring;

#define LOW8 0x0101010101010101ull
/* one bit (bit 8j) per entry j whose flags are exactly OUT / exactly IN / one of them */
static inline uint64_t only_out(uint64_t fl) { return fl & ~(fl >> 1) & LOW8; }
static inline uint64_t only_in(uint64_t fl) { return (fl >> 1) & ~fl & LOW8; }
static inline uint64_t one_flag(uint64_t fl) { return (fl ^ (fl >> 1)) & LOW8; }
static inline int entry_of(uint64_t m) { return __builtin_ctzll(m) >> 3; }

typedef struct {
    Ring *v; /* [V] */
} Rings;

static int rings_init(Rings *r, int64_t nv) {
    r->v = (Ring *)calloc((size_t)nv, sizeof(Ring));
    return r->v != NULL;
}

static void rings_free(Rings *r) { free(r->v); }

static void ring_add(Rings *r, int32_t a, int32_t u, uint8_t flag) {
    Ring *g = r->v + a;
    uint32_t cnt = g->cnt;
    for (uint32_t s = 0; s < cnt; s++)
        if (g->nb[s] == u) {
            g->fl |= (uint64_t)flag << (8 * s);
            return;
        }
    uint32_t keep = cnt < RING ? cnt : RING - 1;
    for (uint32_t s = keep; s > 0; s--) g->nb[s] = g->nb[s - 1];
    g->nb[0] = u;
    g->fl = (g->fl << 8) | flag; /* the oldest entry's flags leave at the top */
    g->cnt = keep + 1;
}

static inline uint8_t ring_flags(const Ring *g, int32_t u) {
    for (uint32_t s = 0; s < g->cnt; s++)
        if (g->nb[s] == u) return (uint8_t)(g->fl >> (8 * s)) & (F_OUT | F_IN);
    return 0;
}

static void register_cell(Rings *r, const int32_t *cell, int64_t k, int tetra) {
    if (tetra) {
        for (int a = 0; a < 4; a++)
            for (int b = a + 1; b < 4; b++)
                if (cell[a] != cell[b]) {
                    ring_add(r, cell[a], cell[b], F_OUT);
                    ring_add(r, cell[b], cell[a], F_IN);
                }
        return;
    }
    int64_t n_pairs = k == 2 ? 1 : k;
    for (int64_t q = 0; q < n_pairs; q++) {
        int32_t a = cell[q], b = cell[(q + 1) % k];
        if (a != b) {
            ring_add(r, a, b, F_OUT);
            ring_add(r, b, a, F_IN);
        }
    }
}

/* The candidate list of one corner, built lazily: the steps of section 4.3 run one at a time,
 * only as far as the coder reads (most corners are their first or second candidate, and only
 * an escape needs the whole list). The list, its order and its classes are those of building
 * it whole. */
enum { G_CLOSE, G_OPEN_AFTER, G_OPEN_BEFORE, G_NEAR_PREV, G_NEAR_FIRST, G_CELL1, G_CELL2, G_CELL_OPEN };

typedef struct {
    int32_t v[MAX_CAND];
    uint8_t cls[MAX_CAND];
    int n;
    uint32_t *stamp; /* [V]: == tag when the vertex is excluded or listed for this corner */
    uint32_t tag;
    /* the generator: next step, and the corner it lists for */
    int step, done;
    int64_t q, n_scan, n1;
    int last, tetra;
    const Ring *ra, *rf; /* rings of cur[q-1] and cur[0] (q >= 1) */
    const Rings *r;
    const int32_t *cell1, *cell2;
    int64_t k1, k2;
} Cand;

static inline void push(Cand *c, int32_t u, uint8_t cls) {
    if (c->n >= MAX_CAND || c->stamp[u] == c->tag) return;
    c->stamp[u] = c->tag;
    c->v[c->n] = u;
    c->cls[c->n++] = cls;
}

/* a new list: excluded are the cell's first corner and its last EXCL_TAIL earlier ones
 * (bounded work per corner even for a polygon of millions of corners) */
static void cand_begin(Cand *c, const Rings *r, const int32_t *cur, int64_t q, int64_t k, int tetra,
                       const int32_t *cell1, int64_t k1, const int32_t *cell2, int64_t k2) {
    c->n = 0;
    c->tag++;
    if (q > 0) c->stamp[cur[0]] = c->tag;
    for (int64_t t = q - EXCL_TAIL > 1 ? q - EXCL_TAIL : 1; t < q; t++) c->stamp[cur[t]] = c->tag;
    c->q = q;
    c->last = q == k - 1;
    c->tetra = tetra;
    c->r = r;
    c->ra = q ? r->v + cur[q - 1] : NULL;
    c->rf = q ? r->v + cur[0] : NULL;
    c->cell1 = cell1, c->cell2 = cell2, c->k1 = k1, c->k2 = k2;
    c->n1 = k1 < CELL_SCAN ? k1 : CELL_SCAN;
    c->n_scan = c->n1 + (k2 < CELL_SCAN ? k2 : CELL_SCAN);
    c->step = q ? G_CLOSE : G_CELL1;
    c->done = 0;
}

/* runs the next step of the list (section 4.3); c->done once there is nothing more */
static void cand_step(Cand *c) {
    const Ring *ra = c->ra, *rf = c->rf;
    int64_t q = c->q;
    switch (c->step) {
    case G_CLOSE:
        if (c->tetra) {
            if (q >= 2)
                for (uint32_t t = 0; t < ra->cnt; t++)
                    if (ring_flags(rf, ra->nb[t])) push(c, ra->nb[t], CLS_CLOSE);
            c->step = G_NEAR_PREV;
            return;
        }
        if (c->last && q >= 2)
            for (uint64_t m = only_in(ra->fl); m; m &= m - 1) {
                int32_t u = ra->nb[entry_of(m)];
                if (ring_flags(rf, u) == F_OUT) push(c, u, CLS_CLOSE);
            }
        c->step = G_OPEN_AFTER;
        return;
    case G_OPEN_AFTER:
        for (uint64_t m = only_in(ra->fl); m; m &= m - 1) push(c, ra->nb[entry_of(m)], CLS_OPEN_AFTER);
        c->step = G_OPEN_BEFORE;
        return;
    case G_OPEN_BEFORE:
        if (c->last && q >= 2)
            for (uint64_t m = only_out(rf->fl); m; m &= m - 1) push(c, rf->nb[entry_of(m)], CLS_OPEN_BEFORE);
        c->step = G_NEAR_PREV;
        return;
    case G_NEAR_PREV:
    case G_NEAR_FIRST: {
        int prev = c->step == G_NEAR_PREV;
        const Ring *g = prev ? ra : rf;
        if (prev || q >= 2)
            for (uint32_t t = 0; t < g->cnt; t++) push(c, g->nb[t], prev ? CLS_NEAR_PREV : CLS_NEAR_FIRST);
        c->step = prev ? G_NEAR_FIRST : G_CELL1;
        return;
    }
    case G_CELL1:
        for (int64_t t = 0; t < c->n1; t++) push(c, c->cell1[t], CLS_CELL1);
        c->step = G_CELL2;
        return;
    case G_CELL2:
        for (int64_t t = c->n1; t < c->n_scan; t++) push(c, c->cell2[t - c->n1], CLS_CELL2);
        c->step = G_CELL_OPEN;
        return;
    default: {
        /* the open edges (one half-edge seen) of those corners lead to the region's boundary:
         * one scanned vertex per step */
        int64_t t = c->step - G_CELL_OPEN;
        if (t >= c->n_scan || c->n >= MAX_CAND) {
            c->done = 1;
            return;
        }
        int32_t w = t < c->n1 ? c->cell1[t] : c->cell2[t - c->n1];
        const Ring *g = c->r->v + w;
        for (uint64_t m = one_flag(g->fl); m; m &= m - 1) push(c, g->nb[entry_of(m)], CLS_CELL_OPEN);
        c->step++;
        return;
    }
    }
}

/* whether the list has a candidate t, building it as far as needed */
static inline int cand_has(Cand *c, int t) {
    while (t >= c->n && !c->done) {
        if (c->n >= MAX_CAND) {
            c->done = 1;
            break;
        }
        cand_step(c);
    }
    return t < c->n;
}

/* ------------------------------------------------------------------ method 4: ranks */
/* Method 4 codes an escaped vertex as a step through a set of vertices rather than an index
 * difference: a new vertex among the unseen ones, a seen one among the live ones (a ring entry
 * with one flag: an open edge), so the vertices the decoder knows cannot be meant are not
 * counted. Each set is a bit per vertex and a Fenwick tree of the counts of its 64-bit words
 * (O(log V) per count or select, and the tree is 1/16 of a byte per vertex: it stays in cache
 * at a million vertices); with the mark byte, 1.2 bytes per vertex. */
enum { MK_SEEN = 1, MK_LIVE = 2 };

typedef struct {
    uint64_t *bits; /* [words]: bit i % 64 of word i / 64 set for a member */
    int32_t *tree;  /* Fenwick tree [words + 1] of the words' member counts */
    int64_t words, top, members; /* top: the largest power of two <= words */
} VSet;

/* The distance row of method 4 is a recency rank: the seen vertices ordered by their latest
 * corner, the live ones first, most recent first. Two sets over the corner positions (a vertex's
 * latest corner is a member of `rlive` while it is live, else of `rdead`), so a rank is a count
 * above that corner and the vertex of a rank a select: 0.19 bytes per corner, 4 per vertex.
 * Every corner moves its vertex's mark to the top, mostly from a recent corner: the tree counts
 * only the words below the latest R_WIN ("sealed"), so those moves are two bit flips. */
#define R_WIN 16

typedef struct {
    VSet s;         /* s.tree: the sealed words' counts only */
    int64_t lo;     /* the first word not sealed */
    int64_t active; /* members in words lo.. */
} RSet;

typedef struct {
    VSet unseen, live;
    RSet rlive, rdead; /* over corner positions 0..N-1 */
    int32_t *lpos;     /* [V]: latest corner, -1 before the first */
    uint8_t *mark;     /* [V] */
    int64_t nv;
} Ranks;

/* inline bit count (the generic x86-64 target has no popcnt instruction: gcc's builtin would be
 * a library call) */
static inline int64_t popcount64(uint64_t x) {
    x = x - ((x >> 1) & 0x5555555555555555ull);
    x = (x & 0x3333333333333333ull) + ((x >> 2) & 0x3333333333333333ull);
    x = (x + (x >> 4)) & 0x0F0F0F0F0F0F0F0Full;
    return (int64_t)((x * 0x0101010101010101ull) >> 56);
}

static int vset_init(VSet *t, int64_t nv, int full) {
    t->words = (nv + 63) / 64;
    t->bits = (uint64_t *)calloc((size_t)t->words, sizeof(uint64_t));
    t->tree = (int32_t *)calloc((size_t)t->words + 1, sizeof(int32_t));
    t->members = full ? nv : 0;
    t->top = 1;
    while (2 * t->top <= t->words) t->top *= 2;
    if (!t->tree || !t->bits) return 0;
    if (full) {
        memset(t->bits, 0xFF, (size_t)t->words * sizeof(uint64_t));
        if (nv % 64) t->bits[t->words - 1] = (1ull << (nv % 64)) - 1;
        for (int64_t i = 1; i <= t->words; i++) { /* the tree of the word counts, in O(words) */
            t->tree[i] += (int32_t)popcount64(t->bits[i - 1]);
            int64_t up = i + (i & -i);
            if (up <= t->words) t->tree[up] += t->tree[i];
        }
    }
    return 1;
}

static void vset_free(VSet *t) {
    free(t->tree);
    free(t->bits);
}

static int ranks_init(Ranks *k, int64_t nv, int64_t n) {
    k->mark = (uint8_t *)calloc((size_t)nv, 1);
    k->lpos = (int32_t *)malloc((size_t)nv * sizeof(int32_t));
    k->nv = nv;
    int ok = vset_init(&k->unseen, nv, 1);
    ok = vset_init(&k->live, nv, 0) && ok;
    ok = vset_init(&k->rlive.s, n, 0) && ok;
    ok = vset_init(&k->rdead.s, n, 0) && ok;
    k->rlive.lo = k->rdead.lo = k->rlive.active = k->rdead.active = 0;
    if (k->lpos) memset(k->lpos, 0xFF, (size_t)nv * sizeof(int32_t));
    return ok && k->mark && k->lpos;
}

static void ranks_free(Ranks *k) {
    vset_free(&k->unseen);
    vset_free(&k->live);
    vset_free(&k->rlive.s);
    vset_free(&k->rdead.s);
    free(k->lpos);
    free(k->mark);
}

/* vertex i joins (d = 1) or leaves (d = -1) the set */
static void vset_add(VSet *t, int64_t i, int32_t d) {
    t->bits[i >> 6] ^= 1ull << (i & 63);
    t->members += d;
    for (int64_t j = (i >> 6) + 1; j <= t->words; j += j & -j) t->tree[j] += d;
}

/* members among vertices 0..i (0 for i < 0) */
static int64_t vset_count(const VSet *t, int64_t i) {
    if (i < 0) return 0;
    int64_t w = i >> 6, s = popcount64(t->bits[w] & (~0ull >> (63 - (i & 63))));
    for (int64_t j = w; j > 0; j -= j & -j) s += t->tree[j]; /* the words before w */
    return s;
}

/* the k-th set bit (0-based k < popcount) of a word */
static int nth_bit(uint64_t x, int64_t k) {
    while (k--) x &= x - 1;
    return __builtin_ctzll(x);
}

/* the member of rank k (1-based, 1 <= k <= members) */
static int64_t vset_select(const VSet *t, int64_t k) {
    int64_t pos = 0; /* words before the one holding it */
    for (int64_t step = t->top; step; step >>= 1)
        if (pos + step <= t->words && t->tree[pos + step] < k) {
            pos += step;
            k -= t->tree[pos];
        }
    return 64 * pos + nth_bit(t->bits[pos], k - 1);
}

/* steps of at most this many vertices are counted on the bit words near the base */
#define NEAR_SPAN 512

/* members among vertices lo..hi-1 (0 <= lo <= hi <= V) by popcounts */
static int64_t bits_count(const uint64_t *w, int64_t lo, int64_t hi) {
    if (lo >= hi) return 0;
    int64_t a = lo >> 6, b = (hi - 1) >> 6;
    uint64_t first = ~0ull << (lo & 63), last = ~0ull >> (63 - ((hi - 1) & 63));
    if (a == b) return popcount64(w[a] & first & last);
    int64_t n = popcount64(w[a] & first) + popcount64(w[b] & last);
    for (int64_t j = a + 1; j < b; j++)
        if (w[j]) n += popcount64(w[j]);
    return n;
}

/* the step from b to v (v a member, v != b): s >= 0 for the (s + 1)-th member above b,
 * s < 0 for the (-s)-th below (docs/format-topology.md section 4.6) */
static int64_t rank_of(const VSet *t, int64_t b, int64_t v) {
    if (v > b) {
        if (v - b <= NEAR_SPAN) return bits_count(t->bits, b + 1, v);
        return vset_count(t, v - 1) - vset_count(t, b);
    }
    if (b - v <= NEAR_SPAN) return -bits_count(t->bits, v, b);
    return -(vset_count(t, b - 1) - vset_count(t, v - 1));
}

/* the member s steps from b, or -1 where there is none (corrupt data): first on the bit words
 * within NEAR_SPAN of b, else by the tree (the same answer) */
static int64_t rank_step(const VSet *t, int64_t b, int64_t s) {
    if (s >= (int64_t)1 << 40 || s < -((int64_t)1 << 40)) return -1;
    const uint64_t *w = t->bits;
    if (s >= 0) {
        int64_t need = s, i = b + 1; /* members to skip, from vertex i upward */
        for (int64_t j = i >> 6, scanned = 0; j < t->words && scanned < NEAR_SPAN; j++, scanned += 64) {
            uint64_t x = j == i >> 6 ? w[j] & (~0ull << (i & 63)) : w[j];
            if (!x) continue;
            int64_t c = popcount64(x);
            if (need < c) return 64 * j + nth_bit(x, need);
            need -= c;
        }
    } else if (b > 0) {
        int64_t need = -s - 1, i = b - 1; /* members to skip, from vertex i downward */
        for (int64_t j = i >> 6, scanned = 0; j >= 0 && scanned < NEAR_SPAN; j--, scanned += 64) {
            uint64_t x = j == i >> 6 ? w[j] & (~0ull >> (63 - (i & 63))) : w[j];
            if (!x) continue;
            int64_t c = popcount64(x);
            if (need < c) return 64 * j + nth_bit(x, c - 1 - need);
            need -= c;
        }
    }
    int64_t k = s >= 0 ? vset_count(t, b) + s + 1 : vset_count(t, b - 1) + s + 1;
    if (k < 1 || k > t->members) return -1;
    return vset_select(t, k);
}

/* corner position i joins (d = 1) or leaves (d = -1) the set */
static inline void rset_add(RSet *t, int64_t i, int32_t d) {
    if ((i >> 6) >= t->lo) {
        t->s.bits[i >> 6] ^= 1ull << (i & 63);
        t->s.members += d;
        t->active += d;
    } else {
        vset_add(&t->s, i, d);
    }
}

/* the latest corner is now p: seal the words more than R_WIN below it */
static inline void rset_seal(RSet *t, int64_t p) {
    while ((p >> 6) - t->lo >= R_WIN) {
        int32_t c = (int32_t)popcount64(t->s.bits[t->lo]);
        t->active -= c;
        if (c)
            for (int64_t j = t->lo + 1; j <= t->s.words; j += j & -j) t->s.tree[j] += c;
        t->lo++;
    }
}

/* members above position p */
static inline int64_t rset_above(const RSet *t, int64_t p) {
    if ((p >> 6) >= t->lo) {
        int64_t hi = 64 * (t->lo + R_WIN);
        return bits_count(t->s.bits, p + 1, hi < 64 * t->s.words ? hi : 64 * t->s.words);
    }
    return t->s.members - vset_count(&t->s, p); /* vset_count is exact below lo */
}

/* the member of rank r from the top (r = 0: the highest; r < members) */
static inline int64_t rset_from_top(const RSet *t, int64_t r) {
    if (r < t->active) {
        int64_t j = t->lo + R_WIN - 1;
        if (j >= t->s.words) j = t->s.words - 1;
        for (; j >= t->lo; j--) {
            uint64_t x = t->s.bits[j];
            if (!x) continue;
            int64_t c = popcount64(x);
            if (r < c) return 64 * j + nth_bit(x, c - 1 - r);
            r -= c;
        }
        return -1; /* cannot happen: active counts these words' members */
    }
    return vset_select(&t->s, t->s.members - r); /* the sealed words: the tree's */
}

/* corner p (the latest so far) is vertex v: it is no longer unseen, p is its latest corner */
static inline void ranks_saw(Ranks *k, int32_t v, int64_t p) {
    RSet *s = (k->mark[v] & MK_LIVE) ? &k->rlive : &k->rdead;
    if (k->lpos[v] >= 0) rset_add(s, k->lpos[v], -1);
    rset_seal(&k->rlive, p);
    rset_seal(&k->rdead, p);
    rset_add(s, p, 1);
    k->lpos[v] = (int32_t)p;
    if (k->mark[v] & MK_SEEN) return;
    k->mark[v] |= MK_SEEN;
    vset_add(&k->unseen, v, -1);
}

/* the recency rank of seen vertex v (docs/format-topology.md section 4.6) */
static inline int64_t recency_rank(const Ranks *k, int32_t v) {
    int64_t p = k->lpos[v];
    if (k->mark[v] & MK_LIVE) return rset_above(&k->rlive, p);
    return k->rlive.s.members + rset_above(&k->rdead, p);
}

/* the latest corner of the vertex of recency rank r, or -1 where there is none (corrupt data) */
static inline int64_t recency_corner(const Ranks *k, uint64_t r) {
    if (r < (uint64_t)k->rlive.s.members) return rset_from_top(&k->rlive, (int64_t)r);
    r -= (uint64_t)k->rlive.s.members;
    if (r < (uint64_t)k->rdead.s.members) return rset_from_top(&k->rdead, (int64_t)r);
    return -1;
}

/* after a cell's half-edges entered the rings: its vertices' liveness (only their rings changed) */
static void ranks_cell(Ranks *k, const Rings *r, const int32_t *cell, int64_t kc) {
    for (int64_t q = 0; q < kc; q++) {
        int32_t u = cell[q];
        int now = one_flag(r->v[u].fl) != 0, was = (k->mark[u] & MK_LIVE) != 0;
        if (now == was) continue;
        k->mark[u] ^= MK_LIVE;
        vset_add(&k->live, u, now ? 1 : -1);
        rset_add(now ? &k->rdead : &k->rlive, k->lpos[u], -1); /* its latest corner changes set */
        rset_add(now ? &k->rlive : &k->rdead, k->lpos[u], 1);
    }
}

static int anchors(int64_t *out, const int32_t *cur, int64_t q, const int32_t *cell1, int64_t k1) {
    int n = 0;
    for (int64_t t = q - 1; t >= 0 && n < MAX_ANCHORS; t--) out[n++] = cur[t];
    for (int64_t t = k1 - 1; t >= 0 && n < MAX_ANCHORS; t--) out[n++] = cell1[t];
    if (!n) out[n++] = 0;
    return n;
}

static inline int role_of(int64_t q, int64_t k) { return q == 0 ? 0 : (q == k - 1 ? 2 : 1); }
/* state: how the previous corner was coded (0 escape, 1 its first candidate, 2 a later one) */
static inline int cand_index(int cls, int t, int role, int state) {
    return P_CAND + ((cls * 4 + (t < 3 ? t : 3)) * N_ROLES + role) * 3 + state;
}

/* method 5's: also by candidate u's liveness and the cells since the last earlier cell with a
 * corner at u, both from age_of[u] = (that cell << 1) | live, set after each cell (one load per
 * candidate bit: reading the mark and the latest corner separately cost 5-15 % more decode
 * time). AGE_NONE: no earlier cell (a polygon's own earlier corner), age N_AGE - 1, not live. */
#define AGE_NONE 0xFFFFFFFEu
static inline int cand_index5(int cls, int t, int role, int state, const uint32_t *age_of, int64_t i, int32_t u) {
    uint32_t m = age_of[u];
    int64_t age = i - (int64_t)(m >> 1);
    if (age > N_AGE - 1 || age < 0) age = N_AGE - 1;
    return P_CAND5 + (2 * (int)age + (int)(m & 1)) * N_CAND + cand_index(cls, t, role, state);
}

/* after cell i: its vertices' latest cell and liveness (the liveness ranks_cell just set) */
static inline void age_cell(uint32_t *age_of, const Ranks *k, const int32_t *cell, int64_t kc, int64_t i) {
    for (int64_t q = 0; q < kc; q++)
        age_of[cell[q]] = ((uint32_t)i << 1) | ((k->mark[cell[q]] & MK_LIVE) ? 1u : 0u);
}

/* the cells: fixed size k (start == NULL) or start[0..n_cells] */
static inline int64_t cell_start(const int64_t *start, int64_t k, int64_t i) { return start ? start[i] : i * k; }

/* cell i's start and size, and the two previous cells (NULL, 0 where there are none) */
static void locate(const int32_t *flat, const int64_t *start, int64_t k, int64_t i, int64_t *base, int64_t *kc,
                   const int32_t **cell1, int64_t *k1, const int32_t **cell2, int64_t *k2) {
    *base = cell_start(start, k, i);
    *kc = cell_start(start, k, i + 1) - *base;
    *cell1 = *cell2 = NULL;
    *k1 = *k2 = 0;
    if (i >= 1) {
        int64_t b1 = cell_start(start, k, i - 1);
        *cell1 = flat + b1;
        *k1 = *base - b1;
    }
    if (i >= 2) {
        int64_t b2 = cell_start(start, k, i - 2);
        *cell2 = flat + b2;
        *k2 = cell_start(start, k, i - 1) - b2;
    }
}

/* ------------------------------------------------------------------ encoder */
typedef struct {
    int sel_idx[MAX_ANCHORS + 2];
    int sel_bit[MAX_ANCHORS + 2];
    int n_sel;
    int esc;
    uint64_t x;
} Option;

static void anchor_sel(Option *o, int n, int t, int base) {
    int m = t + 1 < n - 1 ? t + 1 : n - 1;
    for (int s = 0; s < m; s++) {
        o->sel_idx[o->n_sel] = base + s;
        o->sel_bit[o->n_sel++] = s == t;
    }
}

/* 0 ok, -1 out of memory, -2 invalid input */
static int encode_cells(const int32_t *flat, int64_t n, const int64_t *start, int64_t n_cells, int64_t k,
                        int64_t nv, int tetra, int method, Enc *e) {
    int rank = method >= 4, by_age = method == 5, n_probs = by_age ? N_PROBS5 : N_PROBS;
    uint16_t *probs = (uint16_t *)malloc((size_t)n_probs * sizeof(uint16_t));
    int32_t *last_seen = (int32_t *)malloc((size_t)nv * sizeof(int32_t));
    uint32_t *age_of = by_age ? (uint32_t *)malloc((size_t)nv * sizeof(uint32_t)) : NULL;
    Cand c = {.stamp = (uint32_t *)calloc((size_t)nv, sizeof(uint32_t)), .tag = 0};
    Rings r;
    Ranks rk = {0};
    int ok = rings_init(&r, nv) && (!rank || ranks_init(&rk, nv, n));
    int rc = 0;
    if (!probs || !last_seen || !ok || !c.stamp || (by_age && !age_of)) {
        rc = -1;
        goto done;
    }
    for (int i = 0; i < n_probs; i++) probs[i] = PROB_INIT;
    memset(last_seen, 0xFF, (size_t)nv * sizeof(int32_t));
    for (int64_t u = 0; age_of && u < nv; u++) age_of[u] = AGE_NONE;
    for (int64_t p = 0; p < n; p++)
        if (flat[p] < 0 || flat[p] >= nv) {
            rc = -2;
            goto done;
        }
    int64_t max_seen = -1, prev_new = -1;
    int state = 0;
    Option opts[2 + MAX_ANCHORS];
    int64_t anc[MAX_ANCHORS];
    for (int64_t i = 0; i < n_cells; i++) {
        int64_t base, kc, k1, k2;
        const int32_t *cell1, *cell2;
        locate(flat, start, k, i, &base, &kc, &cell1, &k1, &cell2, &k2);
        const int32_t *cell = flat + base;
        for (int64_t q = 0; q < kc; q++) {
            int64_t pos = base + q;
            int32_t v = cell[q];
            int role = role_of(q, kc);
            cand_begin(&c, &r, cell, q, kc, tetra, cell1, k1, cell2, k2);
            int hit = -1;
            for (int t = 0; cand_has(&c, t); t++) {
                int is_it = c.v[t] == v;
                int ci = by_age ? cand_index5(c.cls[t], t, role, state, age_of, i, c.v[t])
                                : cand_index(c.cls[t], t, role, state);
                enc_bit(e, probs + ci, is_it);
                if (is_it) {
                    hit = t;
                    break;
                }
            }
            state = hit < 0 ? 0 : (hit == 0 ? 1 : 2);
            if (hit < 0) {
                int esc = P_ESC + (role * 2 + (c.n ? 1 : 0)) * 4;
                int na = anchors(anc, cell, q, cell1, k1);
                int n_opt = 0;
                if (last_seen[v] < 0) {
                    int ab = P_ANC + role * 8;
                    Option *o = &opts[n_opt++];
                    o->esc = NEW_NEXT, o->n_sel = 1;
                    o->x = zigzag(rank ? rank_of(&rk.unseen, prev_new, v) : v - prev_new - 1);
                    o->sel_idx[0] = esc + 1, o->sel_bit[0] = 0;
                    o = &opts[n_opt++];
                    o->esc = NEW_MAX, o->n_sel = 2;
                    o->x = zigzag(rank ? rank_of(&rk.unseen, max_seen, v) : v - max_seen - 1);
                    o->sel_idx[0] = esc + 1, o->sel_bit[0] = 1, o->sel_idx[1] = esc + 2, o->sel_bit[1] = 0;
                    for (int t = 0; t < na; t++) {
                        if (rank && anc[t] == v) continue; /* the pseudo-anchor 0 of the first corner */
                        o = &opts[n_opt++];
                        o->esc = NEW_ANCHOR, o->n_sel = 2;
                        o->x = zigzag(rank ? rank_of(&rk.unseen, anc[t], v) : v - anc[t]);
                        o->sel_idx[0] = esc + 1, o->sel_bit[0] = 1, o->sel_idx[1] = esc + 2, o->sel_bit[1] = 1;
                        anchor_sel(o, na, t, ab);
                    }
                    enc_bit(e, probs + esc, 0);
                    prev_new = v;
                } else {
                    int ab = P_ANC + role * 8 + 4;
                    Option *o = &opts[n_opt++];
                    o->esc = SEEN_REF, o->n_sel = 1;
                    o->x = (uint64_t)(rank ? recency_rank(&rk, v) : pos - last_seen[v] - 1);
                    o->sel_idx[0] = esc + 3, o->sel_bit[0] = 0;
                    for (int t = 0; t < na; t++) {
                        if (rank && (!(rk.mark[v] & MK_LIVE) || anc[t] == v)) continue; /* not in the live set */
                        o = &opts[n_opt++];
                        o->esc = SEEN_ANCHOR, o->n_sel = 1;
                        o->x = zigzag(rank ? rank_of(&rk.live, anc[t], v) : v - anc[t]);
                        o->sel_idx[0] = esc + 3, o->sel_bit[0] = 1;
                        anchor_sel(o, na, t, ab);
                    }
                    enc_bit(e, probs + esc, 1);
                }
                int best = 0;
                int64_t best_cost = 0;
                for (int t = 0; t < n_opt; t++) {
                    int64_t cost = uint_cost(INT_CTX(probs, opts[t].esc * N_ROLES + role), opts[t].x);
                    for (int s = 0; s < opts[t].n_sel; s++) cost += bit_cost(probs[opts[t].sel_idx[s]], opts[t].sel_bit[s]);
                    if (t == 0 || cost < best_cost) best = t, best_cost = cost;
                }
                Option *o = &opts[best];
                for (int s = 0; s < o->n_sel; s++) enc_bit(e, probs + o->sel_idx[s], o->sel_bit[s]);
                put_uint(e, INT_CTX(probs, o->esc * N_ROLES + role), o->x);
            }
            last_seen[v] = (int32_t)pos;
            if (v > max_seen) max_seen = v;
            if (rank) ranks_saw(&rk, v, pos);
        }
        register_cell(&r, cell, kc, tetra);
        if (rank) ranks_cell(&rk, &r, cell, kc);
        if (age_of) age_cell(age_of, &rk, cell, kc, i);
    }
    for (int t = 0; t < 5; t++) shift_low(e);
    if (e->oom) rc = -1;
done:
    free(probs);
    free(last_seen);
    free(age_of);
    free(c.stamp);
    rings_free(&r);
    ranks_free(&rk);
    return rc;
}

/* ------------------------------------------------------------------ decoder */
static int read_anchor(Dec *d, uint16_t *probs, const int64_t *anc, int na, int base, int64_t *out) {
    for (int t = 0; t < na - 1; t++)
        if (dec_bit(d, probs + base + t)) {
            *out = anc[t];
            return 0;
        }
    *out = anc[na - 1];
    return 0;
}

/* 0 ok, -1 out of memory, -2 corrupt (message in *err) */
static int decode_cells(const uint8_t *data, size_t len, int32_t *flat, const int64_t *start, int64_t n_cells,
                        int64_t k, int64_t nv, int tetra, int method, const char **err) {
    int rank = method >= 4, by_age = method == 5, n_probs = by_age ? N_PROBS5 : N_PROBS;
    uint16_t *probs = (uint16_t *)malloc((size_t)n_probs * sizeof(uint16_t));
    uint32_t *age_of = by_age ? (uint32_t *)malloc((size_t)nv * sizeof(uint32_t)) : NULL;
    Cand c = {.stamp = (uint32_t *)calloc((size_t)nv, sizeof(uint32_t)), .tag = 0};
    Rings r;
    Ranks rk = {0};
    int ok = rings_init(&r, nv) && (!rank || ranks_init(&rk, nv, cell_start(start, k, n_cells)));
    int rc = 0;
    if (!probs || !ok || !c.stamp || (by_age && !age_of)) {
        rc = -1;
        goto done;
    }
    for (int i = 0; i < n_probs; i++) probs[i] = PROB_INIT;
    for (int64_t u = 0; age_of && u < nv; u++) age_of[u] = AGE_NONE;
    Dec d;
    dec_init(&d, data, len);
    int64_t max_seen = -1, prev_new = -1;
    int state = 0;
    int64_t anc[MAX_ANCHORS];
    for (int64_t i = 0; i < n_cells; i++) {
        int64_t base, kc, k1, k2;
        const int32_t *cell1, *cell2;
        locate(flat, start, k, i, &base, &kc, &cell1, &k1, &cell2, &k2);
        int32_t *cell = flat + base;
        for (int64_t q = 0; q < kc; q++) {
            int64_t pos = base + q;
            int role = role_of(q, kc);
            cand_begin(&c, &r, cell, q, kc, tetra, cell1, k1, cell2, k2);
            int64_t v = -1;
            int hit = -1;
            for (int t = 0; cand_has(&c, t); t++)
                if (dec_bit(&d, probs + (by_age ? cand_index5(c.cls[t], t, role, state, age_of, i, c.v[t])
                                                : cand_index(c.cls[t], t, role, state)))) {
                    v = c.v[t];
                    hit = t;
                    break;
                }
            state = hit < 0 ? 0 : (hit == 0 ? 1 : 2);
            if (v < 0) {
                int esc = P_ESC + (role * 2 + (c.n ? 1 : 0)) * 4;
                int na = anchors(anc, cell, q, cell1, k1);
                int64_t a;
                if (!dec_bit(&d, probs + esc)) {
                    int64_t b, off = 1;
                    int e;
                    if (!dec_bit(&d, probs + esc + 1)) {
                        b = prev_new, e = NEW_NEXT;
                    } else if (!dec_bit(&d, probs + esc + 2)) {
                        b = max_seen, e = NEW_MAX;
                    } else {
                        read_anchor(&d, probs, anc, na, P_ANC + role * 8, &b);
                        e = NEW_ANCHOR, off = 0;
                    }
                    int64_t z = unzigzag(get_uint(&d, INT_CTX(probs, e * N_ROLES + role)));
                    v = rank ? rank_step(&rk.unseen, b, z) : b + off + z;
                    prev_new = v;
                } else if (!dec_bit(&d, probs + esc + 3)) {
                    uint64_t dist = get_uint(&d, INT_CTX(probs, SEEN_REF * N_ROLES + role));
                    if (rank) {
                        int64_t at = recency_corner(&rk, dist);
                        if (at < 0) {
                            *err = "adaptive connectivity ranks past its seen vertices";
                            rc = -2;
                            goto done;
                        }
                        v = flat[at];
                    } else if (dist >= (uint64_t)pos) {
                        *err = "adaptive connectivity refers before the first corner";
                        rc = -2;
                        goto done;
                    } else {
                        v = flat[pos - (int64_t)dist - 1];
                    }
                } else {
                    read_anchor(&d, probs, anc, na, P_ANC + role * 8 + 4, &a);
                    int64_t z = unzigzag(get_uint(&d, INT_CTX(probs, SEEN_ANCHOR * N_ROLES + role)));
                    v = rank ? rank_step(&rk.live, a, z) : a + z;
                }
                if (v < 0 || v >= nv) {
                    *err = "adaptive connectivity has an out-of-range vertex";
                    rc = -2;
                    goto done;
                }
            }
            cell[q] = (int32_t)v;
            if (v > max_seen) max_seen = v;
            if (rank) ranks_saw(&rk, (int32_t)v, pos);
            /* a valid string is read exactly to its end (section 4.1): a read past it is a
             * truncated section, refused now rather than after decoding zeros to the last corner */
            if (d.pos > d.len) {
                *err = "adaptive connectivity data is truncated";
                rc = -2;
                goto done;
            }
        }
        register_cell(&r, cell, kc, tetra);
        if (rank) ranks_cell(&rk, &r, cell, kc);
        if (age_of) age_cell(age_of, &rk, cell, kc, i);
    }
    if (d.pos != d.len) {
        *err = "adaptive connectivity data has the wrong length";
        rc = -2;
    }
done:
    free(probs);
    free(age_of);
    free(c.stamp);
    rings_free(&r);
    ranks_free(&rk);
    return rc;
}

/* ------------------------------------------------------------------ Python glue */
/* checks the layout: fixed k (start None) or start[0..n_cells] increasing from 0 to n */
static int check_layout(Py_buffer *flat_or_null, int64_t n, int64_t k, Py_buffer *st, int64_t *n_cells,
                        int64_t nv, int tetra) {
    (void)flat_or_null;
    if (n <= 0 || n > MAX_CORNERS || nv <= 0 || nv > MAX_VERTICES) {
        PyErr_SetString(PyExc_ValueError, "corner or vertex count out of range");
        return 0;
    }
    if (tetra && k != 4) {
        PyErr_SetString(PyExc_ValueError, "tetrahedra need 4 corners");
        return 0;
    }
    if (!st) {
        if (k < 2 || n % k) {
            PyErr_SetString(PyExc_ValueError, "corner count is not a multiple of the cell size");
            return 0;
        }
        *n_cells = n / k;
        return 1;
    }
    if (st->itemsize != 8 || st->len % 8 || st->len < 16) {
        PyErr_SetString(PyExc_ValueError, "cell starts must be int64, at least two");
        return 0;
    }
    const int64_t *s = (const int64_t *)st->buf;
    int64_t m = st->len / 8 - 1;
    if (s[0] != 0 || s[m] != n) {
        PyErr_SetString(PyExc_ValueError, "cell starts do not span the corners");
        return 0;
    }
    for (int64_t i = 0; i < m; i++)
        if (s[i + 1] - s[i] < 1) {
            PyErr_SetString(PyExc_ValueError, "cell starts are not increasing");
            return 0;
        }
    *n_cells = m;
    return 1;
}

static PyObject *py_encode(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer flat, st;
    PyObject *start_obj;
    long long nv, k;
    int tetra, method = 3;
    if (!PyArg_ParseTuple(args, "y*LLOp|i", &flat, &nv, &k, &start_obj, &tetra, &method)) return NULL;
    int has_start = start_obj != Py_None;
    if (has_start && PyObject_GetBuffer(start_obj, &st, PyBUF_CONTIG_RO) < 0) {
        PyBuffer_Release(&flat);
        return NULL;
    }
    PyObject *res = NULL;
    int64_t n_cells = 0;
    if (flat.itemsize != 4 || flat.len % 4) {
        PyErr_SetString(PyExc_ValueError, "corners must be int32");
        goto out;
    }
    if (!check_layout(&flat, flat.len / 4, k, has_start ? &st : NULL, &n_cells, nv, tetra)) goto out;
    if (method < 3 || method > 5) {
        PyErr_SetString(PyExc_ValueError, "unknown adaptive method");
        goto out;
    }
    Enc e = {0, 0xFFFFFFFFu, 0, 1, NULL, 0, 0, 0};
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = encode_cells((const int32_t *)flat.buf, flat.len / 4, has_start ? (const int64_t *)st.buf : NULL, n_cells,
                      k, nv, tetra, method, &e);
    Py_END_ALLOW_THREADS
    if (rc == -1)
        PyErr_NoMemory();
    else if (rc == -2)
        PyErr_SetString(PyExc_ValueError, "vertex index out of range");
    else
        res = PyBytes_FromStringAndSize((const char *)e.out, (Py_ssize_t)e.n);
    free(e.out);
out:
    if (has_start) PyBuffer_Release(&st);
    PyBuffer_Release(&flat);
    return res;
}

static PyObject *py_decode(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer data, out, st;
    PyObject *start_obj;
    long long nv, k;
    int tetra, method = 3;
    if (!PyArg_ParseTuple(args, "y*w*LLOp|i", &data, &out, &nv, &k, &start_obj, &tetra, &method)) return NULL;
    int has_start = start_obj != Py_None;
    if (has_start && PyObject_GetBuffer(start_obj, &st, PyBUF_CONTIG_RO) < 0) {
        PyBuffer_Release(&data);
        PyBuffer_Release(&out);
        return NULL;
    }
    PyObject *res = NULL;
    int64_t n_cells = 0;
    if (out.itemsize != 4 || out.len % 4) {
        PyErr_SetString(PyExc_ValueError, "output must be int32");
        goto done;
    }
    if (!check_layout(NULL, out.len / 4, k, has_start ? &st : NULL, &n_cells, nv, tetra)) goto done;
    if (method < 3 || method > 5) {
        PyErr_SetString(PyExc_ValueError, "unknown adaptive method");
        goto done;
    }
    const char *err = NULL;
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = decode_cells((const uint8_t *)data.buf, (size_t)data.len, (int32_t *)out.buf,
                      has_start ? (const int64_t *)st.buf : NULL, n_cells, k, nv, tetra, method, &err);
    Py_END_ALLOW_THREADS
    if (rc == -1)
        PyErr_NoMemory();
    else if (rc == -2)
        PyErr_SetString(PyExc_ValueError, err);
    else {
        Py_INCREF(Py_None);
        res = Py_None;
    }
done:
    if (has_start) PyBuffer_Release(&st);
    PyBuffer_Release(&data);
    PyBuffer_Release(&out);
    return res;
}

static PyMethodDef methods[] = {
    {"encode", py_encode, METH_VARARGS,
     "encode(corners_int32, n_vertices, k, starts_int64_or_None, tetra, method=3) -> bytes (method 3, 4 or 5)"},
    {"decode", py_decode, METH_VARARGS,
     "decode(data, out_int32, n_vertices, k, starts_int64_or_None, tetra, method=3): fills out; ValueError if "
     "corrupt"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_cconnect",
                                    "Adaptive connectivity coding (topology methods 3, 4 and 5), compiled.", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__cconnect(void) {
    fill_costs();
    return PyModule_Create(&module);
}
