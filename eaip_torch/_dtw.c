/* The open-end DTW dynamic programme of eaip_torch.phase, as one compiled loop.
 *
 * last_row(a, b, out, n_batch, n_a, n_b, n_dim, b_shared) fills out (n_batch, n_b) with the
 * last row D[n_a - 1, :] of the accumulated cost of sequences a (n_batch, n_a, n_dim) against
 * b (n_batch or 1, n_b, n_dim), with squared Euclidean point costs:
 *
 *     D[0, j] = sum_{l <= j} c[0, l],
 *     D[i, j] = c[i, j] + min(D[i-1, j], D[i-1, j-1], D[i, j-1]).
 *
 * All buffers are C-contiguous float64. The point cost is summed from exact coordinate
 * differences (never |a|^2 + |b|^2 - 2 a.b). The GIL is released while it runs. Without this
 * module, eaip_torch.phase runs the same programme as vectorised row scans (identical up to
 * rounding); this loop only removes the per-row interpreter overhead.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

/* set at import: whether the CPU runs the AVX2 four-pair path */
static int use_four_pairs = 0;

/* c[j] = |a - b_j|^2 for j < n_b, from bt = b transposed (d, n_b): the loop over j is
 * contiguous, so the compiler vectorises it (and, where it can build an AVX2 clone, runs it
 * 4 wide on the CPUs that have AVX2, chosen at load time). */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
__attribute__((target_clones("avx2", "default")))
#endif
static void cost_row(const double *restrict a, const double *restrict bt, double *restrict c,
                     Py_ssize_t n_b, Py_ssize_t d)
{
    for (Py_ssize_t j = 0; j < n_b; j++)
        c[j] = 0.0;
    for (Py_ssize_t k = 0; k < d; k++) {
        const double ak = a[k], *bk = bt + k * n_b;
        for (Py_ssize_t j = 0; j < n_b; j++) {
            double e = ak - bk[j];
            c[j] += e * e;
        }
    }
}

static inline double min2(double x, double y) { return x < y ? x : y; }

/* one pair: a (n_a, d), bt (d, n_b); row (n_b) receives D[n_a - 1, :]; c: scratch (8 n_b).
 *
 * D[i, j] = c[i, j] + min(D[i-1, j], D[i-1, j-1], D[i, j-1]) is a chain along j whose links
 * (a min and an add) wait on each other. Eight rows are swept together: row i+g at column j
 * needs row i+g-1 at j and j-1, both ready by then, so eight chains overlap in the core's
 * pipeline (a wavefront). The arithmetic is that of the plain recursion, term for term. */
static void one_pair(const double *a, const double *bt, double *row, double *c, Py_ssize_t n_a,
                     Py_ssize_t n_b, Py_ssize_t d)
{
    cost_row(a, bt, c, n_b, d);
    double acc = 0.0;
    for (Py_ssize_t j = 0; j < n_b; j++) {
        acc += c[j];
        row[j] = acc;
    }
    Py_ssize_t i = 1;
    for (; i + 8 <= n_a; i += 8) {
        double *cc[8];
        for (int g = 0; g < 8; g++) {
            cc[g] = c + g * n_b;
            cost_row(a + (i + g) * d, bt, cc[g], n_b, d);
        }
        const double *c0 = cc[0], *c1 = cc[1], *c2 = cc[2], *c3 = cc[3];
        const double *c4 = cc[4], *c5 = cc[5], *c6 = cc[6], *c7 = cc[7];
        /* l_g = D[i+g, j-1]; diag = D[i-1, j-1] */
        double l0 = INFINITY, l1 = INFINITY, l2 = INFINITY, l3 = INFINITY, diag = INFINITY;
        double l4 = INFINITY, l5 = INFINITY, l6 = INFINITY, l7 = INFINITY;
        for (Py_ssize_t j = 0; j < n_b; j++) {
            double up = row[j];
            double n0 = c0[j] + min2(min2(up, diag), l0);
            double n1 = c1[j] + min2(min2(n0, l0), l1);
            double n2 = c2[j] + min2(min2(n1, l1), l2);
            double n3 = c3[j] + min2(min2(n2, l2), l3);
            double n4 = c4[j] + min2(min2(n3, l3), l4);
            double n5 = c5[j] + min2(min2(n4, l4), l5);
            double n6 = c6[j] + min2(min2(n5, l5), l6);
            double n7 = c7[j] + min2(min2(n6, l6), l7);
            diag = up;
            l0 = n0;
            l1 = n1;
            l2 = n2;
            l3 = n3;
            l4 = n4;
            l5 = n5;
            l6 = n6;
            l7 = n7;
            row[j] = n7;
        }
    }
    for (; i < n_a; i++) {
        cost_row(a + i * d, bt, c, n_b, d);
        double left = INFINITY, diag = INFINITY;
        for (Py_ssize_t j = 0; j < n_b; j++) {
            double up = row[j];
            left = c[j] + min2(min2(up, diag), left);
            diag = up;
            row[j] = left;
        }
    }
}

/* Four pairs against one shared reference, side by side in the four lanes of an AVX2
 * register: each step of the recursion, and of the point costs, is one vector operation over
 * the four pairs, and four rows are swept together as in one_pair so that the chains overlap.
 * Each lane does the arithmetic of one_pair in the same order (no fused multiply-add), so
 * the results are the same bit for bit. Used where the CPU has AVX2 (checked at run time). */
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define HAVE_FOUR_PAIRS 1
#include <immintrin.h>
#define LANES 4

__attribute__((target("avx2"))) static void cost_rows4(const __m256d *ak, const double *bt,
                                                        double *c, Py_ssize_t n_b,
                                                        Py_ssize_t d)
{
    for (Py_ssize_t j = 0; j < n_b; j++) {
        __m256d s = _mm256_setzero_pd();
        for (Py_ssize_t k = 0; k < d; k++) {
            __m256d e = _mm256_sub_pd(ak[k], _mm256_set1_pd(bt[k * n_b + j]));
            s = _mm256_add_pd(s, _mm256_mul_pd(e, e));
        }
        _mm256_storeu_pd(c + j * LANES, s);
    }
}

__attribute__((target("avx2"))) static inline __m256d step(__m256d c, __m256d up, __m256d diag,
                                                            __m256d left)
{
    return _mm256_add_pd(c, _mm256_min_pd(_mm256_min_pd(up, diag), left));
}

/* a[l] (n_a, d) for the four lanes, bt (d, n_b) shared; out[l] (n_b) receive D[n_a - 1, :];
 * scratch: row (LANES n_b), c (4 LANES n_b), ak (4 d vectors) */
__attribute__((target("avx2"))) static void four_pairs(const double *const *a, const double *bt,
                                                        double *const *out, double *row,
                                                        double *c, __m256d *ak, Py_ssize_t n_a,
                                                        Py_ssize_t n_b, Py_ssize_t d)
{
    const Py_ssize_t w = n_b * LANES;
    for (Py_ssize_t k = 0; k < d; k++)
        ak[k] = _mm256_set_pd(a[3][k], a[2][k], a[1][k], a[0][k]);
    cost_rows4(ak, bt, c, n_b, d);
    __m256d acc = _mm256_setzero_pd();
    for (Py_ssize_t j = 0; j < n_b; j++) {
        acc = _mm256_add_pd(acc, _mm256_loadu_pd(c + j * LANES));
        _mm256_storeu_pd(row + j * LANES, acc);
    }
    const __m256d inf = _mm256_set1_pd(INFINITY);
    Py_ssize_t i = 1;
    for (; i + 4 <= n_a; i += 4) {
        for (int g = 0; g < 4; g++) {
            for (Py_ssize_t k = 0; k < d; k++)
                ak[g * d + k] = _mm256_set_pd(a[3][(i + g) * d + k], a[2][(i + g) * d + k],
                                              a[1][(i + g) * d + k], a[0][(i + g) * d + k]);
            cost_rows4(ak + g * d, bt, c + g * w, n_b, d);
        }
        __m256d l0 = inf, l1 = inf, l2 = inf, l3 = inf, diag = inf;
        for (Py_ssize_t j = 0; j < n_b; j++) {
            const Py_ssize_t o = j * LANES;
            __m256d up = _mm256_loadu_pd(row + o);
            __m256d n0 = step(_mm256_loadu_pd(c + o), up, diag, l0);
            __m256d n1 = step(_mm256_loadu_pd(c + w + o), n0, l0, l1);
            __m256d n2 = step(_mm256_loadu_pd(c + 2 * w + o), n1, l1, l2);
            __m256d n3 = step(_mm256_loadu_pd(c + 3 * w + o), n2, l2, l3);
            diag = up;
            l0 = n0;
            l1 = n1;
            l2 = n2;
            l3 = n3;
            _mm256_storeu_pd(row + o, n3);
        }
    }
    for (; i < n_a; i++) {
        for (Py_ssize_t k = 0; k < d; k++)
            ak[k] = _mm256_set_pd(a[3][i * d + k], a[2][i * d + k], a[1][i * d + k],
                                  a[0][i * d + k]);
        cost_rows4(ak, bt, c, n_b, d);
        __m256d left = inf, diag = inf;
        for (Py_ssize_t j = 0; j < n_b; j++) {
            const Py_ssize_t o = j * LANES;
            __m256d up = _mm256_loadu_pd(row + o);
            left = step(_mm256_loadu_pd(c + o), up, diag, left);
            diag = up;
            _mm256_storeu_pd(row + o, left);
        }
    }
    for (Py_ssize_t j = 0; j < n_b; j++)
        for (int l = 0; l < LANES; l++)
            out[l][j] = row[j * LANES + l];
}
#endif

/* b (nb, n_b, d) -> bt (nb, d, n_b) */
static void transpose(const double *b, double *bt, Py_ssize_t nb, Py_ssize_t n_b, Py_ssize_t d)
{
    for (Py_ssize_t q = 0; q < nb; q++)
        for (Py_ssize_t j = 0; j < n_b; j++)
            for (Py_ssize_t k = 0; k < d; k++)
                bt[q * d * n_b + k * n_b + j] = b[q * n_b * d + j * d + k];
}

static PyObject *last_row(PyObject *self, PyObject *args)
{
    Py_buffer a, b, out;
    Py_ssize_t n_batch, n_a, n_b, d;
    int b_shared;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*w*nnnnp", &a, &b, &out, &n_batch, &n_a, &n_b, &d,
                          &b_shared))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t nb_b = b_shared ? 1 : n_batch;
    if (n_batch < 0 || n_a < 1 || n_b < 1 || d < 0) {
        PyErr_Format(PyExc_ValueError, "last_row: bad sizes n_batch=%zd n_a=%zd n_b=%zd d=%zd",
                     n_batch, n_a, n_b, d);
        goto done;
    }
    if (a.len != (Py_ssize_t)sizeof(double) * n_batch * n_a * d ||
        b.len != (Py_ssize_t)sizeof(double) * nb_b * n_b * d ||
        out.len != (Py_ssize_t)sizeof(double) * n_batch * n_b) {
        PyErr_Format(PyExc_ValueError,
                     "last_row: buffer sizes %zd, %zd, %zd bytes do not match float64 "
                     "(%zd, %zd, %zd), (%zd, %zd, %zd) and (%zd, %zd)",
                     a.len, b.len, out.len, n_batch, n_a, d, nb_b, n_b, d, n_batch, n_b);
        goto done;
    }
    /* scratch: one_pair's 8 rows, or four_pairs' interleaved row and 4 cost rows (20 n_b)
     * and 4 d vectors (16 d), then the transposed reference(s) */
    size_t scratch = (size_t)(20 * n_b + 16 * d + 4);
    double *c = (double *)malloc(sizeof(double) * (scratch + (size_t)(nb_b * n_b * d)));
    if (c == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    const double *pa = (const double *)a.buf, *pb = (const double *)b.buf;
    double *po = (double *)out.buf;
    Py_BEGIN_ALLOW_THREADS
    double *bt = c + scratch;
    transpose(pb, bt, nb_b, n_b, d);
    Py_ssize_t k = 0;
#ifdef HAVE_FOUR_PAIRS
    if (b_shared && use_four_pairs) { /* four pairs at a time against the one reference */
        /* 32-byte aligned room for the 4 d vectors, after the row and the cost rows */
        __m256d *ak = (__m256d *)(((uintptr_t)(c + 20 * n_b) + 31) & ~(uintptr_t)31);
        for (; k + 4 <= n_batch; k += 4) {
            const double *al[4];
            double *ol[4];
            for (int l = 0; l < 4; l++) {
                al[l] = pa + (k + l) * n_a * d;
                ol[l] = po + (k + l) * n_b;
            }
            four_pairs(al, bt, ol, c, c + 4 * n_b, ak, n_a, n_b, d);
        }
    }
#endif
    for (; k < n_batch; k++)
        one_pair(pa + k * n_a * d, bt + (b_shared ? 0 : k * n_b * d), po + k * n_b, c, n_a, n_b,
                 d);
    Py_END_ALLOW_THREADS
    free(c);
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&a);
    PyBuffer_Release(&b);
    PyBuffer_Release(&out);
    return result;
}

static PyMethodDef methods[] = {
    {"last_row", last_row, METH_VARARGS,
     "last_row(a, b, out, n_batch, n_a, n_b, n_dim, b_shared): the last open-end DTW row."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_dtw", NULL, -1, methods};

PyMODINIT_FUNC PyInit__dtw(void)
{
#ifdef HAVE_FOUR_PAIRS
    __builtin_cpu_init();
    use_four_pairs = __builtin_cpu_supports("avx2");
#endif
    return PyModule_Create(&module);
}
