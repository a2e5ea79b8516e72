/* Traversal construction for the vcm kernel (docs/format.md 3.3.2): greedy colouring, breadth-first
 * distances and components, parallelogram rules. Included by _ckernel.c only (after Python.h and
 * rangecoder.h); every function checks its tables before reading them and releases the GIL. */
#ifndef VCM_TRAVERSAL_H
#define VCM_TRAVERSAL_H

/* Check a CSR adjacency (ptr int32 [V+1] from 0 to len(idx), idx in [0, V)). */
static int csr_ok(const int32_t *ptr, Py_ssize_t V, const int32_t *idx, Py_ssize_t nnz) {
    if (ptr[0] != 0 || ptr[V] != nnz) return 0;
    for (Py_ssize_t v = 0; v < V; v++)
        if (ptr[v] > ptr[v + 1]) return 0;
    for (Py_ssize_t j = 0; j < nnz; j++)
        if (idx[j] < 0 || idx[j] >= V) return 0;
    return 1;
}

/* greedy_colours(adj_ptr: int32 [V+1], adj_idx: int32, level: int32 [V], out: writable int32 [V]):
 * the smallest colour not used by an already-coloured neighbour of the same level, in vertex
 * order (the traversal's groups inside a breadth-first level). */
static PyObject *py_greedy_colours(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer pb, ib, lb, ob;
    if (!PyArg_ParseTuple(args, "y*y*y*w*", &pb, &ib, &lb, &ob)) return NULL;
    Py_ssize_t V = lb.len / 4, nnz = ib.len / 4;
    int ok = pb.len == 4 * (V + 1) && ob.len == 4 * V && lb.len % 4 == 0 && ib.len % 4 == 0;
    const int32_t *ptr = (const int32_t *)pb.buf, *idx = (const int32_t *)ib.buf, *lev = (const int32_t *)lb.buf;
    int32_t *col = (int32_t *)ob.buf;
    Py_BEGIN_ALLOW_THREADS
    ok = ok && csr_ok(ptr, V, idx, nnz);
    uint32_t *mark = ok ? (uint32_t *)calloc((size_t)V + 2, sizeof(uint32_t)) : NULL;
    if (ok && !mark) ok = 0;
    for (Py_ssize_t v = 0; ok && v < V; v++) col[v] = -1;
    for (Py_ssize_t v = 0; ok && v < V; v++) {
        int32_t deg = ptr[v + 1] - ptr[v];
        uint32_t stamp = (uint32_t)v + 1;
        for (int32_t j = ptr[v]; j < ptr[v + 1]; j++) {
            int32_t u = idx[j];
            if (lev[u] == lev[v] && col[u] >= 0 && col[u] <= deg) mark[col[u]] = stamp;
        }
        int32_t c = 0;
        while (mark[c] == stamp) c++;
        col[v] = c;
    }
    free(mark);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&pb), PyBuffer_Release(&ib), PyBuffer_Release(&lb), PyBuffer_Release(&ob);
    if (!ok) {
        PyErr_SetString(PyExc_ValueError, "adjacency tables are invalid");
        return NULL;
    }
    Py_RETURN_NONE;
}

/* parallelogram_rules(tri: int32 [F*3], key: int64 [V]) -> bytes of int32 (v, a, b, o) rows:
 * for every pair of triangle corners (v; a, b), (o; a, b) on the same undirected edge {a, b}
 * with o != v and key[a], key[b], key[o] < key[v] (docs/format.md 3.3.2; the order of the rows
 * is not part of the format: predictions sum over them). */
static PyObject *py_parallelogram_rules(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer tb, kb;
    if (!PyArg_ParseTuple(args, "y*y*", &tb, &kb)) return NULL;
    Py_ssize_t F = tb.len / 12, V = kb.len / 8;
    const int32_t *tri = (const int32_t *)tb.buf;
    const i64 *key = (const i64 *)kb.buf;
    int ok = tb.len % 12 == 0 && kb.len % 8 == 0 && V < INT32_MAX && 3 * F < INT32_MAX;
    int32_t *start = NULL, *item = NULL, *out = NULL;
    size_t n_out = 0, cap = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t j = 0; ok && j < 3 * F; j++)
        if (tri[j] < 0 || tri[j] >= V) ok = 0;
    /* corners bucketed by the lower end of their opposite edge (counting sort) */
    if (ok) {
        start = (int32_t *)calloc((size_t)V + 2, sizeof(int32_t));
        item = (int32_t *)malloc(sizeof(int32_t) * (size_t)(3 * F + 1));
        ok = start && item;
    }
    for (Py_ssize_t c = 0; ok && c < 3 * F; c++) {
        int32_t a = tri[(c / 3) * 3 + (c + 1) % 3], b = tri[(c / 3) * 3 + (c + 2) % 3];
        start[(a < b ? a : b) + 1]++;
    }
    for (Py_ssize_t v = 0; ok && v < V; v++) start[v + 1] += start[v];
    int32_t *fill = ok ? (int32_t *)malloc(sizeof(int32_t) * ((size_t)V + 1)) : NULL;
    if (ok && !fill) ok = 0;
    if (ok) memcpy(fill, start, sizeof(int32_t) * (size_t)V);
    for (Py_ssize_t c = 0; ok && c < 3 * F; c++) {
        int32_t a = tri[(c / 3) * 3 + (c + 1) % 3], b = tri[(c / 3) * 3 + (c + 2) % 3];
        item[fill[a < b ? a : b]++] = (int32_t)c;
    }
    free(fill);
    for (Py_ssize_t lo = 0; ok && lo < V; lo++) {
        for (int32_t i = start[lo]; ok && i < start[lo + 1]; i++) {
            int32_t ci = item[i];
            int32_t a = tri[(ci / 3) * 3 + (ci + 1) % 3], b = tri[(ci / 3) * 3 + (ci + 2) % 3];
            int32_t v = tri[ci], hi = a < b ? b : a;
            if (key[a] >= key[v] || key[b] >= key[v]) continue;
            for (int32_t j = start[lo]; j < start[lo + 1]; j++) {
                int32_t cj = item[j];
                if (j == i) continue;
                int32_t a2 = tri[(cj / 3) * 3 + (cj + 1) % 3], b2 = tri[(cj / 3) * 3 + (cj + 2) % 3];
                int32_t o = tri[cj];
                if ((a2 < b2 ? b2 : a2) != hi || o == v || key[o] >= key[v]) continue;
                if (n_out + 4 > cap) {
                    size_t nc = cap ? 2 * cap : 1 << 16;
                    int32_t *nb = (int32_t *)realloc(out, nc * sizeof(int32_t));
                    if (!nb) {
                        ok = 0;
                        break;
                    }
                    out = nb, cap = nc;
                }
                out[n_out++] = v, out[n_out++] = a, out[n_out++] = b, out[n_out++] = o;
            }
        }
    }
    free(start), free(item);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&tb), PyBuffer_Release(&kb);
    PyObject *res = ok ? PyBytes_FromStringAndSize((const char *)out, (Py_ssize_t)(n_out * sizeof(int32_t))) : NULL;
    free(out);
    if (!ok) PyErr_SetString(PyExc_ValueError, "triangles are invalid (or out of memory)");
    return res;
}

/* bfs(ptr, idx, sources: int32, out: writable int32 [V]): hop distance to the nearest source
 * (-1 where none is reachable); components(ptr, idx, out): component labels 0, 1, ... numbered
 * in the order of each component's smallest vertex. */
static PyObject *graph_call(PyObject *args, int labels) {
    Py_buffer pb, ib, sb = {0}, ob;
    int ok;
    if (labels) ok = PyArg_ParseTuple(args, "y*y*w*", &pb, &ib, &ob);
    else ok = PyArg_ParseTuple(args, "y*y*y*w*", &pb, &ib, &sb, &ob);
    if (!ok) return NULL;
    Py_ssize_t V = ob.len / 4, nnz = ib.len / 4, ns = labels ? 0 : sb.len / 4;
    ok = pb.len == 4 * (V + 1) && ob.len % 4 == 0 && ib.len % 4 == 0 && (labels || sb.len % 4 == 0);
    const int32_t *ptr = (const int32_t *)pb.buf, *idx = (const int32_t *)ib.buf;
    const int32_t *src = labels ? NULL : (const int32_t *)sb.buf;
    int32_t *out = (int32_t *)ob.buf;
    Py_BEGIN_ALLOW_THREADS
    ok = ok && csr_ok(ptr, V, idx, nnz);
    for (Py_ssize_t k = 0; ok && k < ns; k++)
        if (src[k] < 0 || src[k] >= V) ok = 0;
    int32_t *queue = ok ? (int32_t *)malloc(sizeof(int32_t) * ((size_t)V + 1)) : NULL;
    if (ok && !queue) ok = 0;
    if (ok) {
        for (Py_ssize_t v = 0; v < V; v++) out[v] = -1;
        Py_ssize_t head = 0, tail = 0;
        int32_t label = 0;
        for (Py_ssize_t k = 0; !labels && k < ns; k++)
            if (out[src[k]] < 0) out[src[k]] = 0, queue[tail++] = src[k];
        for (Py_ssize_t start = 0; start <= (labels ? V - 1 : 0) && V > 0; start++) {
            if (labels) {
                if (out[start] >= 0) continue;
                out[start] = label, queue[tail++] = (int32_t)start;
            }
            while (head < tail) {
                int32_t v = queue[head++];
                for (int32_t j = ptr[v]; j < ptr[v + 1]; j++) {
                    int32_t u = idx[j];
                    if (out[u] < 0) out[u] = labels ? label : out[v] + 1, queue[tail++] = u;
                }
            }
            label++;
        }
    }
    free(queue);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&pb), PyBuffer_Release(&ib), PyBuffer_Release(&ob);
    if (!labels) PyBuffer_Release(&sb);
    if (!ok) {
        PyErr_SetString(PyExc_ValueError, "graph tables are invalid (or out of memory)");
        return NULL;
    }
    Py_RETURN_NONE;
}

static PyObject *py_bfs(PyObject *self, PyObject *args) {
    (void)self;
    return graph_call(args, 0);
}

static PyObject *py_components(PyObject *self, PyObject *args) {
    (void)self;
    return graph_call(args, 1);
}

#endif
