/* Parallelogram rules merged per vertex: the sum over a vertex's q rules of f[a] + f[b] - f[o]
 * is a sum over distinct vertices u of coef_u * f[u]. On tetrahedral meshes (~96 rules, 288
 * terms per vertex, sharing ~30 distinct vertices) this is several times fewer loads; the
 * integer result is the same, so the bits are too (no format change). Only vertices with
 * MERGE_MIN_RULES rules or more are merged: triangle meshes (~2-6 rules) gain little and would
 * pay O(V) memory. (warp-softbody-twist: 96 rules per vertex on average, up to 396, on 11
 * distinct vertices.) Built from the checked tables, once per tables where the caller holds
 * merged_rules()'s capsule (KernelTables.ctuple), else per call; included by _ckernel.c. */
#ifndef VCM_MERGEDRULES_H
#define VCM_MERGEDRULES_H

#define MERGE_MIN_RULES 8

typedef struct {
    int32_t *ptr; /* [V + 1]: entries of order position i at ptr[i] .. ptr[i + 1] (none: not merged) */
    int32_t *idx; /* vertices */
    int32_t *coef; /* their coefficients (sum of |coef| <= 3 q) */
} Merged;

static void merged_free(Merged *g) {
    free(g->ptr), free(g->idx), free(g->coef);
    g->ptr = g->idx = g->coef = NULL;
}

/* Build the merged rules of t; -1 when out of memory (g then holds nothing). */
static int merged_build(const Tables *t, Merged *g) {
    Py_ssize_t V = t->V, total = 0;
    for (Py_ssize_t i = 0; i < V; i++) {
        i64 q = t->pptr[i + 1] - t->pptr[i];
        if (q >= MERGE_MIN_RULES) total += 3 * q;
    }
    g->ptr = (int32_t *)malloc(sizeof(int32_t) * ((size_t)V + 1));
    g->idx = (int32_t *)malloc(sizeof(int32_t) * ((size_t)total + 1));
    g->coef = (int32_t *)malloc(sizeof(int32_t) * ((size_t)total + 1));
    int32_t *slot = (int32_t *)malloc(sizeof(int32_t) * ((size_t)V + 1));
    if (!g->ptr || !g->idx || !g->coef || !slot || total > INT32_MAX) {
        free(slot), merged_free(g);
        return -1;
    }
    for (Py_ssize_t v = 0; v < V; v++) slot[v] = -1;
    int32_t k = 0;
    for (Py_ssize_t i = 0; i < V; i++) {
        g->ptr[i] = k;
        i64 q = t->pptr[i + 1] - t->pptr[i];
        if (q < MERGE_MIN_RULES) continue;
        int32_t start = k;
        const int32_t *abo = t->pidx + 3 * (Py_ssize_t)t->pptr[i];
        for (i64 j = 0; j < 3 * q; j++) {
            int32_t u = abo[j];
            int32_t c = j % 3 == 2 ? -1 : 1;
            int32_t at = slot[u]; /* an entry of this vertex; a stale one (compacted away) fails the checks */
            if (at >= start && at < k && g->idx[at] == u) {
                g->coef[at] += c;
            } else {
                slot[u] = k, g->idx[k] = u, g->coef[k] = c, k++;
            }
        }
        int32_t w = start; /* drop the vertices whose terms cancel */
        for (int32_t j = start; j < k; j++)
            if (g->coef[j]) g->idx[w] = g->idx[j], g->coef[w] = g->coef[j], w++;
        k = w;
    }
    g->ptr[V] = k;
    free(slot);
    return 0;
}
#endif
