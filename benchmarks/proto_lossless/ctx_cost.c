/* Ideal code length (bits) of a residual field under the kernel's binarisation and adaptive bit
 * models (vcm/codec/kernels/reference.py: LZMA-style 12-bit probabilities, shift 5), with the
 * magnitude bucket of the class and zero-flag models taken from (mode):
 *   0  the decoded neighbours' |r| in the same frame (today's kernel, to validate against its bytes)
 *   1  the vertex's own |r| at the previous frame
 *   2  the mean of the two: sum_nb + c * own over 2c
 * A study tool (docs/bench/lossless-study.md): it sums -log2 p, it writes no bits.
 * Build: cc -O2 -shared -fPIC -o ctx_cost.so ctx_cost.c -lm */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#define N_BUCKETS 48
#define N_PREV 4
#define N_CLASS 49
#define ABS_SAT (1LL << 20)

static int bucket(int64_t sum_abs, int64_t c) {
    if (c == 0) return N_BUCKETS - 1;
    int64_t t = (4 * sum_abs) / c;
    if (t == 0) return 0;
    int L = 63 - __builtin_clzll((uint64_t)t);
    int second = L > 0 ? (int)((t >> (L - 1)) & 1) : 0;
    int b = 1 + 2 * L + second;
    return b < N_BUCKETS - 2 ? b : N_BUCKETS - 2;
}

static double cost_bit(uint16_t *p, int bit) {
    double c = -log2((bit ? (4096 - *p) : *p) / 4096.0);
    if (bit == 0) *p += (4096 - *p) >> 5; else *p -= *p >> 5;
    return c;
}

/* r: [n][V][3] residuals by vertex id; order/mptr/midx: the traversal; out: bits per axis. */
int ctx_cost(const int64_t *r, int n, int V, const int32_t *order, const int32_t *mptr,
             const int32_t *midx, int mode, double *out) {
    uint16_t *zero = malloc(sizeof(uint16_t) * 3 * N_BUCKETS * N_PREV);
    uint16_t sign[9];
    uint16_t *cls = malloc(sizeof(uint16_t) * 3 * N_BUCKETS * (N_CLASS - 1));
    uint16_t mant[3 * N_CLASS];
    int64_t *absr = calloc((size_t)V * 3, sizeof(int64_t));
    int64_t *own = calloc((size_t)V * 3, sizeof(int64_t));
    int *prev = malloc(sizeof(int) * V * 3);
    if (!zero || !cls || !absr || !own || !prev) return -1;
    for (int i = 0; i < 3 * N_BUCKETS * N_PREV; i++) zero[i] = 2048;
    for (int i = 0; i < 9; i++) sign[i] = 2048;
    for (int i = 0; i < 3 * N_BUCKETS * (N_CLASS - 1); i++) cls[i] = 2048;
    for (int i = 0; i < 3 * N_CLASS; i++) mant[i] = 2048;
    for (int i = 0; i < V * 3; i++) prev[i] = 12;
    out[0] = out[1] = out[2] = 0;
    for (int t = 0; t < n; t++) {
        for (int i = 0; i < V; i++) {
            int v = order[i];
            int64_t c = mptr[i + 1] - mptr[i];
            for (int a = 0; a < 3; a++) {
                int64_t s = 0;
                for (int j = mptr[i]; j < mptr[i + 1]; j++) s += absr[(size_t)midx[j] * 3 + a];
                int64_t o = own[(size_t)v * 3 + a];
                int b;
                if (mode == 0 || t == 0) b = bucket(s, c);
                else if (mode == 1) b = bucket(o, 1);
                else b = c ? bucket(s + c * o, 2 * c) : bucket(o, 1);
                int pk = prev[v * 3 + a], pc = pk >> 2, sc = pk & 3;
                int64_t x = r[((size_t)t * V + v) * 3 + a];
                double bits = cost_bit(&zero[(a * N_BUCKETS + b) * N_PREV + pc], x != 0);
                if (x != 0) {
                    bits += cost_bit(&sign[a * 3 + sc], x < 0);
                    uint64_t mag = x < 0 ? (uint64_t)(-x) : (uint64_t)x;
                    int k = 63 - __builtin_clzll(mag);
                    for (int j = 0; j < k; j++) bits += cost_bit(&cls[(a * N_BUCKETS + b) * (N_CLASS - 1) + j], 1);
                    if (k < N_CLASS - 1) bits += cost_bit(&cls[(a * N_BUCKETS + b) * (N_CLASS - 1) + k], 0);
                    if (k >= 1) bits += cost_bit(&mant[a * N_CLASS + k], (int)((mag >> (k - 1)) & 1)) + (k - 1);
                }
                out[a] += bits;
                int64_t m = x < 0 ? -x : x;
                absr[(size_t)v * 3 + a] = m < ABS_SAT ? m : ABS_SAT;
                own[(size_t)v * 3 + a] = absr[(size_t)v * 3 + a];
                prev[v * 3 + a] = (x == 0 ? 0 : (m == 1 ? 1 : 2)) * 4 + (x == 0 ? 0 : (x > 0 ? 1 : 2));
            }
        }
    }
    free(zero); free(cls); free(absr); free(own); free(prev);
    return 0;
}
